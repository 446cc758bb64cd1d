"""Figures and printed tables: the conventions figure, the demo table, residual plots."""

from __future__ import annotations

import numpy as np

from conecal.model.geometry import ScannerGeometry

__all__ = ["conventions_figure", "parameter_table", "PAPER_RESIDUALS"]

#: The paper's Tables 1-3 (residuum = estimate - truth, single noisy run from GEANT4 images).
PAPER_RESIDUALS = {
    "D_mm": -0.003, "Pu_mm": 0.016, "Pv_mm": 0.106, "Fx_mm": 0.013, "Fy_mm": 7.0e-4,
    "beta_deg": 0.005, "gamma_deg": 0.008, "Rx_mm": 0.003, "Ry_mm": 0.004, "Rz_mm": 0.113,
}


#: The order of the paper's Tables 1-3.
PAPER_ORDER = ("D_mm", "Pu_mm", "Pv_mm", "Fx_mm", "Fy_mm", "beta_deg", "gamma_deg", "Rx_mm", "Ry_mm", "Rz_mm")


def parameter_table(truth: ScannerGeometry, estimate: ScannerGeometry, std: dict | None = None,
                    paper: dict | None = PAPER_RESIDUALS, extra_rows: dict | None = None) -> str:
    """Text table in the manner of the paper's Tables 1-3: truth, estimate, residual (and paper's)."""
    t, e = truth.parameters(), estimate.parameters()
    cols = ["parameter", "true", "estimate", "residual"]
    if std:
        cols.append("std")
    if paper:
        cols.append("paper residual")
    lines = ["  ".join(f"{c:>14s}" for c in cols)]
    items = [(k, t[k], e[k]) for k in PAPER_ORDER]
    for k, (tv, ev) in (extra_rows or {}).items():
        items.append((k, tv, ev))
    for k, tv, ev in items:
        row = [f"{k:>14s}", f"{tv:14.4f}", f"{ev:14.4f}", f"{ev - tv:14.5f}"]
        if std:
            row.append(f"{std[k]:14.5f}" if k in std else f"{'':14s}")
        if paper:
            row.append(f"{paper[k]:14.4g}" if k in paper else f"{'':14s}")
        lines.append("  ".join(row))
    return "\n".join(lines)


def conventions_figure(path=None, geometry: ScannerGeometry | None = None):
    """Draw the scanner frame, detector frame and observation frame of ``docs/conventions.md``.

    The geometry is exaggerated (beta = -15, gamma = 10 deg) unless one is given, so that the
    angles are visible. Returns the matplotlib figure; saves it when ``path`` is given.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    g = geometry or ScannerGeometry.from_deg(beta_deg=-15, gamma_deg=10, source_mm=(100, 8), detector_ref_mm=(-60, -5, 10))
    M = g.R_scanner2det
    xi, eu, ev = M
    F, R = g.source, g.detector_ref
    fig = plt.figure(figsize=(15, 7))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    half = 45.0
    corners = np.array([R + su * half * eu + sv * half * ev for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))])
    ax.plot(*corners.T, color="k")
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.add_collection3d(Poly3DCollection([corners[:4]], alpha=0.15, facecolor="tab:blue"))
    ax.plot([0, 0], [0, 0], [-60, 60], color="tab:green", lw=2)
    ax.text(0, 0, 64, "z (rotation axis)", color="tab:green")
    for vec, name, col in (((1, 0, 0), "x", "tab:red"), ((0, 1, 0), "y", "tab:orange")):
        ax.quiver(0, 0, 0, *(30 * np.array(vec)), color=col, arrow_length_ratio=0.15)
        ax.text(*(34 * np.array(vec)), name, color=col)
    ax.scatter(*F, color="tab:red", s=40)
    ax.text(*(F + [0, 0, 5]), "source F = (Fx, Fy, 0)")
    ax.scatter(*R, color="k", s=20)
    ax.text(*(R + [0, 0, -8]), "R (u = v = 0)")
    for vec, name, col in ((eu, "u (eta)", "tab:purple"), (ev, "v (zeta)", "tab:brown"), (xi, "xi", "tab:gray")):
        ax.quiver(*R, *(25 * vec), color=col, arrow_length_ratio=0.15)
        ax.text(*(R + 28 * vec), name, color=col)
    P = F - g.D_mm * xi  # orthogonal projection of the source on the detector
    ax.plot(*np.stack([F, P]).T, "--", color="tab:red", lw=1)
    ax.text(*P, "P", color="tab:red")
    # line l: detector plane meets the central plane z = 0
    t = np.linspace(-50, 50, 2)
    x_l = (xi @ R) / xi[0]  # xi_y = 0 in the paper frame
    ax.plot([x_l, x_l], t, [0, 0], ":", color="tab:blue")
    ax.text(x_l, 50, 0, "l", color="tab:blue")
    th = np.linspace(0, 1.5 * np.pi, 40)
    ax.plot(12 * np.cos(th), 12 * np.sin(th), 45 + 0 * th, color="tab:green")
    ax.text(12, 0, 48, "stage angle (right-handed)", color="tab:green", fontsize=8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"conecal conventions: Oxyz, detector frame GB, (u, v) at R\n"
                 f"(beta = {g.beta_deg:.0f} deg, gamma = {g.gamma_deg:.0f} deg, exaggerated)")
    ax.view_init(elev=18, azim=-60)
    ax.set_box_aspect((1, 1, 0.8))
    _detector_panel(fig.add_subplot(1, 2, 2), g)
    if path is not None:
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
    return fig


def _detector_panel(ax, g: ScannerGeometry) -> None:
    """The detector as stored and as seen from the source: rows down, u right, v up."""
    n_rows, n_cols = 8, 10
    r_ref, c_ref = 5.0, 3.0
    for r in range(n_rows + 1):
        ax.plot([-0.5, n_cols - 0.5], [r - 0.5, r - 0.5], color="0.85", lw=0.8)
    for c in range(n_cols + 1):
        ax.plot([c - 0.5, c - 0.5], [-0.5, n_rows - 0.5], color="0.85", lw=0.8)
    ax.set_xlim(-1, n_cols)
    ax.set_ylim(n_rows, -1)  # row 0 on top, as an image is stored and shown
    ax.set_aspect("equal")
    ax.plot(c_ref, r_ref, "ko")
    ax.annotate("R: reference_px = (r_ref, c_ref)\n(u, v) = (0, 0)", (c_ref, r_ref), (c_ref + 0.3, r_ref + 1.6), fontsize=9)
    ax.annotate("", (c_ref + 3, r_ref), (c_ref, r_ref), arrowprops=dict(arrowstyle="->", color="tab:purple", lw=2))
    ax.text(c_ref + 3.1, r_ref + 0.1, "u (along the rows)", color="tab:purple")
    ax.annotate("", (c_ref, r_ref - 3), (c_ref, r_ref), arrowprops=dict(arrowstyle="->", color="tab:brown", lw=2))
    ax.text(c_ref + 0.1, r_ref - 3.2, "v (along the columns)", color="tab:brown")
    ax.plot(0, 0, "s", color="tab:blue")
    ax.text(0.2, -0.6, "pixel (row 0, col 0), centre at integer indices", color="tab:blue", fontsize=8)
    ax.set_xlabel("column index c  ->  u = (c - c_ref) * pitch_col")
    ax.set_ylabel("row index r  ->  v = (r_ref - r) * pitch_row")
    ax.set_title("the detector as seen from the source (the image as stored):\nu right, v up, xi = u x v towards the source")


def calibration_report(result, meas, path, detector=None) -> None:
    """A one-page figure of a calibration: residuals on the detector, per view, and the parameters.

    Parameters
    ----------
    result : CalibrationResult or RefinementResult
    meas : Measurements
        The measurements the result was computed from.
    path : str or Path
        PNG (or PDF, SVG) file to write.
    detector : DetectorGrid, optional
        Draws the detector outline and gives the residuals in pixels.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(14, 8.5))
    gs = fig.add_gridspec(2, 3, width_ratios=[1.25, 1.0, 0.9])
    ax = fig.add_subplot(gs[:, 0])
    out = getattr(result, "outliers", [])
    bad = {(o["view"], o["label"]) for o in out}
    uv, res, ang, uv_out = [], [], [], []
    for k, (v, r) in enumerate(zip(meas.views, result.residuals)):
        for lab, d in r.items():
            if (k, lab) in bad:
                uv_out.append(v.markers[lab])
                continue
            uv.append(v.markers[lab])
            res.append(d)
            ang.append(v.angle_deg)
    uv, res = np.array(uv), np.array(res)
    norm = np.linalg.norm(res, axis=1)
    level = max(float(np.percentile(norm, 99)), 1e-12)
    scale = 0.25 * np.ptp(uv, axis=0).max() / level / 4
    q = ax.quiver(uv[:, 0], uv[:, 1], res[:, 0] * scale, res[:, 1] * scale, ang, angles="xy", scale_units="xy", scale=1,
                  cmap="viridis", width=0.004)
    fig.colorbar(q, ax=ax, label="stage angle (deg)", shrink=0.6)
    if uv_out:
        uo = np.array(uv_out)
        ax.plot(uo[:, 0], uo[:, 1], "rx", ms=9, mew=2, label=f"outliers left out ({len(uv_out)})")
    if detector is not None:
        nr, nc = detector.shape
        corners = detector.px_to_uv(np.array([0, 0, nr - 1, nr - 1, 0]), np.array([0, nc - 1, nc - 1, 0, 0]))
        ax.plot(corners[:, 0], corners[:, 1], "k-", lw=0.8)
    g = result.geometry
    if g is not None:
        ax.plot(*g.principal_point_mm, "r+", ms=12, label="principal point P")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("u (mm)")
    ax.set_ylabel("v (mm)")
    ax.set_title(f"residuals, measured - predicted\n(arrows x{scale:.0f}; RMS {result.rms_mm * 1e3:.2f} um, "
                 f"max {norm.max() * 1e3:.2f} um)", fontsize=10)
    ax2 = fig.add_subplot(gs[0, 1])
    per_view = []
    for k, r in enumerate(result.residuals):
        d = [x @ x for lab, x in r.items() if (k, lab) not in bad]
        per_view.append(float(np.sqrt(np.mean(d))) if d else np.nan)
    ax2.plot([v.angle_deg for v in meas.views], np.array(per_view) * 1e3, "o-", ms=3)
    ax2.set_title("per view (outliers left out)")
    ax2.set_xlabel("stage angle (deg)")
    ax2.set_ylabel("RMS residual (um)")
    ax3 = fig.add_subplot(gs[1, 1])
    ax3.hist(norm * 1e3, bins=min(40, max(5, norm.size // 5)), color="tab:blue")
    ax3.set_xlabel("residual length (um)")
    ax3.set_ylabel("markers")
    ax4 = fig.add_subplot(gs[:, 2])
    ax4.axis("off")
    lines = [f"method: {result.method}", ""]
    if g is not None:
        std = getattr(result, "std", None) or {}

        def pm(k, i=None):
            if k not in std:
                return ""
            v = std[k] if i is None else std[k][i]
            return f" +/- {v:.4f}"

        F, R = g.source, g.detector_ref
        lines += [f"beta   {g.beta_deg:10.4f}{pm('beta_deg')} deg", f"gamma  {g.gamma_deg:10.4f}{pm('gamma_deg')} deg",
                  f"D      {g.D_mm:10.4f}{pm('sdd_mm')} mm", f"Pu     {g.Pu_mm:10.4f}{pm('principal_point_mm', 0)} mm",
                  f"Pv     {g.Pv_mm:10.4f}{pm('principal_point_mm', 1)} mm", f"Fx     {F[0]:10.4f}{pm('source_mm', 0)} mm",
                  f"Fy     {F[1]:10.4f}{pm('source_mm', 1)} mm", f"Rx     {R[0]:10.4f}{pm('detector_ref_mm', 0)} mm",
                  f"Ry     {R[1]:10.4f}{pm('detector_ref_mm', 1)} mm", f"Rz     {R[2]:10.4f}{pm('detector_ref_mm', 2)} mm"]
        if getattr(result, "sigma_mm", None):
            lines += ["", f"noise from residuals: {result.sigma_mm * 1e3:.2f} um", f"outliers left out: {len(out)}"]
    import textwrap

    for w in getattr(result, "warnings", [])[:4]:
        lines += [""] + textwrap.wrap("warning: " + w, 48)
    ax4.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=9)
    fig.suptitle(f"conecal calibration: {len(meas.views)} views, {norm.size + len(uv_out)} markers"
                 + (f", {len(uv_out)} left out as outliers" if uv_out else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
