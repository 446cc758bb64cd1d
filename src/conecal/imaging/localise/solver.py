"""The model fit's solver: damped Gauss-Newton (Levenberg-Marquardt) steps on the Pearson residuals."""

from __future__ import annotations

import numpy as np

__all__ = ["levenberg_marquardt", "sum_of_squares"]


def sum_of_squares(r) -> float:
    """r' r, summed by numpy's own loop: OpenBLAS runs a dot product of a window's thousands of
    residuals on several threads, whose waiting costs more CPU time than the sum."""
    return float(np.square(r).sum())


def levenberg_marquardt(fun, x0, free, max_iter=30, tol=1e-2, stop=None, last_blind=False):
    """Solve J' r = 0 over the free parameters; fun(x) -> (r, J'J, J'r), the normal equations of
    the Jacobian J of all parameters.

    Far from the solution (a Gauss-Newton step longer than one standard deviation,
    dx' J'J dx > 1) the steps are damped and must lower |r|^2 (Levenberg-Marquardt); near it
    plain Gauss-Newton steps are taken. J is the smooth derivative of the pixels' means (see
    :func:`~conecal.imaging.localise.ball.k_model_ball`), not the derivative of the point rays: its root differs from the
    least-squares minimum of the point-sampled model by a fraction of a standard deviation and is
    the estimator (an unbiased estimating equation, as E r = 0 at the truth). Converged when the
    step is below sqrt(tol) standard deviations; that last step is taken without a new evaluation.
    ``stop(x)``, when given, is asked after every step; True ends the run there (not converged).
    ``last_blind``: the last of the ``max_iter`` steps is taken without an evaluation (a run that
    only comes near, for a caller that evaluates there anyway).
    Returns (x, r, H, nfev, converged) with H = J'J of the free parameters at the last evaluation.
    """
    x = x0.copy()
    sel = np.ix_(free, free)
    r, Ha, ga = fun(x)
    cost = sum_of_squares(r)
    lam = 1e-3
    nfev = 1
    for it in range(max_iter):
        H, g = Ha[sel], ga[free]
        blind = last_blind and it == max_iter - 1
        try:
            gn = np.linalg.solve(H, -g)
            size_gn = float(-(gn @ g))  # gn' H gn
        except np.linalg.LinAlgError:
            gn, size_gn = None, np.inf
        if size_gn < tol:
            x = x.copy()
            x[free] += gn
            return x, r, H, nfev, True
        if size_gn <= 1.0:  # near the solution: Gauss-Newton
            x = x.copy()
            x[free] += gn
            if blind:
                return x, r, H, nfev, False
            r, Ha, ga = fun(x)
            nfev += 1
            cost = sum_of_squares(r)
            if stop is not None and stop(x):
                return x, r, H, nfev, False
            continue
        dg = np.diag(H).copy()
        dg[dg <= 0] = 1.0
        while True:
            try:
                dx = -np.linalg.solve(H + lam * np.diag(dg), g)
            except np.linalg.LinAlgError:
                dx = None
            if dx is not None:
                xn = x.copy()
                xn[free] += dx
                if blind:
                    return xn, r, H, nfev, False
                rn, Hn, gnew = fun(xn)
                nfev += 1
                cn = sum_of_squares(rn)
                if np.isfinite(cn) and cn <= cost:
                    break
            lam *= 10
            if lam > 1e6:
                return x, r, H, nfev, False
        x, r, Ha, ga, cost = xn, rn, Hn, gnew, cn
        lam = max(lam / 10, 1e-6)
        if stop is not None and stop(x):
            return x, r, H, nfev, False
    return x, r, Ha[sel], nfev, False

