"""Where the paper's straight edges meet, and where the model fit puts the cone's apex.

Simulates one cone image of the section 7 setup (I0 = 1e4, blur 0.5 px), localises the apex by
the paper's line fit (eqs. 58-59) and by conecal's model fit, and saves docs/cone_localisation.png.

Run: python examples/plot_cone_localisation.py (its output: docs/benchmarks/cone_localisation.txt)
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from conecal.imaging.localise import attenuation, cone_line_fit, find_blobs, fit_marker  # noqa: E402
from conecal.imaging.render import simulate_image  # noqa: E402
from conecal.model.detector import DetectorGrid  # noqa: E402
from conecal.model.markers import ImageSettings, Marker  # noqa: E402
from conecal.model.section7 import section7_geometry  # noqa: E402

g = section7_geometry()
det = DetectorGrid.centred((1536, 1536), 0.1)
angle = 0.3
pose = g.pose(angle)
mk = Marker("cone", 2.0, 8.0, 0.2)
apex = np.array([5.0, 3.0, 10.0])
img = simulate_image(g, det, [(mk, apex)], angle, settings=ImageSettings(I0=1e4, blur_px=0.5), rng=7)
truth = det.uv_to_px(pose.project(apex[None])[0])
p, I0 = attenuation(img)
blob = find_blobs(p, I0)[0]
line = cone_line_fit(p, blob)
depth = np.linalg.norm(apex - pose.source_mm) / np.linalg.norm(det.pixel_position(pose, line.row, line.col) - pose.source_mm)
fit = fit_marker(img, I0, pose, det, mk, (line.row, line.col), depth)

fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
r0, r1, c0, c1 = blob["box"]
r0 = min(r0, int(truth[0])) - 8
axes[0].imshow(p[r0:r1 + 6, c0 - 5:c1 + 6], cmap="gray_r", extent=(c0 - 5.5, c1 + 5.5, r1 + 5.5, r0 - 0.5))
axes[0].set_title("attenuation -log(I / I0) of one cone")
zoom = 20
for ax in axes:
    ax.plot(truth[1], truth[0], "g+", ms=16, mew=2, label="true apex")
    ax.plot(line.col, line.row, "rx", ms=10, mew=2, label=f"paper line fit ({line.row - truth[0]:+.2f} px)")
    ax.plot(fit.col, fit.row, "bo", mfc="none", ms=10, mew=2, label=f"model fit ({fit.row - truth[0]:+.3f} px)")
tip = p[int(truth[0]) - zoom:int(truth[0]) + zoom, int(truth[1]) - zoom:int(truth[1]) + zoom]
axes[1].imshow(p, cmap="gray_r", interpolation="nearest", vmin=0, vmax=float(np.percentile(tip, 99)))
axes[1].set_xlim(truth[1] - zoom, truth[1] + zoom)
axes[1].set_ylim(truth[0] + zoom, truth[0] - zoom)
axes[1].set_title("the tip (+-20 px): the narrow end is lost in the noise")
axes[1].legend(loc="lower right", fontsize=9)
fig.suptitle("cone apex: the blurred tip pulls the straight edges' intersection below the apex")
fig.tight_layout()
fig.savefig("docs/cone_localisation.png", dpi=100)
print(f"line fit: {line.row - truth[0]:+.3f} px along the axis; model fit: {fit.row - truth[0]:+.4f} px "
      f"(std {fit.std_px[0]:.4f} px); wrote docs/cone_localisation.png")
