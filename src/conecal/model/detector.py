"""The detector's pixel grid and its link to the observation frame (u, v).

The centre of pixel (row r, column c) has u = (c - c_ref) * pitch_col and
v = (r_ref - r) * pitch_row: rows count downwards, v points up, and the image as stored (row 0
on top) is the view from the source. ``reference_px`` = (r_ref, c_ref) is the pixel position
(fractions allowed) of the detector reference point R. Pixel centres are at integer indices.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from conecal.errors import ConecalError
from conecal.model.geometry import ViewPose

__all__ = ["DetectorGrid", "MAX_SIDE_PX", "MIN_PITCH_MM", "MAX_PITCH_MM"]

#: The most pixels per detector side.
MAX_SIDE_PX = 65536
#: The range of a pixel pitch (mm).
MIN_PITCH_MM, MAX_PITCH_MM = 1e-4, 100.0


@dataclass(frozen=True)
class DetectorGrid:
    """A flat detector's pixel grid.

    Parameters
    ----------
    shape : (n_rows, n_cols)
    pixel_pitch_mm : float or (pitch_row, pitch_col)
    reference_px : (r_ref, c_ref)
        Pixel position of the detector reference point R (u = v = 0).

    Examples
    --------
    Rows count down and v points up; the reference pixel is (u, v) = (0, 0):

    >>> det = DetectorGrid.centred((5, 7), 0.1)
    >>> det.reference_px
    (2.0, 3.0)
    >>> det.px_to_uv(0, 3).round(6).tolist()
    [0.0, 0.2]
    >>> det.uv_to_px(det.px_to_uv(1.5, 4.25)).round(9).tolist()
    [1.5, 4.25]
    """

    shape: tuple
    pixel_pitch_mm: tuple
    reference_px: tuple

    def __post_init__(self):
        try:
            raw = np.atleast_1d(np.asarray(self.shape, dtype=float))
        except (TypeError, ValueError):
            raw = np.array([])
        if raw.size != 2 or not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)) or raw.min() < 1:
            raise ConecalError(f"detector shape must be [n_rows, n_cols] of positive whole numbers, got {self.shape}")
        shp = tuple(int(x) for x in raw)
        if max(shp) > MAX_SIDE_PX:
            raise ConecalError(f"detector shape {shp}: at most {MAX_SIDE_PX} pixels per side")
        p = np.atleast_1d(np.asarray(self.pixel_pitch_mm, dtype=float))
        if p.size == 1:
            p = np.array([p[0], p[0]])
        if p.size != 2 or not np.all(np.isfinite(p)) or np.any(p < MIN_PITCH_MM) or np.any(p > MAX_PITCH_MM):
            raise ConecalError(f"pixel_pitch_mm must be a number or [pitch_row, pitch_col] in [{MIN_PITCH_MM:g}, "
                               f"{MAX_PITCH_MM:g}] mm, got {self.pixel_pitch_mm}")
        ref = np.asarray(self.reference_px, dtype=float).reshape(-1)
        if ref.size != 2 or not np.all(np.isfinite(ref)) or np.any(np.abs(ref) > 1e7):
            raise ConecalError(f"reference_px must be [r_ref, c_ref], finite and within 1e7 px, got {self.reference_px}")
        object.__setattr__(self, "shape", shp)
        object.__setattr__(self, "pixel_pitch_mm", (float(p[0]), float(p[1])))
        object.__setattr__(self, "reference_px", (float(ref[0]), float(ref[1])))

    @classmethod
    def centred(cls, shape, pixel_pitch_mm) -> "DetectorGrid":
        """A grid whose reference point is the centre of the pixel array."""
        n_rows, n_cols = shape
        return cls(shape=shape, pixel_pitch_mm=pixel_pitch_mm, reference_px=((n_rows - 1) / 2, (n_cols - 1) / 2))

    @property
    def pitch_row(self) -> float:
        return self.pixel_pitch_mm[0]

    @property
    def pitch_col(self) -> float:
        return self.pixel_pitch_mm[1]

    @property
    def center_px(self) -> tuple:
        """(row, col) of the geometric centre of the pixel array."""
        return ((self.shape[0] - 1) / 2, (self.shape[1] - 1) / 2)

    def px_to_uv(self, rows, cols) -> np.ndarray:
        """(u, v) in mm of pixel positions; shape (..., 2)."""
        r, c = np.asarray(rows, dtype=float), np.asarray(cols, dtype=float)
        return np.stack([(c - self.reference_px[1]) * self.pitch_col, (self.reference_px[0] - r) * self.pitch_row], -1)

    def uv_to_px(self, uv) -> np.ndarray:
        """(row, col) pixel positions of (u, v) in mm; shape (..., 2)."""
        uv = np.asarray(uv, dtype=float)
        return np.stack([self.reference_px[0] - uv[..., 1] / self.pitch_row,
                         self.reference_px[1] + uv[..., 0] / self.pitch_col], -1)

    def pixel_position(self, pose: ViewPose, rows, cols) -> np.ndarray:
        """3D position of pixel positions on the detector of a view pose; shape (..., 3)."""
        uv = self.px_to_uv(rows, cols)
        return pose.detector_origin_mm + uv[..., :1] * pose.u_axis + uv[..., 1:] * pose.v_axis

    def column_step(self, pose: ViewPose) -> np.ndarray:
        """3D vector from pixel (r, c) to (r, c + 1)."""
        return self.pitch_col * pose.u_axis

    def row_step(self, pose: ViewPose) -> np.ndarray:
        """3D vector from pixel (r, c) to (r + 1, c): downwards, -v."""
        return -self.pitch_row * pose.v_axis

    def to_spec(self) -> dict:
        pr, pc = self.pixel_pitch_mm
        return {"shape": list(self.shape), "pixel_pitch_mm": pr if math.isclose(pr, pc) else [pr, pc],
                "reference_px": list(self.reference_px)}
