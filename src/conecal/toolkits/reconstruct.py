"""Reconstruction check: what the calibration does to an FDK reconstruction (the paper's figures 2-3).

Shepp-Logan projections are simulated with RTK's analytic projector through the true,
misaligned geometry; RTK's CPU FDK then reconstructs them once with the true geometry
(perfect), once with the nominal ideal geometry a user would assume, and once with the geometry
conecal calibrates from simulated marker projections on the same scanner. The RMSE of each
against the voxelised phantom, over the voxels that every view sees, shows what the
calibration is worth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from conecal.toolkits._itk import load_itk_rtk
from conecal.model.detector import DetectorGrid
from conecal.toolkits.export import R_conecal2rtk, rtk_geometry, rtk_projection_frame
from conecal.model.geometry import ScannerGeometry

__all__ = ["nominal_geometry", "ReconstructionCheck", "reconstruction_check", "save_slices"]


def nominal_geometry(g: ScannerGeometry, det: DetectorGrid) -> ScannerGeometry:
    """The ideal geometry a user assumes: no tilts, source on the axis-normal line through the
    detector centre, the same source to axis and source to detector distances (as designed)."""
    F = g.source
    sad = float(np.hypot(F[0], F[1]))
    sdd = float(np.linalg.norm(g.source - g.detector_ref))
    cu, cv = det.px_to_uv(*det.center_px)
    return ScannerGeometry.from_omega(beta_rad=0.0, gamma_rad=0.0, Fx_mm=sad, Fy_mm=0.0, D_mm=sdd, Pu_mm=cu, Pv_mm=cv)


@dataclass
class ReconstructionCheck:
    rmse: dict
    volumes: dict
    phantom: np.ndarray
    seconds: dict = field(default_factory=dict)
    geometries: dict = field(default_factory=dict)
    voxel_mm: float = 1.0
    mask: np.ndarray | None = None


def _image_source(itk, rtk, origin, spacing, size):
    ImageType = itk.Image[itk.F, 3]
    s = rtk.ConstantImageSource[ImageType].New()
    s.SetOrigin([float(x) for x in origin])
    s.SetSpacing([float(x) for x in spacing])
    s.SetSize([int(x) for x in size])
    s.SetConstant(0.0)
    return s


def reconstruction_check(true_geometry: ScannerGeometry, det: DetectorGrid, angles_deg, *, size: int = 64,
                         calibrated: ScannerGeometry | None = None, phantom_scale_mm: float | None = None,
                         fov_mm: float | None = None, progress=None) -> ReconstructionCheck:
    """Simulate Shepp-Logan projections with the true geometry and reconstruct them three ways.

    Parameters
    ----------
    true_geometry : ScannerGeometry
    det : DetectorGrid
        The detector of the reconstruction (a coarse one keeps it fast).
    angles_deg : array_like
    size : int
        Volume of size^3 voxels covering ``fov_mm`` (default: what the detector sees at the axis).
    calibrated : ScannerGeometry, optional
        The calibrated geometry; omitted: only perfect and nominal.
    phantom_scale_mm : float, optional
        RTK's Shepp-Logan scale (the outer ellipsoid's semi-axes are 0.69, 0.92, 0.9 of it).
    """
    itk, rtk = load_itk_rtk()
    ImageType = itk.Image[itk.F, 3]
    angles = np.asarray(angles_deg, dtype=float)
    F = true_geometry.source
    sad = float(np.hypot(F[0], F[1]))
    mag = true_geometry.D_mm / sad
    if fov_mm is None:
        half_det = 0.5 * min(det.shape[0] * det.pitch_row, det.shape[1] * det.pitch_col)
        fov_mm = 2 * 0.8 * half_det / mag  # stay inside what every view sees
    scale = phantom_scale_mm or 0.4 * fov_mm
    sp = fov_mm / size
    vol_origin = [-(size - 1) / 2 * sp] * 3
    t = {}
    t0 = time.perf_counter()
    pf = rtk_projection_frame(det)
    geo_true = rtk_geometry(true_geometry, det, angles)
    src = _image_source(itk, rtk, pf["origin"], pf["spacing"], [det.shape[1], det.shape[0], angles.size])
    sl = rtk.SheppLoganPhantomFilter[ImageType, ImageType].New()
    sl.SetInput(src.GetOutput())
    sl.SetGeometry(geo_true)
    sl.SetPhantomScale(scale)
    sl.Update()
    proj = sl.GetOutput()
    t["projections"] = time.perf_counter() - t0
    vol = _image_source(itk, rtk, vol_origin, [sp] * 3, [size] * 3)
    draw = rtk.DrawSheppLoganFilter[ImageType, ImageType].New()
    draw.SetInput(vol.GetOutput())
    draw.SetPhantomScale(scale)
    draw.Update()
    ref = itk.array_from_image(draw.GetOutput())
    geoms = {"perfect": true_geometry, "nominal": nominal_geometry(true_geometry, det)}
    if calibrated is not None:
        geoms["calibrated"] = calibrated
    mask = _seen_by_all_views(true_geometry, det, angles, size, sp)
    vols, rmse = {}, {}
    for name, g in geoms.items():
        if progress:
            progress(name)
        t0 = time.perf_counter()
        fdk = rtk.FDKConeBeamReconstructionFilter[ImageType].New()
        fdk.SetInput(0, vol.GetOutput())
        fdk.SetInput(1, proj)
        fdk.SetGeometry(geo_true if name == "perfect" else rtk_geometry(g, det, angles))
        fdk.GetRampFilter().SetTruncationCorrection(0.0)
        fdk.GetRampFilter().SetHannCutFrequency(0.0)
        fdk.Update()
        rec = itk.array_from_image(fdk.GetOutput())
        t[f"fdk_{name}"] = time.perf_counter() - t0
        vols[name] = rec
        rmse[name] = float(np.sqrt(np.mean((rec - ref)[mask] ** 2)))
    return ReconstructionCheck(rmse=rmse, volumes=vols, phantom=ref, seconds=t, geometries=geoms, voxel_mm=sp,
                               mask=mask)


def _seen_by_all_views(g: ScannerGeometry, det: DetectorGrid, angles, size, sp) -> np.ndarray:
    """Voxels (RTK array order Z, Y, X) that project inside the detector in every view."""

    c = (np.arange(size) - (size - 1) / 2) * sp
    Z, Y, X = np.meshgrid(c, c, c, indexing="ij")
    rtk_pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    pts = rtk_pts @ R_conecal2rtk  # RTK -> conecal (inverse of a rotation is its transpose)
    ok = np.ones(len(pts), dtype=bool)
    sub = angles[:: max(1, angles.size // 24)]
    nr, nc = det.shape
    for a in sub:
        rc = det.uv_to_px(g.project(pts, math.radians(a)))
        ok &= (rc[:, 0] >= 0) & (rc[:, 0] <= nr - 1) & (rc[:, 1] >= 0) & (rc[:, 1] <= nc - 1)
    return ok.reshape(size, size, size)


def save_slices(check: ReconstructionCheck, path) -> None:
    """Central slices (axial: perpendicular to the rotation axis; and along the axis) side by side."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = ["phantom"] + list(check.volumes)
    vols = [check.phantom] + [check.volumes[n] for n in check.volumes]
    n = check.phantom.shape[0]
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 6.4))
    vmin, vmax = 0.95, 1.1  # Shepp-Logan soft-tissue window
    for j, (name, v) in enumerate(zip(names, vols)):
        # RTK array order (Z, Y, X); Y is the rotation axis. Axial slice: Y = centre.
        axes[0, j].imshow(v[:, n // 2, :], cmap="gray", vmin=vmin, vmax=vmax, origin="lower")
        axes[1, j].imshow(v[n // 2, :, :], cmap="gray", vmin=vmin, vmax=vmax, origin="lower")
        title = name if name == "phantom" else f"{name}\nRMSE {check.rmse[name]:.4f}"
        axes[0, j].set_title(title)
        for ax in axes[:, j]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("central axial slice")
    axes[1, 0].set_ylabel("slice along the axis")
    fig.suptitle("FDK (RTK, CPU) of the Shepp-Logan phantom, projections through the misaligned scanner")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
