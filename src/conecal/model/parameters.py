"""The one vocabulary of scanner parameters: names, units, order, and where each sits in a file.

Three layers of names exist, each for one purpose, and this module is the only place that
translates between them:

* **fit parameters** (:data:`OMEGA_NAMES`, then the phantom pose): the paper's Omega of eq. (7),
  ``beta_rad, gamma_rad, Fx_mm, Fy_mm, D_mm, Pu_mm, Pv_mm``; then ``x0_mm, y0_mm, z0_mm`` (the
  phantom centre p0) and the pose angles. The refinement works in these.
* **reported parameters** (:data:`PARAMETERS`): the same quantities in the units users read,
  ``beta_deg, gamma_deg, Fx_mm, ..., Rx_mm, Ry_mm, Rz_mm, x0_mm, y0_mm, z0_mm``; tables, Monte Carlo
  studies, plans and ``--fix NAME=VALUE`` use these.
* **file keys** (:data:`OUTPUT_KEYS`): the keys of ``conecal/geometry@1`` with their shapes
  (``source_mm`` is ``[Fx, Fy, 0]``, ``sdd_mm`` is D, ...); :data:`STD_KEYS` says where each
  reported parameter sits in them.

Examples
--------
>>> from conecal.model.parameters import fix_parameter, STD_KEYS
>>> fix_parameter("beta_deg", 0.5)
('beta_rad', 0.008726646259971648)
>>> STD_KEYS["D_mm"]
('sdd_mm', None)
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["OMEGA_NAMES", "POSE_NAMES", "POINT_POSE_NAMES", "PARAMETERS", "OUTPUT_KEYS", "STD_KEYS", "output_names",
           "parameter_vector", "std_by_parameter", "std_vector", "fix_parameter", "FIXABLE", "reported_name",
           "held_std", "entry_name", "ENTRY_NAMES", "unit", "symbol", "block_value", "file_values",
           "entry_vector"]

#: Omega of eq. (7), the scanner's seven parameters as the fit sees them.
OMEGA_NAMES = ("beta_rad", "gamma_rad", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")
#: Phantom pose of a point set (p0 and a rotation vector), after Omega in the fit.
POSE_NAMES = ("x0_mm", "y0_mm", "z0_mm", "rot_x", "rot_y", "rot_z")
#: Pose of the single point (section 5): its azimuth at stage angle 0 and its height.
POINT_POSE_NAMES = ("alpha0_rad", "z0_mm")

#: Reported parameters, in the order of :func:`parameter_vector`.
PARAMETERS = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm", "Rx_mm", "Ry_mm", "Rz_mm",
              "x0_mm", "y0_mm", "z0_mm")

#: The geometry file's keys that get a standard deviation, with their lengths.
OUTPUT_KEYS = (("beta_deg", 1), ("gamma_deg", 1), ("source_mm", 3), ("detector_ref_mm", 3), ("sdd_mm", 1),
               ("principal_point_mm", 2), ("phantom_center_mm", 3))

#: Where each reported parameter sits among the file keys: (key, index or None for a scalar).
STD_KEYS = {"beta_deg": ("beta_deg", None), "gamma_deg": ("gamma_deg", None), "Fx_mm": ("source_mm", 0),
            "Fy_mm": ("source_mm", 1), "D_mm": ("sdd_mm", None), "Pu_mm": ("principal_point_mm", 0),
            "Pv_mm": ("principal_point_mm", 1), "Rx_mm": ("detector_ref_mm", 0), "Ry_mm": ("detector_ref_mm", 1),
            "Rz_mm": ("detector_ref_mm", 2), "x0_mm": ("phantom_center_mm", 0), "y0_mm": ("phantom_center_mm", 1),
            "z0_mm": ("phantom_center_mm", 2)}



def entry_name(name: str) -> str:
    """A reported parameter's entry among the file keys, spelt as in :func:`output_names`.

    Examples
    --------
    >>> from conecal.model.parameters import entry_name
    >>> entry_name("Fy_mm"), entry_name("D_mm")
    ('source_mm[1]', 'sdd_mm')
    """
    key, i = STD_KEYS[name]
    return key if i is None else f"{key}[{i}]"


#: Every entry of :func:`output_names` (with the shift) by the name a report gives it: the reported
#: parameters, then the source's z (0 by definition) and the shift direction e.
ENTRY_NAMES = {**{entry_name(p): p for p in PARAMETERS}, "source_mm[2]": "Fz_mm",
               "shift_direction[0]": "ex", "shift_direction[1]": "ey", "shift_direction[2]": "ez"}

#: The units a name's suffix stands for.
_UNITS = {"deg": "deg", "rad": "rad", "mm": "mm"}


def unit(name: str) -> str:
    """The unit of a parameter, from its name's suffix (``''`` for none).

    Examples
    --------
    >>> from conecal.model.parameters import unit
    >>> unit("beta_deg"), unit("D_mm"), unit("rot_x")
    ('deg', 'mm', '')
    """
    head, _, tail = name.rpartition("_")
    return _UNITS.get(tail, "") if head else ""


def symbol(name: str) -> str:
    """A parameter's name without its unit, as tables print it (``beta_deg`` -> ``beta``, ``Pu_mm`` -> ``Pu``).

    Examples
    --------
    >>> from conecal.model.parameters import symbol
    >>> symbol("gamma_deg"), symbol("Rz_mm"), symbol("rot_x")
    ('gamma', 'Rz', 'rot_x')
    """
    return name.rpartition("_")[0] if unit(name) else name


def block_value(block: dict, name: str):
    """A reported parameter's entry in a block of file keys (``std``, ``ci95_halfwidth``, values).

    Raises KeyError (or IndexError) when the block does not hold it; None stands for a held parameter.

    Examples
    --------
    >>> from conecal.model.parameters import block_value
    >>> block_value({"sdd_mm": 0.04, "source_mm": [0.02, None, 0.0]}, "Fy_mm") is None
    True
    """
    key, i = STD_KEYS[name]
    return block[key] if i is None else block[key][i]


def file_values(geometry, phantom_center_mm=None, shift_direction=None) -> dict:
    """The values of the file keys of :data:`OUTPUT_KEYS` (and ``shift_direction``) for a geometry.

    Examples
    --------
    >>> from conecal.model.parameters import file_values
    >>> from conecal.model.section7 import section7_geometry
    >>> v = file_values(section7_geometry(), [0.0, 0.0, 1.0])
    >>> v["source_mm"], v["phantom_center_mm"]
    ([101.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    """
    p = geometry.parameters()  # F's z is 0 by definition
    out = {k: (0.0 if n == 1 else [0.0] * n) for k, n in OUTPUT_KEYS if k != "phantom_center_mm"}
    for name, value in p.items():
        key, i = STD_KEYS[name]
        if i is None:
            out[key] = float(value)
        else:
            out[key][i] = float(value)
    out["phantom_center_mm"] = None if phantom_center_mm is None else [float(x) for x in phantom_center_mm]
    out["shift_direction"] = None if shift_direction is None else [float(x) for x in shift_direction]
    return out


def entry_vector(values: dict, with_shift: bool = False) -> np.ndarray:
    """File keys' values (as from :func:`file_values`) as one vector in the order of :func:`output_names`.

    The inverse of :func:`std_dict`.

    Examples
    --------
    >>> from conecal.model.parameters import entry_vector, file_values, output_names
    >>> from conecal.model.section7 import section7_geometry
    >>> v = entry_vector(file_values(section7_geometry(), [1.0, 2.0, 3.0]))
    >>> len(v) == len(output_names()), v[-3:].tolist()
    (True, [1.0, 2.0, 3.0])
    """
    keys = OUTPUT_KEYS + ((("shift_direction", 3),) if with_shift else ())
    return np.concatenate([np.atleast_1d(np.asarray(values[k], dtype=float)) for k, _ in keys])


#: Names ``--fix`` accepts, in the geometry file's units, and the fit parameter each holds with its scale.
FIXABLE = {"beta_deg": ("beta_rad", math.pi / 180), "gamma_deg": ("gamma_rad", math.pi / 180),
           "Fx_mm": ("Fx_mm", 1.0), "Fy_mm": ("Fy_mm", 1.0), "D_mm": ("D_mm", 1.0), "sdd_mm": ("D_mm", 1.0),
           "Pu_mm": ("Pu_mm", 1.0), "Pv_mm": ("Pv_mm", 1.0), "x0_mm": ("x0_mm", 1.0), "y0_mm": ("y0_mm", 1.0),
           "z0_mm": ("z0_mm", 1.0),
           # the fit's own names, accepted as they are
           "beta_rad": ("beta_rad", 1.0), "gamma_rad": ("gamma_rad", 1.0)}


def reported_name(fit_name: str) -> str:
    """A fit parameter's name in the geometry file's units (``beta_rad`` -> ``beta_deg``).

    Examples
    --------
    >>> from conecal.model.parameters import reported_name
    >>> reported_name("beta_rad"), reported_name("D_mm")
    ('beta_deg', 'D_mm')
    """
    return {"beta_rad": "beta_deg", "gamma_rad": "gamma_deg", "alpha0_rad": "alpha0_deg"}.get(fit_name, fit_name)


def held_std(std: dict, held_fit_names) -> dict:
    """A ``std`` block with the entries of held parameters set to None (held, not measured).

    A parameter held at a value (by the caller or by the method's assumption) has no standard
    deviation: writing 0 would claim it was measured exactly.

    Parameters
    ----------
    std : dict
        File keys -> standard deviations (:func:`std_dict`).
    held_fit_names : iterable of str
        Fit names (``beta_rad``, ``D_mm``, ``z0_mm``, ...); names with no place among the file
        keys (``rot_z``, ``alpha0_rad``) are ignored.

    Examples
    --------
    >>> from conecal.model.parameters import held_std
    >>> held_std({"beta_deg": 0.0, "sdd_mm": 0.01, "principal_point_mm": [0.1, 0.2]}, ["beta_rad", "Pv_mm"])
    {'beta_deg': None, 'sdd_mm': 0.01, 'principal_point_mm': [0.1, None]}
    """
    out = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in std.items()}
    for name in held_fit_names:
        place = STD_KEYS.get(reported_name(name))
        if place is None or place[0] not in out:
            continue
        key, i = place
        if i is None:
            out[key] = None
        else:
            out[key][i] = None
    return out


def output_names(with_shift: bool = False) -> list[str]:
    """Order of a geometry file's covariance matrix: each key of :data:`OUTPUT_KEYS` expanded.

    Examples
    --------
    >>> from conecal.model.parameters import output_names
    >>> output_names()[:4]
    ['beta_deg', 'gamma_deg', 'source_mm[0]', 'source_mm[1]']
    """
    names = []
    for k, n in OUTPUT_KEYS + ((("shift_direction", 3),) if with_shift else ()):
        names += [k] if n == 1 else [f"{k}[{i}]" for i in range(n)]
    return names


def std_dict(values: np.ndarray, with_shift: bool) -> dict:
    """A flat vector in the order of :func:`output_names` as a dict of file keys (scalars and lists)."""
    out, i = {}, 0
    for k, n in OUTPUT_KEYS + ((("shift_direction", 3),) if with_shift else ()):
        out[k] = float(values[i]) if n == 1 else [float(x) for x in values[i:i + n]]
        i += n
    return out


def parameter_vector(geometry, center_mm) -> np.ndarray:
    """The geometry's reported parameters, then the phantom centre, in the order of :data:`PARAMETERS`."""
    return np.concatenate([list(geometry.parameters().values()), np.asarray(center_mm, dtype=float)])


def std_by_parameter(std: dict) -> dict:
    """A ``std`` block (file keys, as from the refinement or the CRLB) by reported parameter name (NaN where held)."""
    out = {}
    for p in STD_KEYS:
        v = block_value(std, p)
        out[p] = float("nan") if v is None else float(v)
    return out


def std_vector(std: dict) -> np.ndarray:
    """:func:`std_by_parameter` as an array in the order of :data:`PARAMETERS`."""
    d = std_by_parameter(std)
    return np.array([d[p] for p in PARAMETERS])


def fix_parameter(name: str, value: float | None = None) -> tuple[str, float | None]:
    """Translate a user's ``NAME[=VALUE]`` (file units) to the fit parameter and its value.

    Parameters
    ----------
    name : str
        One of :data:`FIXABLE` (``beta_deg``, ``gamma_deg``, ``D_mm``, ...).
    value : float, optional
        The value in the name's units; None keeps the parameter at its start.

    Returns
    -------
    (fit_name, fit_value or None)

    Raises
    ------
    ConecalError
        For an unknown name or a value that is not a finite number.
    """
    if name not in FIXABLE:
        raise ConecalError(f"cannot hold {name!r} fixed; names are: {', '.join(FIXABLE)}")
    fit_name, scale = FIXABLE[name]
    if value is None:
        return fit_name, None
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ConecalError(f"--fix {name}=VALUE needs a finite number, not {value!r}")
    return fit_name, float(value) * scale
