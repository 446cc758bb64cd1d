r"""Coefficients a, b, c of the rational projection (11) from one view (sections 3-4).

For a point :math:`\mathbf{p} = \mathbf{p}_0 + \mathcal{A}\Delta\mathbf{p}` (eq. 10) the observed
projection is (eq. 11)

.. math::

    u = \frac{u_0 + \langle \mathbf{a}, \Delta\mathbf{p}\rangle}{1 + \langle \mathbf{c}, \Delta\mathbf{p}\rangle},
    \qquad
    v = \frac{v_0 + \langle \mathbf{b}, \Delta\mathbf{p}\rangle}{1 + \langle \mathbf{c}, \Delta\mathbf{p}\rangle}.

Two estimators:

* :func:`octahedron_coefficients`: the paper's closed form for the octahedron (eqs. 32-37),
  with the projected centre as the least-squares intersection of the three lines through
  opposite vertices and :math:`m_i` measured along each line (with noise the two forms of
  (37) differ; the projection on the line direction uses both coordinates, weighted by the
  line's extent in each);
* :func:`linear_coefficients`: the linear form (31) solved by least squares for any point set
  with six or more points in general position (u0, v0 unknown as well).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from conecal.errors import DegenerateConfigurationError

__all__ = ["Coefficients", "octahedron_coefficients", "linear_coefficients", "lines_intersection"]

#: Opposite vertices whose projections are closer than this fraction of the largest
#: separation are treated as lying on one ray.
MIN_SEPARATION_FRACTION = 0.02


@dataclass(frozen=True)
class Coefficients:
    """a, b, c (in 1/mm and mm/mm) and the projected initial point (u0, v0) of one view (eq. 11)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    u0: float
    v0: float
    diagnostics: dict = field(default_factory=dict)

    def predict(self, offsets_mm) -> np.ndarray:
        """Evaluate eq. (11) at offsets Delta p of shape (N, 3); returns (N, 2)."""
        d = np.atleast_2d(offsets_mm)
        den = 1.0 + d @ self.c
        return np.stack([(self.u0 + d @ self.a) / den, (self.v0 + d @ self.b) / den], 1)


def lines_intersection(points_a: np.ndarray, points_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection of the 2D lines through points_a[i] and points_b[i].

    Returns the point and the signed distance of each line from it.
    """
    d = points_a - points_b
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    M = n.T @ n
    if np.linalg.cond(M) > 1e10:
        raise DegenerateConfigurationError(
            "the lines through opposite vertex projections are parallel: the phantom's projection is degenerate; "
            "turn the phantom so that its axes do not project onto one line"
        )
    x = np.linalg.solve(M, (n * (n * points_a).sum(1, keepdims=True)).sum(0))
    return x, ((points_a - x) * n).sum(1)


def octahedron_coefficients(uv: dict, delta_mm: float, axes=("t", "s", "h")) -> Coefficients:
    """The paper's closed form (eqs. 32-37) for an octahedron view.

    Parameters
    ----------
    uv : dict
        Label ("+t", "-t", ...) -> observed (u, v) in mm.
    delta_mm : float
        Half the distance between opposite vertices (eq. 30).
    axes : sequence of str
        The axes whose two vertices are observed (all three for the octahedron; "t", "s" for
        the square of section 5).
    """
    pa = np.array([uv["+" + i] for i in axes], dtype=float)
    pb = np.array([uv["-" + i] for i in axes], dtype=float)
    sep = np.linalg.norm(pa - pb, axis=1)
    if np.any(sep <= MIN_SEPARATION_FRACTION * sep.max()) or sep.max() == 0:
        k = int(np.argmin(sep))
        raise DegenerateConfigurationError(
            f"vertices +{axes[k]} and -{axes[k]} project to nearly the same point ({sep[k]:.3g} mm apart): "
            "they lie close to one ray through the source; turn the phantom so that no axis points at the source"
        )
    p0, line_dist = lines_intersection(pa, pb)
    d = (pa - pb) / sep[:, None]
    m_pos = ((pa - p0) * d).sum(1) / sep  # eq. (37), m_i along the line
    m_neg = 1.0 - m_pos  # eq. (87): m_i + m_-i = 1
    # the two coordinate forms of (37), where their denominators are not small
    with np.errstate(divide="ignore", invalid="ignore"):
        m_u = (pa[:, 0] - p0[0]) / (pa[:, 0] - pb[:, 0])
        m_v = (pa[:, 1] - p0[1]) / (pa[:, 1] - pb[:, 1])
    C = m_neg - m_pos  # eq. (35)
    A = m_neg * pa[:, 0] - m_pos * pb[:, 0]  # eq. (36)
    B = m_neg * pa[:, 1] - m_pos * pb[:, 1]
    a, b, c = A / delta_mm, B / delta_mm, C / delta_mm  # eq. (34)
    full = lambda x: _expand(x, axes)  # noqa: E731
    return Coefficients(
        a=full(a), b=full(b), c=full(c), u0=float(p0[0]), v0=float(p0[1]),
        diagnostics={
            "line_distance_mm": {i: float(x) for i, x in zip(axes, line_dist)},
            "m_forms_difference": {i: float(abs(mu - mv)) for i, mu, mv in zip(axes, m_u, m_v)
                                   if np.isfinite(mu) and np.isfinite(mv)},
            "separation_mm": {i: float(s) for i, s in zip(axes, sep)},
        },
    )


def _expand(x, axes) -> np.ndarray:
    out = np.zeros(3)
    for i, v in zip(axes, x):
        out["tsh".index(i)] = v
    return out


def linear_coefficients(offsets_mm, uv) -> Coefficients:
    """Solve the linear form (31) for a, b, c, u0, v0 by least squares.

    Parameters
    ----------
    offsets_mm : array_like of shape (N, 3)
        Delta p = p - p0 of each point in the phantom frame; N >= 6, not all in one plane.
    uv : array_like of shape (N, 2)
        Observed projections in mm.
    """
    dp = np.asarray(offsets_mm, dtype=float)
    uv = np.asarray(uv, dtype=float)
    n = dp.shape[0]
    if n < 6:
        raise DegenerateConfigurationError(f"{n} points in a view: the linear solve of eq. (31) needs at least six")
    sc = max(np.abs(dp).max(), 1e-12)
    su = max(np.abs(uv).max(), 1.0)
    d = dp / sc
    u, v = uv[:, 0] / su, uv[:, 1] / su
    Z = np.zeros_like(d)
    o, z1 = np.ones((n, 1)), np.zeros((n, 1))
    # eq. (31): <a, dp> - u <c, dp> + u0 = u,  <b, dp> - v <c, dp> + v0 = v
    Mu = np.hstack([d, Z, -u[:, None] * d, o, z1])
    Mv = np.hstack([Z, d, -v[:, None] * d, z1, o])
    M = np.vstack([Mu, Mv])
    rhs = np.concatenate([u, v])
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise DegenerateConfigurationError(
            "the points do not determine the projection (they are coplanar or too few in general position); "
            "use a phantom with six or more points not in one plane"
        )
    x, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    a, b, c = x[0:3] * su / sc, x[3:6] * su / sc, x[6:9] / sc
    return Coefficients(a=a, b=b, c=c, u0=float(x[9] * su), v0=float(x[10] * su), diagnostics={"condition": float(sv[0] / sv[-1])})
