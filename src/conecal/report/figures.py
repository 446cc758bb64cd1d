"""Figures and printed tables: the conventions figure, the demo table, residual plots."""

from __future__ import annotations

import numpy as np

from conecal.io.safe import write_atomic
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import symbol, unit
from conecal.report.data import THRESHOLDS
from conecal.report.history import HISTORY_PARAMETERS
from conecal.report.precision import DEGENERATE_R
from conecal.report.summary import plus_minus

__all__ = ["conventions_figure", "parameter_table", "PAPER_RESIDUALS", "calibration_report", "residual_arrows_figure",
           "per_view_figure", "correlation_figure", "tracks_figure", "history_figure", "figure_png", "save_figure", "pyplot", "section_figures",
           "drawn_principal_point"]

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
    out = getattr(result, "outliers", [])
    bad = {(o["view"], o["label"]) for o in out}
    norm, n_out = _report_residual_panel(fig, fig.add_subplot(gs[:, 0]), result, meas, bad, detector)
    _report_per_view_panel(fig.add_subplot(gs[0, 1]), result, meas, bad)
    _report_histogram_panel(fig.add_subplot(gs[1, 1]), norm)
    _report_parameter_panel(fig.add_subplot(gs[:, 2]), result, out)
    fig.suptitle(f"conecal calibration: {len(meas.views)} views, {norm.size + n_out} markers"
                 + (f", {n_out} left out as outliers" if n_out else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _report_residual_panel(fig, ax, result, meas, bad: set, detector):
    """The residual arrows on the detector; returns the residual lengths kept and the outlier count."""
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
    return norm, len(uv_out)


def _report_per_view_panel(ax, result, meas, bad: set) -> None:
    """The RMS residual of each view against its stage angle (outliers left out)."""
    per_view = []
    for k, r in enumerate(result.residuals):
        d = [x @ x for lab, x in r.items() if (k, lab) not in bad]
        per_view.append(float(np.sqrt(np.mean(d))) if d else np.nan)
    ax.plot([v.angle_deg for v in meas.views], np.array(per_view) * 1e3, "o-", ms=3)
    ax.set_title("per view (outliers left out)")
    ax.set_xlabel("stage angle (deg)")
    ax.set_ylabel("RMS residual (um)")


def _report_histogram_panel(ax, norm) -> None:
    """The histogram of the residual lengths."""
    ax.hist(norm * 1e3, bins=min(40, max(5, norm.size // 5)), color="tab:blue")
    ax.set_xlabel("residual length (um)")
    ax.set_ylabel("markers")


#: The parameters of the calibration figure's text panel, in its order.
_PANEL_ORDER = ("beta_deg", "gamma_deg", "D_mm", "Pu_mm", "Pv_mm", "Fx_mm", "Fy_mm", "Rx_mm", "Ry_mm", "Rz_mm")


def _report_parameter_panel(ax, result, out: list) -> None:
    """The text panel: method, parameters with their standard deviations, noise and warnings."""
    ax.axis("off")
    lines = [f"method: {result.method}", ""]
    g = result.geometry
    if g is not None:
        std = getattr(result, "std", None) or {}
        p = g.parameters()
        lines += [f"{symbol(n):6s} {p[n]:10.4f}{plus_minus(std, n, ' (held)')} {unit(n)}" for n in _PANEL_ORDER]
        if getattr(result, "sigma_mm", None):
            lines += ["", f"noise from residuals: {result.sigma_mm * 1e3:.2f} um", f"outliers left out: {len(out)}"]
    import textwrap

    for w in getattr(result, "warnings", [])[:4]:
        lines += [""] + textwrap.wrap("warning: " + w, 48)
    ax.text(0.0, 1.0, "\n".join(lines), va="top", family="monospace", fontsize=9)


# -- figures of the shared report (conecal report, report/html.py) -------------------------------------
# Each ``draw_*`` function draws on a given matplotlib axis, so the HTML report (one figure each),
# the PNG page and the PDF pages share them; each ``*_figure`` wraps one in its own figure.


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported when first asked for.

    Examples
    --------
    >>> from conecal.report.figures import pyplot
    >>> fig = pyplot().figure(figsize=(1, 1))
    >>> pyplot().close(fig)
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def figure_png(fig, dpi: int = 100) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed).

    Examples
    --------
    >>> from conecal.report.figures import figure_png, pyplot
    >>> figure_png(pyplot().figure(figsize=(1, 1)))[:4]
    b'\\x89PNG'
    """
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches=None if getattr(fig, "_conecal_laid_out", False) else "tight")
    pyplot().close(fig)
    return buf.getvalue()


def _laid_out(fig, **margins):
    """Fixed margins instead of a layout pass at saving (one draw, not two)."""
    fig.subplots_adjust(**margins)
    fig._conecal_laid_out = True
    return fig


def draw_residual_arrows(ax, positions, residuals, angles=None, outlier_positions=None, *, detector=None,
                         principal_point=None, unit="px") -> None:
    """Residual arrows (measured - predicted) at the markers' positions on the detector.

    ``positions`` and ``residuals`` are (N, 2): (column, row) and (d column, d row) in pixels
    when ``unit == "px"`` (rows downwards, row 0 on top, as the image is stored), else (u, v) in
    mm. Without positions (None) the residual vectors are drawn from a common origin.
    Arrows are scaled to the inliers; ``outlier_positions`` are drawn as red crosses.
    """
    res = np.asarray(residuals, dtype=float).reshape(-1, 2)
    norm = np.linalg.norm(res, axis=1) if res.size else np.zeros(0)
    if positions is None:
        sc = ax.scatter(res[:, 0], res[:, 1], c=angles if angles is not None else None, s=8, cmap="viridis")
        if angles is not None:
            ax.figure.colorbar(sc, ax=ax, label="stage angle (deg)", shrink=0.7)
        ax.axhline(0, color="0.6", lw=0.5)
        ax.axvline(0, color="0.6", lw=0.5)
        if unit == "px":
            ax.invert_yaxis()
        ax.set_aspect("equal")
        ax.set_xlabel(f"d column ({unit})" if unit == "px" else "du (mm)")
        ax.set_ylabel(f"d row ({unit})" if unit == "px" else "dv (mm)")
        ax.set_title("residual vectors (no marker positions: give the measurements)", fontsize=10)
        return
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    level = max(float(np.percentile(norm, 99)), 1e-12) if norm.size else 1.0
    span = float(np.ptp(pos, axis=0).max()) if pos.size else 1.0
    scale = max(0.06 * span / level, 1e-9)
    if pos.size:
        q = ax.quiver(pos[:, 0], pos[:, 1], res[:, 0] * scale, res[:, 1] * scale,
                      angles if angles is not None else norm, angles="xy", scale_units="xy", scale=1, cmap="viridis",
                      width=0.004)
        ax.figure.colorbar(q, ax=ax, label="stage angle (deg)" if angles is not None else f"|residual| ({unit})",
                           shrink=0.7)
    if outlier_positions is not None and len(outlier_positions):
        uo = np.asarray(outlier_positions, dtype=float).reshape(-1, 2)
        ax.plot(uo[:, 0], uo[:, 1], "rx", ms=9, mew=2, label=f"outliers left out ({len(uo)})")
    if detector is not None:
        nr, nc = detector.shape
        if unit == "px":
            ax.plot([-0.5, nc - 0.5, nc - 0.5, -0.5, -0.5], [-0.5, -0.5, nr - 0.5, nr - 0.5, -0.5], "k-", lw=0.8)
        else:
            c = detector.px_to_uv(np.array([0, 0, nr - 1, nr - 1, 0]), np.array([0, nc - 1, nc - 1, 0, 0]))
            ax.plot(c[:, 0], c[:, 1], "k-", lw=0.8)
    if principal_point is not None:
        ax.plot(*principal_point, "r+", ms=12, label="principal point P")
    if unit == "px":
        ax.invert_yaxis()
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("column (px)" if unit == "px" else "u (mm)")
    ax.set_ylabel("row (px)" if unit == "px" else "v (mm)")
    mx = float(norm.max()) if norm.size else 0.0
    rms = float(np.sqrt(np.mean(norm**2))) if norm.size else 0.0
    ax.set_title(f"residuals on the detector, measured - predicted (arrows x{scale:.3g})\n"
                 f"RMS {rms:.3g} {unit}, worst {mx:.3g} {unit} (outliers left out)", fontsize=10)


def residual_arrows_figure(*args, **kwargs):
    """:func:`draw_residual_arrows` in a figure of its own (returned)."""
    fig, ax = pyplot().subplots(figsize=(7.5, 6.5))
    draw_residual_arrows(ax, *args, **kwargs)
    return _laid_out(fig, left=0.1, right=0.97, bottom=0.08, top=0.9)


def draw_per_view(ax, angles, per_view_rms, outlier_angles=(), *, unit="px", thresholds=None) -> None:
    """RMS residual per view against the stage angle (view index when angles are None)."""
    x = np.arange(len(per_view_rms)) if angles is None else np.asarray(angles, dtype=float)
    ax.plot(x, per_view_rms, "o-", ms=3, label="RMS per view (outliers left out)")
    for a in outlier_angles:
        ax.axvline(a, color="r", lw=0.8, alpha=0.6)
    if len(outlier_angles):
        ax.plot([], [], "r-", lw=0.8, label="view with an outlier")
    for name, t in (thresholds or {}).items():
        ax.axhline(t, color="0.4", ls="--", lw=0.8, label=name)
    ax.set_xlabel("stage angle (deg)" if angles is not None else "view")
    ax.set_ylabel(f"RMS residual ({unit})")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title("residual per view", fontsize=10)


def per_view_figure(*args, **kwargs):
    """:func:`draw_per_view` in a figure of its own (returned)."""
    fig, ax = pyplot().subplots(figsize=(7.5, 3.6))
    draw_per_view(ax, *args, **kwargs)
    return _laid_out(fig, left=0.1, right=0.98, bottom=0.14, top=0.9)


def draw_correlation(ax, matrix, names, threshold: float = 0.99) -> None:
    """The parameter correlation matrix, the pairs with |r| > threshold outlined."""
    R = np.asarray(matrix, dtype=float)
    im = ax.imshow(R, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.figure.colorbar(im, ax=ax, shrink=0.75, label="correlation r")
    ax.set_xticks(range(len(names)))
    ax.set_yticks(range(len(names)))
    ax.set_xticklabels(names, rotation=90, fontsize=7)
    ax.set_yticklabels(names, fontsize=7)
    n = len(names)
    for i in range(n):
        for j in range(n):
            if i != j and abs(R[i, j]) > threshold:
                ax.add_patch(pyplot().Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="k", lw=1.5))
    ax.set_title(f"parameter correlation (boxed: |r| > {threshold:g})", fontsize=10)


def correlation_figure(*args, **kwargs):
    """:func:`draw_correlation` in a figure of its own (returned)."""
    fig, ax = pyplot().subplots(figsize=(7, 6))
    draw_correlation(ax, *args, **kwargs)
    return _laid_out(fig, left=0.14, right=0.97, bottom=0.16, top=0.93)


def draw_tracks(ax, image, measured=None, predicted=None, title="") -> None:
    """Marker tracks over a projection image (row 0 on top).

    ``measured`` and ``predicted``: label -> (N, 2) array of (row, col) pixel positions.
    """
    img = np.asarray(image, dtype=float)
    lo, hi = np.percentile(img, [0.5, 99.5])
    ax.imshow(img, cmap="gray", vmin=lo, vmax=hi if hi > lo else lo + 1, interpolation="nearest")
    colours = pyplot().rcParams["axes.prop_cycle"].by_key()["color"]
    labels = sorted(set(measured or {}) | set(predicted or {}))
    for k, lab in enumerate(labels):
        col = colours[k % len(colours)]
        if predicted and lab in predicted:
            p = np.asarray(predicted[lab])
            ax.plot(p[:, 1], p[:, 0], "-", color=col, lw=0.8, alpha=0.8)
        if measured and lab in measured:
            m = np.asarray(measured[lab])
            ax.plot(m[:, 1], m[:, 0], "o", color=col, ms=2.5, mfc="none", label=lab)
    if labels and measured:
        ax.legend(fontsize=7, loc="upper right", ncol=2, title="measured (o), model (line)", title_fontsize=7)
    ax.set_xlim(-0.5, img.shape[1] - 0.5)
    ax.set_ylim(img.shape[0] - 0.5, -0.5)
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")
    ax.set_title(title or "marker tracks over the scan", fontsize=10)


def tracks_figure(*args, **kwargs):
    """:func:`draw_tracks` in a figure of its own (returned)."""
    fig, ax = pyplot().subplots(figsize=(7.5, 7))
    draw_tracks(ax, *args, **kwargs)
    return _laid_out(fig, left=0.1, right=0.97, bottom=0.08, top=0.93)


def history_figure(records, flags=None, path=None, parameters=None):
    """Every scanner parameter over time with its error bars (one standard deviation).

    Parameters
    ----------
    records : list of dict
        From :func:`conecal.report.history.list_calibrations`.
    flags : list of dict, optional
        From :func:`conecal.report.history.drift_flags`; calibrations after a change beyond the
        tolerance are drawn in red.
    path : str or Path, optional
        Also save the figure (PNG, PDF, SVG); it is then closed and None returned.
    parameters : sequence of str, optional
        Default: the ten of :data:`conecal.report.history.HISTORY_PARAMETERS`.

    Returns
    -------
    matplotlib Figure, or None when saved to ``path``.

    Examples
    --------
    >>> from conecal.report.figures import history_figure
    >>> fig = history_figure([])
    >>> len(fig.axes)
    10
    """
    import datetime as dt


    plt = pyplot()
    names = tuple(parameters or HISTORY_PARAMETERS)
    ncol = 2
    nrow = (len(names) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 1.9 * nrow + 0.8), sharex=True, squeeze=False)
    bad = {f["to_id"] for f in flags or [] if f.get("exceeds")}
    scanners = sorted({r["scanner"] for r in records})
    for k, name in enumerate(names):
        ax = axes[k // ncol][k % ncol]
        for s_i, sc in enumerate(scanners):
            rs = [r for r in records if r["scanner"] == sc]
            t = [dt.datetime.fromisoformat(r["time_utc"]) for r in rs]
            y = np.array([r[name] for r in rs], dtype=float)
            e = np.array([r["std"].get(name) if r["std"].get(name) is not None else np.nan for r in rs], dtype=float)
            ax.errorbar(t, y, yerr=np.where(np.isfinite(e), e, 0.0), fmt="o-", ms=3, capsize=2, lw=0.8,
                        label=sc if k == 0 else None)
            tb = [ti for ti, r in zip(t, rs) if r["id"] in bad]
            yb = [yi for yi, r in zip(y, rs) if r["id"] in bad]
            if tb:
                ax.plot(tb, yb, "o", ms=7, mfc="none", mec="r", mew=1.5,
                        label="change beyond tolerance" if k == 0 and s_i == 0 else None)
        ax.set_ylabel(name, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="y", useOffset=True, style="plain")
    for k in range(len(names), nrow * ncol):
        axes[k // ncol][k % ncol].axis("off")
    if records:
        axes[0][0].legend(fontsize=7)
    import matplotlib.dates as mdates

    for ax in axes[-1] if records else ():
        loc = mdates.AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
    fig.suptitle(f"calibration history: {len(records)} calibration(s)"
                 + (f" of {', '.join(scanners)}" if scanners else "") + " (error bars: one std)", fontsize=11)
    _laid_out(fig, left=0.09, right=0.98, bottom=0.07, top=0.93, wspace=0.28, hspace=0.15)
    if path is not None:
        save_figure(fig, path)
        return None
    return fig


def save_figure(fig, path, dpi: int = 100):
    """Save a figure atomically (format from the extension: png, pdf, svg) and close it.

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.report.figures import save_figure, pyplot
    >>> p = save_figure(pyplot().figure(figsize=(1, 1)), os.path.join(tempfile.mkdtemp(), "f.png"))
    >>> p.suffix
    '.png'
    """
    from pathlib import Path


    fmt = Path(path).suffix.lower().lstrip(".") or "png"
    try:
        return write_atomic(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=dpi))
    finally:
        pyplot().close(fig)


def drawn_principal_point(d: dict):
    """Where the residual arrows' figure marks the principal point ((col, row) px, or (u, v) mm), or None."""
    if d["residuals"]["positions"] is None:
        return None
    det, ppmm = d["detector"], d["geometry"].principal_point_mm
    return det.uv_to_px(ppmm)[::-1] if det else ppmm


def section_figures(d: dict) -> dict:
    """The shared report's matplotlib figures by section id, from :func:`conecal.report.data.report_data`.

    Only the sections with data get one: ``residuals``, ``per-view``, ``correlation``, ``tracks``
    and ``history``.
    """
    figs = {}
    r = d["residuals"]
    unit = d["unit"]
    det = d["detector"]
    pp = drawn_principal_point(d)
    if len(r["vectors"]):
        figs["residuals"] = residual_arrows_figure(
            r["positions"], r["vectors"], r["angles"], r["outlier_positions"] if r["positions"] is not None else None,
            detector=det, principal_point=pp, unit=unit)
    pv = d["per_view"]
    if pv["rms"]:
        th = {f"RMS threshold {THRESHOLDS['rms_px']:g} px": THRESHOLDS["rms_px"]} if unit == "px" else None
        figs["per-view"] = per_view_figure(pv["angles"], pv["rms"], pv["outlier_angles"] if pv["angles"] else (),
                                           unit=unit, thresholds=th)
    if d["correlation"] is not None:
        figs["correlation"] = correlation_figure(d["correlation"]["matrix"], d["correlation"]["names"], DEGENERATE_R)
    t = d["tracks"]
    if t is not None:
        figs["tracks"] = tracks_figure(t["image"], t["measured"], t["predicted"],
                                       f"marker tracks over the minimum-intensity projection of {t['n_images']} of "
                                       f"{t['n_total']} images")
    h = d["history"]
    if h is not None and h["records"]:
        figs["history"] = history_figure(h["records"], h["flags"])
    return figs
