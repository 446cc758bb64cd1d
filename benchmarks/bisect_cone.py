"""The cones' localisation bias, commit by commit: the bisection of issue 13's regression.

Two steps, so that old commits only fit (their module paths differ; this file imports whichever
they have):

    python benchmarks/bisect_cone.py render /tmp/cones.npy     # once, with this checkout
    for c in e78efd6 6d327e3 5c5bab5 dd819e3 d251f57 c785182; do
        git worktree add --detach /tmp/old $c
        PYTHONPATH=/tmp/old/src python benchmarks/bisect_cone.py fit /tmp/cones.npy --label $c
        git worktree remove /tmp/old
    done

``render``: the 12 cones of the section 7 scan (two views, one cone per image, I0 = 1e4) by
``tests/independent_render.py`` with a Gaussian PSF of 0.5 px, noise-free. ``fit``: each cone
fitted with that commit's default options (blur given as 0.5 px), started 0.36 px and 0.2 % in
depth off; prints the mean error (row: along the cone's axis) and its RMS. Output:
docs/benchmarks/bisect_cone.txt.
"""

import argparse
import math
import sys
from pathlib import Path

import numpy as np


def _render(out):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from independent_render import render

    from conecal.imaging.localise import fit_window
    from conecal.model.detector import DetectorGrid
    from conecal.model.markers import Marker
    from conecal.model.phantoms import Octahedron
    from conecal.model.section7 import section7_geometry, section7_octahedron_pose

    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    c, A = section7_octahedron_pose()
    mk = Marker("cone", 2.0, 8.0, 0.2)
    cases = []
    for ang in (0.0, 180.0):
        pose = g.pose(math.radians(ang))
        for p in Octahedron(40.0).points_mm(c, A).values():
            p = np.asarray(p)
            rc = det.uv_to_px(pose.project(p[None])[0])
            F = np.asarray(pose.source_mm)
            s = float(np.linalg.norm(p - F) / np.linalg.norm(det.pixel_position(pose, rc[0], rc[1]) - F))
            r0, r1, c0, c1 = fit_window(pose, det, mk, rc, s, pad=8)  # pad 8: the window of any commit's fit
            box = (r0 - 3, r1 + 3, c0 - 3, c1 + 3)
            cases.append(dict(img=render(pose, det, [("cone", p, 2.0, 8.0, 0.2)], box, I0=1e4), box=box, rc=rc, s=s,
                              ang=ang))
    np.save(out, cases, allow_pickle=True)


def _old_api():
    """fit_marker, DetectorGrid, Marker, section7_geometry from this commit's modules."""
    try:
        from conecal.imaging.localise import fit_marker
    except ImportError:
        try:
            from conecal.imaging.detect import fit_marker
        except ImportError:
            from conecal.detect import fit_marker
    try:
        from conecal.model.detector import DetectorGrid
        from conecal.model.markers import Marker
    except ImportError:
        from conecal.detector import DetectorGrid
        from conecal.images import Marker
    try:
        from conecal.model.section7 import section7_geometry
    except ImportError:
        try:
            from conecal.imaging.simulate import section7_geometry
        except ImportError:
            from conecal.simulate import section7_geometry
    return fit_marker, DetectorGrid, Marker, section7_geometry


def _fit(cache, label):
    fit_marker, DetectorGrid, Marker, section7_geometry = _old_api()
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    mk = Marker("cone", 2.0, 8.0, 0.2)
    err = []
    for e in np.load(cache, allow_pickle=True):
        img = np.full(det.shape, 1e4)  # old commits read the whole image
        r0, r1, c0, c1 = e["box"]
        img[r0:r1 + 1, c0:c1 + 1] = e["img"]
        f = fit_marker(img, 1e4, g.pose(math.radians(e["ang"])), det, mk, (e["rc"][0] + 0.3, e["rc"][1] - 0.2),
                       e["s"] * 1.002)
        err.append((f.row - e["rc"][0], f.col - e["rc"][1]))
    err = np.array(err)
    b = err.mean(0)
    print(f"{label:>10s}  bias row {b[0]:+.4f} px  col {b[1]:+.4f} px  RMS {np.sqrt((err ** 2).sum(1).mean()):.4f} px "
          f"({len(err)} cones, noise-free)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("step", choices=("render", "fit"))
    ap.add_argument("cache")
    ap.add_argument("--label", default="this")
    a = ap.parse_args()
    if a.step == "render":
        _render(a.cache)
    else:
        _fit(a.cache, a.label)


if __name__ == "__main__":
    main()
