"""Simulated scans: X-ray images of a phantom of balls or cones written as a ``conecal/scan@1`` folder."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from conecal.errors import ConecalError
from conecal.io.jsonfile import write_json_atomic
from conecal.io.safe import staged_folder
from conecal.io.images import write_tiff
from conecal.io.scan import SCAN_FORMAT
from conecal.io.text import MAX_VIEWS
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings, Marker
from conecal.io.formats import parse_phantom
from conecal.imaging.render import gain_map, simulate_image
from conecal.parallel import map_ordered

__all__ = ["simulate_scan", "simulate_phantom_scan", "cylinder_transmission", "phantom_points"]


def simulate_scan(out_dir, geometry: ScannerGeometry, det: DetectorGrid, delta_mm: float, marker: Marker, center_mm,
                  R_phantom2scanner, angles_deg, *, shifts_mm=None, shift_direction=None,
                  settings: ImageSettings = ImageSettings(), one_marker_per_image: bool | None = None, flat: bool = False,
                  seed=None, progress: bool = False) -> dict:
    """Write a simulated scan of an octahedron of markers; returns the truth (also the manifest path).

    ``one_marker_per_image`` (default: True for cones, as with the paper's translation stage;
    False for balls, all six in each image). The images of one seed are the same as in earlier
    versions (one random stream for all images); see :func:`simulate_phantom_scan` for any phantom.
    """
    spec = {"kind": "octahedron", "delta_mm": float(delta_mm), **marker.to_spec()}
    return simulate_phantom_scan(out_dir, geometry, det, spec, center_mm, R_phantom2scanner, angles_deg,
                                 shifts_mm=shifts_mm, shift_direction=shift_direction, settings=settings,
                                 one_marker_per_image=one_marker_per_image, flat=flat, seed=seed, progress=progress,
                                 _one_stream=True)


def phantom_points(spec: dict, center_mm, R_phantom2scanner) -> tuple[object, dict, Marker]:
    """The phantom object, its points in Oxyz at stage angle 0, and its marker, from a description.

    Parameters
    ----------
    spec : dict
        A phantom description (``conecal phantom`` writes them).
    center_mm, R_phantom2scanner
        The pose at stage angle 0.

    Returns
    -------
    (phantom, {label: point}, Marker)
    """
    ph = parse_phantom({k: v for k, v in spec.items() if k not in ("design", "holder")}, "phantom description")
    if not ph.coordinates_known and not ph.points:
        raise ConecalError("a phantom of unknown coordinates cannot be simulated without its points: give points_mm")
    kind = spec.get("marker", "ball")
    defaults = {"ball": (1.0, 8.0), "cone": (2.0, 8.0)}
    if kind not in defaults:
        raise ConecalError(f"the phantom's marker must be 'ball' or 'cone', not {kind!r}")
    marker = Marker(kind, float(spec.get("marker_radius_mm", defaults[kind][0])),
                    float(spec.get("marker_height_mm", defaults[kind][1])), float(spec.get("marker_mu_per_mm", 0.2)))
    return ph, ph.placed_points(center_mm, R_phantom2scanner), marker


def cylinder_transmission(pose, det: DetectorGrid, axis_xy_mm, radius_mm: float, z_range_mm, mu_per_mm: float,
                          rows=None, cols=None) -> np.ndarray:
    """exp(-mu L) of a plastic cylinder parallel to z (the holder) for every pixel of one view.

    Parameters
    ----------
    pose : ViewPose
        The view, in the object frame (the holder turns with the object).
    det : DetectorGrid
    axis_xy_mm : (x, y)
        The cylinder's axis in the object frame at stage angle 0.
    radius_mm, z_range_mm, mu_per_mm
        Its radius, (z_min, z_max) and attenuation.
    rows, cols : array_like, optional
        The pixels (default: the whole detector).

    Returns
    -------
    ndarray, shape (len(rows), len(cols))

    Examples
    --------
    A 20 mm PMMA-like cylinder on the axis: the central ray crosses about 20 mm of it:

    >>> from conecal.model.section7 import section7_geometry
    >>> det = DetectorGrid.centred((64, 64), 0.5)
    >>> T = cylinder_transmission(section7_geometry().pose(0.0), det, (0.0, 0.0), 10.0, (-20.0, 20.0), 0.02)
    >>> print(f"{T.min():.3f} {T[0, 0]:.1f}")
    0.669 1.0
    """
    rows = np.arange(det.shape[0]) if rows is None else np.asarray(rows)
    cols = np.arange(det.shape[1]) if cols is None else np.asarray(cols)
    R, C = np.meshgrid(rows, cols, indexing="ij")
    Q = det.pixel_position(pose, R, C)  # (nr, nc, 3)
    F = np.asarray(pose.source_mm, dtype=float)
    d = Q - F
    L = np.linalg.norm(d, axis=-1)
    d = d / L[..., None]
    ox, oy = F[0] - axis_xy_mm[0], F[1] - axis_xy_mm[1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (ox * d[..., 0] + oy * d[..., 1])
    cc = ox**2 + oy**2 - radius_mm**2
    disc = b * b - 4 * a * cc
    hit = (disc > 0) & (a > 1e-12)
    sq = np.sqrt(np.where(hit, disc, 0.0))
    a_safe = np.where(hit, a, 1.0)
    t0, t1 = (-b - sq) / (2 * a_safe), (-b + sq) / (2 * a_safe)
    # clip by the z extent: t where F_z + t d_z lies in [z0, z1]
    dz = np.where(np.abs(d[..., 2]) < 1e-12, 1e-12, d[..., 2])
    za, zb = (z_range_mm[0] - F[2]) / dz, (z_range_mm[1] - F[2]) / dz
    lo, hi = np.maximum(t0, np.minimum(za, zb)), np.minimum(t1, np.maximum(za, zb))
    chord = np.where(hit, np.clip(hi - lo, 0.0, None), 0.0)
    return np.exp(-mu_per_mm * chord)


def _check_in_field(geometry, pts: dict, angles) -> None:
    """Every marker must lie between the source and the detector at every angle (else its shadow is fiction)."""
    P = np.array(list(pts.values()))
    for a in np.unique(np.round(angles, 9))[:: max(1, len(angles) // 90)]:
        pose = geometry.pose(math.radians(a))
        n = np.cross(pose.u_axis, pose.v_axis)
        n = n / np.linalg.norm(n)
        sd = (pose.detector_origin_mm - pose.source_mm) @ n  # signed distance source -> detector plane
        s = (P - pose.source_mm) @ n / sd
        if np.any(s <= 0.0) or np.any(s >= 1.0):
            raise ConecalError(f"at {a:g} deg a marker is not between the source and the detector; "
                               "place the phantom nearer the rotation axis")


def _render_one(job):
    geometry, det, mks, a, s, shift_direction, settings, seed, gain, hold = job
    rng = np.random.default_rng(seed)
    img = simulate_image(geometry, det, mks, math.radians(a), shift_mm=s, shift_direction=shift_direction,
                         settings=settings, rng=rng, gain=gain, transmission=_holder(geometry, det, a, s, shift_direction, hold))
    return img


def _holder(geometry, det, a, s, shift_direction, hold):
    if hold is None:
        return None
    pose = geometry.pose(math.radians(a), s, shift_direction)
    return cylinder_transmission(pose, det, hold["axis_xy_mm"], hold["radius_mm"], hold["z_range_mm"], hold["mu_per_mm"])


def simulate_phantom_scan(out_dir, geometry: ScannerGeometry, det: DetectorGrid, phantom: dict, center_mm,
                          R_phantom2scanner, angles_deg, *, shifts_mm=None, shift_direction=None,
                          settings: ImageSettings = ImageSettings(), one_marker_per_image: bool | None = None,
                          flat: bool = False, seed=None, progress: bool = False, workers: int = 1,
                          _one_stream: bool = False) -> dict:
    """Write a simulated scan of any phantom (octahedron, one ball, any point set) to a new folder.

    Parameters
    ----------
    out_dir : str or Path
        The scan folder; it must not exist (or be empty). The scan is written into a temporary
        folder beside it and renamed into place when complete: an error or Ctrl-C leaves nothing.
    geometry : ScannerGeometry
    det : DetectorGrid
    phantom : dict
        A phantom description (``conecal phantom`` writes them; the ``phantom`` object of a
        manifest): ``kind``, the points, ``marker`` and its size, optionally ``holder`` (a
        plastic cylinder about the phantom's h axis: ``radius_mm``, ``height_mm``, ``mu_per_mm``)
        for a smooth, non-flat background.
    center_mm, R_phantom2scanner
        The phantom's pose at stage angle 0 (p0 and A of eq. 10).
    angles_deg : array_like
        Stage angles (any number, any order).
    shifts_mm, shift_direction
        Optional translations along e after the rotation.
    settings : ImageSettings
    one_marker_per_image : bool, optional
        One image per marker (translation stage); default: for cones.
    flat : bool
        Also write a flat (and dark) field.
    seed : int, optional
    progress : bool
        A progress bar with an ETA.
    workers : int
        Processes for the images (each image has its own random stream, so the result does not
        depend on the number of workers).

    Returns
    -------
    dict
        The truth: ``manifest``, ``geometry``, ``center_mm``, ``R_phantom2scanner``, ``points_mm``,
        ``shift_direction``.

    Raises
    ------
    ConecalError
        For an existing non-empty folder, a marker outside the source-detector span, bad settings.
    """
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConecalError(f"{out} exists and is not empty; choose a new folder for the scan")
    if not out.parent.is_dir():
        raise ConecalError(f"cannot write {out}: the folder {out.parent} does not exist; create it first")
    ph, pts, marker = phantom_points(phantom, center_mm, R_phantom2scanner)
    if (settings.gain_sigma > 0 or settings.dark) and not flat:
        raise ConecalError("a detector gain or dark level needs the flat (and dark) images: simulate with flat=True")
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    if angles.size > MAX_VIEWS:
        raise ConecalError(f"{angles.size} views is more than the {MAX_VIEWS} conecal simulates; give fewer angles")
    shifts = np.zeros_like(angles) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, float), angles.shape)
    _check_in_field(geometry, pts, angles)
    hold = None
    if isinstance(phantom.get("holder"), dict):
        h = phantom["holder"]
        A = np.asarray(R_phantom2scanner, dtype=float)
        c = np.asarray(center_mm, dtype=float)
        if abs(A[2, 2]) < 0.999:
            raise ConecalError("the holder is simulated upright only: its h axis must be along the rotation axis")
        hold = {"axis_xy_mm": c[:2], "radius_mm": float(h["radius_mm"]), "mu_per_mm": float(h["mu_per_mm"]),
                "z_range_mm": (c[2] - float(h["height_mm"]) / 2, c[2] + float(h["height_mm"]) / 2)}
    rng = np.random.default_rng(seed)
    gain = gain_map(det, settings, rng.integers(1 << 31)) if settings.gain_sigma > 0 else None
    single = (marker.kind == "cone") if one_marker_per_image is None else bool(one_marker_per_image)
    jobs = []
    for k, (a, s) in enumerate(zip(angles, shifts)):
        jobs += [(k, a, s, lab) for lab in pts] if single else [(k, a, s, None)]
    seeds = np.random.SeedSequence(rng.integers(1 << 63)).spawn(len(jobs)) if not _one_stream else None
    with staged_folder(out) as tmp:
        images = _write_images(tmp, geometry, det, pts, marker, jobs, shift_direction, settings, rng, seeds, gain,
                               hold, progress, workers)
        flat_name = dark_name = None
        if flat:
            # the flat is the mean of 16 open-beam frames, so that its own noise matters little
            expect = np.full(det.shape, float(settings.I0)) * (gain if gain is not None else 1.0)
            f = rng.poisson(16 * expect).astype(float) / 16 + settings.dark
            flat_name = write_tiff(tmp / "flat.tif", f)
            if settings.dark:
                dark_name = write_tiff(tmp / "dark.tif", np.full(det.shape, float(settings.dark)))
        spec = {k: v for k, v in phantom.items()}
        spec.update(marker.to_spec())
        manifest = {
            "format": SCAN_FORMAT, "detector": det.to_spec(), "phantom": spec,
            "acquisition": {"I0": settings.I0, "blur_px": settings.blur_px, "supersample": settings.supersample,
                            "focal_spot_mm": settings.focal_spot_mm, "gain_sigma": settings.gain_sigma,
                            "dark": settings.dark, "simulated": True},
            "flat": flat_name, "dark": dark_name, "images": images,
        }
        write_json_atomic(tmp / "scan.json", manifest)
    return {"manifest": str(out / "scan.json"), "geometry": geometry, "center_mm": np.asarray(center_mm, float).tolist(),
            "R_phantom2scanner": np.asarray(R_phantom2scanner).tolist(),
            "points_mm": {lab: p.tolist() for lab, p in pts.items()},
            "shift_direction": None if shift_direction is None else list(map(float, shift_direction))}


def _write_images(folder, geometry, det, pts, marker, jobs, shift_direction, settings, rng, seeds, gain, hold,
                  progress, workers):
    bar = tqdm(total=len(jobs), desc="simulating images", unit="image", disable=not progress)
    images = []

    def entry(k, a, s, lab, img):
        name = f"v{k:03d}" + (f"_{lab}" if lab else "") + ".tif"
        write_tiff(folder / name, img)
        e = {"file": name, "angle_deg": float(a), "shift_mm": float(s)}
        if lab:
            e["marker"] = lab
        images.append(e)
        bar.update()

    def mks(lab):
        return [(marker, pts[lab])] if lab else [(marker, p) for p in pts.values()]

    if seeds is None:  # one random stream, in order (the octahedron scans of earlier versions)
        for k, a, s, lab in jobs:
            img = simulate_image(geometry, det, mks(lab), math.radians(a), shift_mm=s, shift_direction=shift_direction,
                                 settings=settings, rng=rng, gain=gain,
                                 transmission=_holder(geometry, det, a, s, shift_direction, hold))
            entry(k, a, s, lab, img)
    else:
        work = [(geometry, det, mks(lab), a, s, shift_direction, settings, sd, gain, hold)
                for (k, a, s, lab), sd in zip(jobs, seeds)]
        for (k, a, s, lab), img in zip(jobs, map_ordered(_render_one, work, workers, chunksize=4)):
            entry(k, a, s, lab, img)
    bar.close()
    return images
