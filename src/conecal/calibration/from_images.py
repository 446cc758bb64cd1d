"""From images to measurements: find, track, label and localise the markers of a scan.

The stages (each timed in :attr:`DetectionResult.timings`):

1. **read and find** (every image on its own, on the executor's workers:
   :func:`conecal.imaging.shadows.find_in_image`): attenuation with the flat and dark fields,
   connected shadows, and a geometry-free localiser (attenuation-weighted centroids for
   balls, the paper's line fit for cones);
2. **track and label**: one marker per image (translation stage) is labelled by the manifest;
   the six shadows of an octahedron by the concurrency of opposite vertices
   (:mod:`conecal.calibration.labelling`); one ball by itself; any other point set by linking
   the shadows into tracks over the rotation and assigning tracks to the phantom's labels by
   the geometry they imply (:func:`conecal.calibration.point_labels.label_point_set`); shadows
   that cannot be linked or labelled are reported and left out;
3. **first calibration** from the geometry-free positions (its analytic start computed once:
   the later passes and :func:`conecal.calibration.scan_calibration.calibrate_scan` start there);
4. **localise** every marker once more with the model fit of its shadow at that geometry
   (:func:`conecal.imaging.localise.fit_marker`; on the executor's workers), which removes the perspective
   bias of centroids and the tip bias of the line fit; markers whose predicted shadows merge
   with another's are flagged and left out of that view, never mislabelled.

The per-image stages run on any :class:`concurrent.futures.Executor` (:func:`conecal.parallel.map_ordered`):
their tasks carry the images' paths and a few parameters (:class:`~conecal.imaging.shadows.ShadowSearch`,
:class:`ModelFit`), the workers read the images themselves (docs/executors.md).

This room sits on the calibrate floor because stage 4 needs a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np
from tqdm import tqdm

from conecal.calibration.labelling import label_views
from conecal.calibration.pipeline import auto_method, calibrate_best, without_duplicate_views
from conecal.calibration.start import AnalyticStart, analytic_start
from conecal.calibration.marker_size import SIZE_TOLERANCE, check_marker_size, size_problem
from conecal.calibration.point_labels import label_point_set
from conecal.errors import ConecalError, InconsistentDataError
from conecal.imaging.fields import ImageSource, absolute_image, image_source, normalised_image
from conecal.imaging.localise import fit_marker
from conecal.imaging.projections import check_fields
from conecal.imaging.shadows import ShadowSearch, clip_level, find_in_image, shadow_diameter_px
from conecal.io.formats import geometry_from_dict
from conecal.io.images import read_image
from conecal.io.scan import load_scan
from conecal.measurements import Measurements, View, same_angle
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import Marker
from conecal.model.phantoms import PointPhantom, UnknownPointSet
from conecal.parallel import chunk_limit, map_ordered

__all__ = ["DetectionResult", "ModelFit", "detect_scan", "left_out_warnings",
           "nominal_of_manifest"]


@dataclass
class DetectionResult:
    """What :func:`detect_scan` found.

    Attributes
    ----------
    measurements : Measurements
        The labelled marker positions of the last pass (with ``quality`` per marker).
    first_pass : Measurements
        The geometry-free positions.
    warnings : list of str
    geometry_first_pass : ScannerGeometry or None
    timings : dict
        Wall time (s) of each stage: ``read_find``, ``track_label`` (of which ``track`` and
        ``label`` for point sets), ``calibrate_first``, ``localise``; and the processor time
        summed over the workers of reading (``cpu_read``) and finding (``cpu_find``).
    labelling : dict
        How tracks were labelled (notes, equivalent labellings, unlabelled tracks), for point sets.
    left_out : list of dict
        Shadows left out: image, reason.
    start : AnalyticStart or None
        The analytic start of the first calibration (computed once: every later refinement of
        the scan starts there).
    """

    measurements: Measurements
    first_pass: Measurements
    warnings: list
    geometry_first_pass: ScannerGeometry | None
    timings: dict = field(default_factory=dict)
    labelling: dict = field(default_factory=dict)
    left_out: list = field(default_factory=list)
    start: AnalyticStart | None = None


# -- stage 4 on one image (runs on the executor's workers: small inputs, small records back) ------
@dataclass(frozen=True)
class ModelFit:
    """What a worker needs for the model fit of one image's markers (a few hundred bytes).

    ``supersample``: the sub-pixel rays per side of a simulated scan's pixels (its manifest's
    ``acquisition.supersample``), so that the model averages each pixel as the images did; None
    (a real detector, which integrates over its pixels) keeps :func:`fit_marker`'s 4.
    """

    source: ImageSource
    detector: DetectorGrid
    marker: Marker
    blur_px: float | None
    fit_size: bool
    supersample: int | None = None

    def options(self) -> dict:
        """The keywords of :func:`fit_marker` that this scan sets."""
        return {"blur_px": self.blur_px, "fit_size": self.fit_size,
                **({"supersample": self.supersample} if self.supersample else {})}


def _model_fit(scan) -> ModelFit:
    return ModelFit(source=image_source(scan), detector=scan.detector, marker=scan.marker, blur_px=scan.blur_px,
                    fit_size=not scan.marker_size_known, supersample=scan.supersample)


def _clipped_in_window(img, clip, window) -> str | None:
    """A flag when the fitted window holds pixels at the image's clipping level."""
    if clip is None or not window:
        return None
    r0, r1, c0, c1 = (max(int(b), 0) for b in window)
    n = int(np.count_nonzero(img[r0:r1 + 1, c0:c1 + 1] >= clip[0]))
    return f"saturated: {n} pixel(s) of the fitted window clipped at {clip[0]:g}" if n else None


def _fit_in_image(args):
    """Stage 4 for one image: the model fit of each of its markers at the given geometry."""
    fit, file, jobs = args
    img = read_image(file, fit.source.shape)
    clip = clip_level(img)
    raw = normalised_image(fit.source, file, img)
    out = []
    for lab, loc, I0, pose, depth, others in jobs:
        try:
            f = fit_marker(raw, I0, pose, fit.detector, fit.marker, (loc.row, loc.col), depth, others=others,
                           **fit.options())
            f.flags = sorted(set(f.flags) | {x for x in loc.flags if not x.startswith(("poor fit", "the fit moved"))})
            sat = _clipped_in_window(img, clip, f.info.get("window"))
            if sat:
                f.flags = sorted(set(f.flags) | {sat})
            out.append((lab, f))
        except ConecalError as exc:
            loc.flags.append(f"model fit failed: {exc}")
            out.append((lab, loc))
    return out


def _usable_views(meas: Measurements, scan, n_images: int, left_out: list) -> None:
    """Refuses measurements with fewer than two stage angles, naming the images left out and why."""
    angles = []
    for v in meas.views:
        if not any(same_angle(v.angle_deg, a) for a in angles):
            angles.append(v.angle_deg)
    if len(angles) >= 2 or (len(meas.views) == 1 and n_images == 1):
        return
    why = "; ".join(f"{d['image']}: {d['reason']}" for d in left_out if "label" not in d)[:300]
    raise ConecalError(
        f"{scan.path}: of {n_images} image(s), the markers were found at {len(angles)} stage angle(s) "
        f"({', '.join(f'{a:g}' for a in angles)} deg); a geometry needs views at two or more angles"
        + (f" (left out: {why})" if why else "") + "; check the images and their angles")


# -- measurements from entries -------------------------------------------------------------------
def _std_mm(loc, det: DetectorGrid):
    sr, sc = loc.std_px
    if not (math.isfinite(sr) and math.isfinite(sc)):
        return None
    return [sc * det.pitch_col, sr * det.pitch_row]


def _group_views(entries, phantom, det) -> Measurements:
    """entries: list of [angle, shift, label, Localisation, I0, image]; one View per image holding every marker,
    one per (angle, shift) for images of one marker each (a translation stage); ordered by angle and shift.

    Two images of every marker at one angle are two views (two exposures), never one view whose
    markers overwrite each other."""
    views = {}
    for a, s, lab, loc, _, im in entries:
        key = (round(a, 9), round(s, 9), str(im.file) if im.marker is None else None)
        v = views.setdefault(key, {"markers": {}, "quality": {}, "images": []})
        v["markers"][lab] = np.asarray(det.px_to_uv(loc.row, loc.col), dtype=float)
        v["quality"][lab] = {**loc.to_dict(), "std_mm": _std_mm(loc, det)}
        if im.file.name not in v["images"]:
            v["images"].append(im.file.name)
    order = sorted(views, key=lambda k: (k[0], k[1], k[2] or ""))
    out = [View(angle_deg=k[0], shift_mm=k[1], markers=views[k]["markers"],
                extra={"quality": views[k]["quality"], "images": views[k]["images"]}) for k in order]
    return Measurements(phantom=phantom, views=tuple(out))


def _missing_reasons(v, missing, left_out) -> str:
    """Why the markers ``missing`` of view ``v`` are absent, from the detection's record of what it left out."""
    out = []
    for lab in missing:
        why = next((d["reason"] for d in left_out if d.get("label") == lab and d["image"] in v.extra["images"]), None)
        out.append(f"{lab} ({why or 'not found or not labelled'})")
    return ", ".join(out)


def _to_meas(entries, ph, det, warnings, left_out=()) -> Measurements:
    m = _group_views(entries, ph, det)
    if _is_point_set(ph):  # a point set's views may omit markers
        views = [v for v in m.views if v.markers]
    else:
        views = [v for v in m.views if len(v.markers) == len(ph.labels)]
        for v in m.views:
            if len(v.markers) < len(ph.labels):
                missing = [k for k in ph.labels if k not in v.markers]
                warnings.append(f"view at {v.angle_deg:g} deg (shift {v.shift_mm:g} mm, {', '.join(v.extra['images'])}) "
                                f"left out: marker(s) {_missing_reasons(v, missing, left_out)} missing, and the "
                                f"{ph.kind} needs every marker in a view")
    if not views:
        raise ConecalError("no view has all the phantom's markers; check the scan (markers off the detector?)")
    return Measurements(phantom=ph, views=tuple(views))


# -- the pipeline ----------------------------------------------------------------------------------
def _first_pass_entries(scan, images, found, ph, warnings, left_out, nominal):
    """Stage 2: labelled geometry-free localisations as entries [angle, shift, label, loc, I0, image]."""
    det = scan.detector
    entries, multi, summary = [], [], {}
    clipped = [(im, r["saturated"]) for im, r in zip(images, found) if r["saturated"]]
    if clipped:
        names = ", ".join(im.file.name for im, _ in clipped[:4]) + (" ..." if len(clipped) > 4 else "")
        levels = sorted({lv for _, (lv, _) in clipped})
        warnings.append(f"{len(clipped)} of {len(images)} image(s) clipped (saturated) at "
                        f"{', '.join(f'{lv:g}' for lv in levels[:3])} ({names}; up to "
                        f"{100 * max(f for _, (_, f) in clipped):.3g} % of their pixels): markers whose fitted window "
                        "reaches the clipped pixels are flagged 'saturated' and may be biased")
    for im, r in zip(images, found):
        locs = [x for x in r["locs"] if not isinstance(x, str)]
        for x in r["locs"]:
            if isinstance(x, str):
                left_out.append({"image": im.file.name, "angle_deg": im.angle_deg, "reason": x})
        if im.marker is not None:
            if not locs:
                warnings.append(f"{im.file.name}: no marker shadow found (off the detector?); marker left out")
                left_out.append({"image": im.file.name, "angle_deg": im.angle_deg, "reason": "no shadow found"})
                continue
            loc = locs[0]
            if len(r["blobs"]) > 1:
                loc.flags.append(f"{len(r['blobs']) - 1} other shadow(s) in the image")
            entries.append([im.angle_deg, im.shift_mm, im.marker, loc, r["I0"], im])
        elif ph.labelling == "single":
            if not locs:
                warnings.append(f"{im.file.name}: no shadow of the ball found (off the detector?); view left out")
                left_out.append({"image": im.file.name, "angle_deg": im.angle_deg, "reason": "no shadow found"})
                continue
            entries.append([im.angle_deg, im.shift_mm, "p", locs[0], r["I0"], im])
            if len(locs) > 1:
                warnings.append(f"{im.file.name}: {len(locs)} shadows for one ball; the largest taken")
        elif ph.labelling == "views":
            if len(locs) != len(ph.labels):
                warnings.append(f"{im.file.name}: {len(locs)} shadows found, {len(ph.labels)} expected; image left out")
                left_out.append({"image": im.file.name, "angle_deg": im.angle_deg,
                                 "reason": f"{len(locs)} shadows found, {len(ph.labels)} expected"})
                continue
            multi.append((im, locs, r["I0"]))
    if multi:
        uv_views = [np.array([det.px_to_uv(loc.row, loc.col) for loc in locs]) for _, locs, _ in multi]
        labs = label_views(uv_views, [math.radians(im.angle_deg) for im, _, _ in multi], ph.delta_mm)
        for (im, locs, I0), lab in zip(multi, labs):
            for name, idx in lab.items():
                entries.append([im.angle_deg, im.shift_mm, name, locs[idx], I0, im])
    if _is_point_set(ph) and any(im.marker is None for im in images):
        sel = [k for k, im in enumerate(images) if im.marker is None]
        e, summary = label_point_set([found[k] for k in sel], [images[k] for k in sel], ph, det, nominal,
                                      warnings, left_out)
        entries += e
    return entries, summary


def _merged(pred_px: dict, radius_px: float) -> set:
    """Labels whose predicted shadow centres lie within 1.5 shadow radii of another's (heavily merged)."""
    labs = list(pred_px)
    if len(labs) < 2:
        return set()
    P = np.array([pred_px[k] for k in labs])
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return {labs[i] for i in np.flatnonzero(d.min(1) < 1.5 * radius_px)}


def _model_jobs(entries, r, ph, scan, warnings, left_out):
    """Stage 4 inputs: per image, the markers to fit with their poses, depths and neighbours."""
    det, mk = scan.detector, scan.marker
    g = r.geometry
    pts = _points_of(ph, r)
    by_image: dict = {}
    for a, s, lab, loc, I0, im in entries:
        by_image.setdefault(im.file, (im, []))[1].append((a, s, lab, loc, I0))
    jobs = []
    for f, (im, items) in sorted(by_image.items(), key=lambda kv: str(kv[0])):
        a, s = items[0][0], items[0][1]
        pose = g.pose(math.radians(a), s, r.shift_direction if s else None)
        merged = set()
        if im.marker is None and len(pts) > 1 and mk.kind == "ball":
            pred = {lab: det.uv_to_px(g.project(P[None], math.radians(a), s, r.shift_direction if s else None)[0])
                    for lab, P in pts.items()}
            mag = g.D_mm / max(np.linalg.norm(next(iter(pts.values())) - pose.source_mm), 1e-9)
            merged = _merged(pred, mk.radius_mm * mag / min(det.pitch_row, det.pitch_col))
        todo = []
        for _, _, lab, loc, I0 in items:
            if lab in merged:
                left_out.append({"image": im.file.name, "angle_deg": float(a), "label": lab,
                                 "reason": "merged with another shadow"})
                continue
            P = pts[lab]
            Q = det.pixel_position(pose, loc.row, loc.col)
            depth = float(np.linalg.norm(P - pose.source_mm) / np.linalg.norm(Q - pose.source_mm))
            others = [] if im.marker is not None else [(mk, pts[o]) for o in pts if o != lab]
            todo.append((lab, loc, I0, pose, depth, others))
        if todo:
            jobs.append((im, todo))
    return jobs


def _points_of(ph, r) -> dict:
    """The phantom's points at stage angle 0 (Oxyz) from a refinement (or analytic) result."""
    if isinstance(getattr(r, "points_mm", None), dict):  # the analytic CalibrationResult
        return {k: np.asarray(v, dtype=float) for k, v in r.points_mm.items()}
    if isinstance(ph, PointPhantom):
        return {"p": np.asarray(r.point_mm, dtype=float)}
    if r.phantom_points_mm is not None:
        return {k: np.asarray(r.phantom_center_mm) + r.R_phantom2scanner @ np.asarray(v)
                for k, v in r.phantom_points_mm.items()}
    return ph.points_mm(r.phantom_center_mm, r.R_phantom2scanner)


def detect_scan(path, *, passes: int | None = None, progress: bool = False, localiser: str = "auto",
                workers: int | None = None, nominal: dict | None = None, refine_options: dict | None = None,
                executor=None) -> DetectionResult:
    """Find, track, label and localise the markers of a scan (see the module's stages).

    Parameters
    ----------
    path : str or Path
        The scan manifest (or its folder).
    passes : int, optional
        1: geometry-free localisers only; 2: then the model fit at the first geometry; 3: one
        more model fit at the second geometry. Default: 3 for cones (the line fit's first
        geometry is rougher), 2 for balls.
    progress : bool
        Progress bars with an ETA on stderr.
    localiser : {"auto", "baseline", "model"}
        ``baseline`` stops after the geometry-free localisers.
    workers : int, optional
        Processes of the default pool for the per-image work; default: every core this process may use.
    nominal : ScannerGeometry, optional
        A rough geometry for labelling a point set's tracks; default: the manifest's
        ``nominal`` geometry, else one estimated from the tracks (:func:`conecal.calibration.point_labels.nominal_from_tracks`).
    refine_options : dict, optional
        Passed to :func:`conecal.calibration.pipeline.calibrate_best` between passes (``fixed``, ...).
    executor : concurrent.futures.Executor, optional
        Runs the per-image work instead of the default pool (:func:`conecal.parallel.map_ordered`).

    Returns
    -------
    DetectionResult

    Raises
    ------
    ConecalError
        When no marker can be localised or labelled.

    Examples
    --------
    >>> from conecal.calibration.from_images import detect_scan  # doctest: +SKIP
    >>> res = detect_scan("scan/scan.json", progress=True)  # doctest: +SKIP
    """
    if localiser not in ("auto", "baseline", "model"):
        raise ConecalError(f"unknown localiser {localiser!r}; choose auto, baseline or model")
    if executor is not None and workers is not None:
        raise ConecalError("workers and an executor exclude each other: the executor has its own workers")
    scan = load_scan(path)
    det, ph, mk = scan.detector, scan.phantom, scan.marker
    nominal = nominal or nominal_of_manifest(scan.raw)
    warnings, left_out, timings = [], [], {}
    images = list(scan.images)  # each image once, no flat or dark among them (load_scan)
    check_fields(scan, images, *(read_image(f, det.shape, allow_constant=True) if f else None
                                 for f in (scan.flat, scan.dark)))
    t0 = time.perf_counter()
    search = ShadowSearch(source=image_source(scan), marker=mk, diameter_px=shadow_diameter_px(mk, det, nominal),
                          check_overlap=ph.labelling == "views")
    tasks = [(search, absolute_image(im.file), im.marker is not None) for im in images]  # paths, not images
    max_chunk = chunk_limit(det.shape[0] * det.shape[1])  # images per task, by their size
    with tqdm(total=len(images), desc="finding markers", unit="image", disable=not progress) as bar:
        found = list(map_ordered(find_in_image, tasks, workers, bar, executor=executor, max_chunk=max_chunk))
    timings["read_find"] = time.perf_counter() - t0
    timings["cpu_read"] = float(sum(r["seconds_read"] for r in found))
    timings["cpu_find"] = float(sum(r["seconds_find"] for r in found))
    t0 = time.perf_counter()
    entries, summary = _first_pass_entries(scan, images, found, ph, warnings, left_out, nominal)
    timings["track_label"] = time.perf_counter() - t0
    if "seconds_track" in summary:
        timings["track"] = summary["seconds_track"]
        timings["label"] = timings["track_label"] - summary["seconds_track"]
    if not entries:
        raise ConecalError("no marker could be localised in the scan")
    first = _to_meas(entries, _phantom_for(ph, summary), det, warnings, left_out)
    _usable_views(first, scan, len(images), left_out)
    ph = first.phantom
    if (passes is not None and passes < 2) or localiser == "baseline":
        first = _with_report(first, summary, left_out, timings)
        warnings += left_out_warnings(left_out, images, found)
        return DetectionResult(measurements=first, first_pass=first, warnings=list(dict.fromkeys(warnings)),
                               geometry_first_pass=None, timings=timings, labelling=summary, left_out=left_out)
    if passes is None:
        passes = 3 if mk.kind == "cone" else 2
    meas, current, g1, start = first, entries, None, None
    timings["calibrate_first"] = timings["localise"] = 0.0
    for _ in range(passes - 1):
        t0 = time.perf_counter()
        if start is None and auto_method(meas) == "refine":  # computed once: the later passes start there too
            start = analytic_start(without_duplicate_views(meas)[0])
        r = calibrate_best(meas, start=start, **(refine_options or {}))
        if r.geometry is None:  # one view of an octahedron: its pose, no scanner geometry to fit the shadows at
            raise ConecalError(f"{scan.path}: one view gives the phantom's pose but no scanner geometry, which the "
                               "model fit of the shadows needs; add views at other angles, or use --localiser baseline")
        g1 = g1 or r.geometry
        timings["calibrate_first"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        jobs = _model_jobs(current, r, ph, scan, warnings, left_out)
        if g1 is r.geometry:  # the first model fit: does the manifest's marker size fit the shadows?
            scan, jobs = _checked_size(scan, jobs, current, r, ph, warnings, left_out)
        fit = _model_fit(scan)
        with tqdm(total=len(jobs), desc="localising markers", unit="image", disable=not progress) as bar:
            fitted = list(map_ordered(_fit_in_image, [(fit, absolute_image(im.file), todo) for im, todo in jobs],
                                      workers, bar, executor=executor, max_chunk=max_chunk))
        current = [[im.angle_deg, im.shift_mm, lab, loc, todo[0][2], im]
                   for (im, todo), res in zip(jobs, fitted) for lab, loc in res]
        meas = _to_meas(current, ph, det, warnings, left_out)
        timings["localise"] += time.perf_counter() - t0
    meas = _with_report(meas, summary, left_out, timings)
    warnings += left_out_warnings(left_out, images, found)
    return DetectionResult(measurements=meas, first_pass=first, warnings=list(dict.fromkeys(warnings)),
                           geometry_first_pass=g1, timings=timings, labelling=summary, left_out=left_out, start=start)


def left_out_warnings(left_out: list, images, found) -> list[str]:
    """What the detection left out, said: images none of whose shadows was kept, and the count of the others by reason.

    An image every shadow of which fails to join the tracks the other views make is not an
    image with a few bad shadows: its stated angle does not fit it (two images' angles swapped,
    a typo) or the image is not of this scan.
    """
    if not left_out:
        return []
    by_image: dict = {}
    for d in left_out:
        by_image.setdefault(d["image"], []).append(d)
    n_found = {im.file.name: sum(1 for x in r["locs"] if not isinstance(x, str)) for im, r in zip(images, found)}
    angle = {im.file.name: im.angle_deg for im in images}
    whole = [name for name, items in by_image.items()
             if n_found.get(name, 0) >= 2 and sum(1 for d in items if "label" not in d) >= n_found[name]]
    out = []
    if whole:
        reasons = sorted({d["reason"] for name in whole for d in by_image[name]})
        out.append(f"no shadow of {len(whole)} image(s) was kept ({', '.join(reasons)}): "
                   + ", ".join(f"{name} ({angle[name]:g} deg)" for name in whole[:6]) + (" ..." if len(whole) > 6 else "")
                   + "; their views are left out: a wrong stated angle (swapped images or angles?) or an image not "
                   "of this scan")
    rest = [d for d in left_out if d["image"] not in whole]
    if rest:
        counts: dict = {}
        for d in rest:
            counts[d["reason"]] = counts.get(d["reason"], 0) + 1
        out.append(f"{len(rest)} shadow(s) of {len({d['image'] for d in rest})} image(s) left out: "
                   + ", ".join(f"{n} {why}" for why, n in sorted(counts.items(), key=lambda kv: -kv[1])[:5])
                   + " (the measurements' detection.left_out lists each)")
    return out


def _checked_size(scan, jobs, current, r, ph, warnings, left_out):
    """The scan and jobs after the size check: refused when the manifest's size is wrong, the shadows' size
    taken when the manifest gives none (and it differs from the default by more than the tolerance)."""
    size = check_marker_size(scan, jobs)
    problem = size_problem(scan, size)
    if problem:
        raise InconsistentDataError(problem)
    if size is None or scan.marker_size_known:
        return scan, jobs
    rad, hgt, _ = size
    mk = scan.marker
    if 1 / SIZE_TOLERANCE <= rad / mk.radius_mm <= SIZE_TOLERANCE:
        return scan, jobs
    scan = replace(scan, marker=replace(mk, radius_mm=rad, height_mm=hgt if mk.kind == "cone" else mk.height_mm))
    warnings.append(f"the manifest gives no marker size; the shadows suggest a radius of {rad:.3g} mm, the fit "
                    "starts there")
    return scan, _model_jobs(current, r, ph, scan, [], [])


def _with_report(meas: Measurements, summary: dict, left_out: list, timings: dict) -> Measurements:
    """The measurements with what the detection did: ``detection`` = labelling, shadows left out, stage times."""
    lab = {k: v for k, v in summary.items() if k != "provisional_points_mm"}
    if "provisional_points_mm" in summary:
        lab["provisional_points_mm"] = {k: [float(x) for x in v] for k, v in summary["provisional_points_mm"].items()}
    report = {"labelling": lab, "left_out": left_out, "seconds": {k: float(v) for k, v in timings.items()}}
    return Measurements(phantom=meas.phantom, views=meas.views, extra={**meas.extra, "detection": report})


def _phantom_for(ph, summary):
    """The phantom of the measurements: an unknown-coordinate set gets the tracks' labels and points as its guess."""
    if getattr(ph, "coordinates_known", True) or "provisional_points_mm" not in summary:
        return ph
    return UnknownPointSet(ph.scale, points=summary["provisional_points_mm"])


def _is_point_set(ph) -> bool:
    return ph.labelling == "tracks"


def nominal_of_manifest(raw: dict) -> ScannerGeometry | None:
    """The manifest's ``nominal`` geometry (a ``conecal/geometry@1``-shaped object), if any."""
    nom = raw.get("nominal") if isinstance(raw, dict) else None
    if not isinstance(nom, dict):
        return None
    try:
        g = geometry_from_dict(nom, "the manifest's nominal geometry")
    except ConecalError:
        return None
    return g
