"""The labels of a point set's shadows: tracks over the rotation, matched to the phantom's design.

The shadows found in every image (:mod:`conecal.imaging.shadows`) are linked into tracks
(:func:`conecal.imaging.track.link_tracks`), re-expressed on the ideal detector of a rough
geometry (the manifest's nominal, else :func:`nominal_from_tracks`: section 5's circle of the
longest track) and assigned to the phantom's labels by the geometry they imply
(:func:`conecal.imaging.label.label_tracks`); a phantom of unknown coordinates gets
provisional points (:func:`conecal.imaging.label.provisional_points`). This sits on the
calibration floor because the rough geometry comes from section 5.
"""

from __future__ import annotations

from dataclasses import replace
import math
import time

import numpy as np

from conecal.calibration.section5 import beta_zero_geometry, rational_fit_coefficients
from conecal.errors import ConecalError
from conecal.imaging.label import label_tracks, provisional_points
from conecal.imaging.track import link_tracks
from conecal.imaging.triangulate import track_points
from conecal.model.geometry import ScannerGeometry

__all__ = ["nominal_from_tracks", "ideal_tracks", "label_point_set"]


def nominal_from_tracks(uv_tracks: np.ndarray, angles_deg) -> ScannerGeometry:
    """A rough geometry from the tracks alone, for labelling: the circle of the longest track.

    The track of one point over a rotation gives D, P and gamma (section 5, eq. 46, with
    beta = 0) whatever the point's radius; the returned geometry is that of a point of radius
    1 mm (the scene scale is fixed later from the design, see :func:`ideal_tracks`).

    Parameters
    ----------
    uv_tracks : ndarray, shape (n_tracks, n_views, 2)
        NaN where a track is absent.
    angles_deg : array_like, shape (n_views,)

    Returns
    -------
    ScannerGeometry

    Raises
    ------
    ConecalError
        When no track is seen in six views or more.
    """
    ok = np.all(np.isfinite(uv_tracks), axis=-1)
    ang = np.radians(np.asarray(angles_deg, dtype=float))
    last = None
    for i in np.argsort(-ok.sum(1))[:4]:
        sel = ok[i]
        if sel.sum() < 6:
            break
        try:
            coef, _ = rational_fit_coefficients(ang[sel], uv_tracks[i, sel], 1.0)
            return beta_zero_geometry(coef, 1.0).geometry
        except ConecalError as exc:
            last = exc
    raise ConecalError("no track is long enough (six views or more) to estimate the geometry for labelling"
                       + (f" ({last})" if last else "") + "; give the scanner's nominal geometry in the manifest")


def ideal_tracks(uv_tracks: np.ndarray, geometry: ScannerGeometry) -> tuple[np.ndarray, float]:
    """Detector positions re-expressed on the ideal detector of ``geometry``'s source.

    Each (u, v) defines a ray from the source; the ray meets the plane perpendicular to the
    source-to-axis line at distance D from the source at (u', v'), the coordinates of the ideal
    scanner of :mod:`conecal.imaging.triangulate` (source on +x, u' along +y, v' along +z, the
    principal point at 0) after a turn of the frame about z that puts the source on x (a
    constant offset of the stage angle, which the labelling does not see).

    Returns
    -------
    uv_ideal : ndarray, the shape of ``uv_tracks``
    sod_mm : float
        The source-to-axis distance of ``geometry``.
    """
    pose = geometry.pose(0.0)
    F = np.asarray(pose.source_mm, dtype=float)
    phi = math.atan2(F[1], F[0])
    c, s = math.cos(-phi), math.sin(-phi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    uv = np.asarray(uv_tracks, dtype=float)
    Q = pose.detector_origin_mm + uv[..., :1] * pose.u_axis + uv[..., 1:2] * pose.v_axis
    d = (Q - F) @ Rz.T
    sod = float(np.hypot(F[0], F[1]))
    t = -geometry.D_mm / d[..., 0]  # the ray reaches x = sod - D
    return np.stack([t * d[..., 1], t * d[..., 2]], -1), sod


def label_point_set(found, images, ph, det, nominal, warnings, left_out):
    """Track the shadows of a point set over the views and label the tracks.

    Parameters
    ----------
    found : list of dict
        Stage 1's record of each image (:func:`conecal.imaging.shadows.find_in_image`).
    images : list of ScanImage
    ph : PointSet or UnknownPointSet
    det : DetectorGrid
    nominal : ScannerGeometry or None
        A rough geometry; default: one from the tracks (:func:`nominal_from_tracks`).
    warnings, left_out : list
        Appended to.

    Returns
    -------
    entries : list of [angle, shift, label, Localisation, I0, image]
    summary : dict
        Tracks, the nominal used, notes, equivalent labellings, unlabelled tracks.
    """
    n = len(images)
    dets, flags = [], []
    for r in found:
        uv, fl = [], []
        for loc in r["locs"]:
            if isinstance(loc, str):
                continue
            uv.append(det.px_to_uv(loc.row, loc.col))
            fl.append("edge" if "partly off the detector" in loc.flags else
                      "merged" if "overlapping another shadow" in loc.flags else None)
        dets.append(np.array(uv, dtype=float).reshape(-1, 2))
        flags.append(fl)
    angles = np.array([im.angle_deg for im in images])
    t0 = time.perf_counter()
    tracks = link_tracks(dets, angles, flags=flags)
    t_track = time.perf_counter() - t0
    for view, idx, reason in tracks.unassigned:
        left_out.append({"image": images[view].file.name, "angle_deg": float(angles[view]), "reason": reason})
    if tracks.n_tracks == 0:
        raise ConecalError("no marker could be followed over the views; check the angles and the images")
    # an unknown-coordinate phantom with a rough guess is labelled against the guess
    known = getattr(ph, "coordinates_known", True) or bool(getattr(ph, "points", None))
    g_nom = nominal or nominal_from_tracks(tracks.uv_mm, angles)
    uv_ideal, sod = ideal_tracks(tracks.uv_mm, g_nom)
    ideal = replace(tracks, uv_mm=uv_ideal)
    if nominal is None and known and len(ph.labels) > 1:  # the scene scale from the design's spread
        design = np.array([ph.points[k] for k in ph.labels])
        X = track_points(ideal, angles, Fx_mm=sod, D_mm=g_nom.D_mm, refine=False)
        X = X[np.all(np.isfinite(X), axis=1)]
        spread = float(np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean())) if len(X) > 1 else 0.0
        if spread > 0:
            sod *= float(np.sqrt(((design - design.mean(0)) ** 2).sum(1).mean())) / spread
    nom = {"Fx_mm": sod, "D_mm": float(g_nom.D_mm), "principal_point_mm": [0.0, 0.0]}  # the ideal scanner
    summary = {"tracks": int(tracks.n_tracks), "nominal": nom, "seconds_track": t_track}
    if known:
        # phantoms stand upright on the stage: first the labellings that keep the design's +h up
        lab = label_tracks(ideal, angles, ph.points, **nom, max_tilt_deg=60.0)
        if not lab.label_of_track:
            lab = label_tracks(ideal, angles, ph.points, **nom)
        label_of_track = dict(lab.label_of_track)
        summary.update(notes=list(lab.notes), rms_mm=float(lab.rms_mm), equivalent=len(lab.equivalent),
                       unlabelled_tracks=[int(t) for t in lab.unlabelled_tracks])
        if len(lab.equivalent) > 1:
            warnings.append(f"the phantom's design is symmetric for these data: {len(lab.equivalent)} equivalent "
                            "labellings; one was picked (the geometry is the same; the label names may be shifted)")
        if lab.unlabelled_tracks:
            warnings.append(f"{len(lab.unlabelled_tracks)} track(s) match no marker of the phantom; left out")
    else:
        pts, track_of_label = provisional_points(ideal, angles, **nom)
        label_of_track = {t: lab for lab, t in track_of_label.items()}
        summary.update(notes=["coordinates unknown: tracks named from the top down"], provisional_points_mm=pts)
    entries = []
    for t, label in label_of_track.items():
        for k in range(n):
            j = int(tracks.detection_index[t, k])
            if j < 0:
                continue
            locs = [loc for loc in found[k]["locs"] if not isinstance(loc, str)]
            entries.append([images[k].angle_deg, images[k].shift_mm, label, locs[j], found[k]["I0"], images[k]])
    return entries, summary
