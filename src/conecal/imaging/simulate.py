"""Simulated scans: X-ray images of a phantom of balls or cones written as a ``conecal/scan@1`` folder."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from conecal.errors import ConecalError
from conecal.io.jsonfile import write_json_atomic
from conecal.io.scan import SCAN_FORMAT, write_tiff
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings, Marker
from conecal.model.phantoms import Octahedron
from conecal.imaging.render import gain_map, simulate_image

__all__ = ["simulate_scan"]


def simulate_scan(out_dir, geometry: ScannerGeometry, det: DetectorGrid, delta_mm: float, marker: Marker, center_mm,
                  R_phantom2scanner, angles_deg, *, shifts_mm=None, shift_direction=None,
                  settings: ImageSettings = ImageSettings(), one_marker_per_image: bool | None = None, flat: bool = False,
                  seed=None, progress: bool = False) -> dict:
    """Write a simulated scan of an octahedron of markers; returns the truth (also the manifest path).

    ``one_marker_per_image`` (default: True for cones, as with the paper's translation stage;
    False for balls, all six in each image).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    gain = gain_map(det, settings, rng.integers(1 << 31)) if settings.gain_sigma > 0 else None
    if (settings.gain_sigma > 0 or settings.dark) and not flat:
        raise ConecalError("a detector gain or dark level needs the flat (and dark) images: simulate with flat=True")
    ph = Octahedron(delta_mm)
    pts = ph.points_mm(center_mm, R_phantom2scanner)
    single = (marker.kind == "cone") if one_marker_per_image is None else bool(one_marker_per_image)
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    shifts = np.zeros_like(angles) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, float), angles.shape)
    images = []
    jobs = []
    for k, (a, s) in enumerate(zip(angles, shifts)):
        if single:
            jobs += [(k, a, s, lab) for lab in ph.labels]
        else:
            jobs.append((k, a, s, None))
    it = jobs
    if progress:
        it = tqdm(jobs, desc="simulating images", unit="image")
    for k, a, s, lab in it:
        mks = [(marker, pts[lab])] if lab else [(marker, p) for p in pts.values()]
        img = simulate_image(geometry, det, mks, math.radians(a), shift_mm=s, shift_direction=shift_direction,
                             settings=settings, rng=rng, gain=gain)
        name = f"v{k:03d}" + (f"_{lab}" if lab else "") + ".tif"
        write_tiff(out / name, img)
        entry = {"file": name, "angle_deg": float(a), "shift_mm": float(s)}
        if lab:
            entry["marker"] = lab
        images.append(entry)
    flat_name = dark_name = None
    if flat:
        # the flat is the mean of 16 open-beam frames, so that its own noise matters little
        expect = np.full(det.shape, float(settings.I0)) * (gain if gain is not None else 1.0)
        f = rng.poisson(16 * expect).astype(float) / 16 + settings.dark
        flat_name = write_tiff(out / "flat.tif", f)
        if settings.dark:
            dark_name = write_tiff(out / "dark.tif", np.full(det.shape, float(settings.dark)))
    manifest = {
        "format": SCAN_FORMAT, "detector": det.to_spec(),
        "phantom": {"kind": "octahedron", "delta_mm": float(delta_mm), **marker.to_spec()},
        "acquisition": {"I0": settings.I0, "blur_px": settings.blur_px, "supersample": settings.supersample,
                        "focal_spot_mm": settings.focal_spot_mm, "gain_sigma": settings.gain_sigma,
                        "dark": settings.dark, "simulated": True},
        "flat": flat_name, "dark": dark_name, "images": images,
    }
    path = write_json_atomic(out / "scan.json", manifest)
    truth_pts = {lab: p.tolist() for lab, p in pts.items()}
    return {"manifest": str(path), "geometry": geometry, "center_mm": np.asarray(center_mm, float).tolist(),
            "R_phantom2scanner": np.asarray(R_phantom2scanner).tolist(), "points_mm": truth_pts,
            "shift_direction": None if shift_direction is None else list(map(float, shift_direction))}
