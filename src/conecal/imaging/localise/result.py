"""The result of a localiser: a marker's position in pixels, its uncertainty and quality flags."""

from __future__ import annotations

from dataclasses import dataclass, field
import math

__all__ = ["Localisation", "box_flags"]


@dataclass
class Localisation:
    """A marker's position (row, col in pixels), its standard deviation (px) and quality flags."""

    row: float
    col: float
    std_px: tuple = (float("nan"), float("nan"))
    flags: list = field(default_factory=list)
    method: str = ""
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"position_px": [float(self.row), float(self.col)],
                "std_px": [float(x) if math.isfinite(x) else None for x in self.std_px],
                "flags": list(self.flags), "method": self.method}



def box_flags(box, shape, pad: int = 2) -> list:
    """The flags of a pixel box (r0, r1, c0, c1) on a detector of ``shape``: partly off it."""
    r0, r1, c0, c1 = box
    nr, nc = shape
    return ["partly off the detector"] if (r0 <= pad or c0 <= pad or r1 >= nr - 1 - pad or c1 >= nc - 1 - pad) else []
