"""The compiled kernels' engine: numba, imported at the first fit, or the pure-numpy fallback.

Kernels are plain Python functions marked with :func:`jit`; :func:`select_engine` compiles them
all with ``numba.njit(cache=True)`` the first time a fit asks for numba, and puts the compiled
functions in place of the plain ones in every module of this package (so that a kernel calling
another, and the model calling them, run compiled code). numba's import is not paid at import.
"""

from __future__ import annotations

import sys

from conecal.errors import ConecalError

__all__ = ["jit", "select_engine"]

_KERNELS = []
_ENGINE = None


def jit(f):
    """Mark a kernel for numba.njit(cache=True, nogil=True) at the first fit."""
    _KERNELS.append(f)
    return f


def _compile_all(numba) -> None:
    """Compile every marked kernel and swap it in, wherever a module of this package holds it."""
    compiled = {id(f): numba.njit(cache=True, nogil=True)(f) for f in _KERNELS}
    prefix = __name__.rsplit(".", 1)[0]
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name == prefix or name.startswith(prefix + ".")):
            continue
        g = vars(mod)
        for key, value in list(g.items()):
            if callable(value) and id(value) in compiled and any(value is f for f in _KERNELS):
                g[key] = compiled[id(value)]


def select_engine(want: str = "auto") -> str:
    """'numba' when numba is importable (the kernels compiled, or loaded from numba's cache), else 'numpy'.

    Parameters
    ----------
    want : {"auto", "numba", "numpy"}
        "numpy" always gives the fallback; "numba" refuses to fall back.
    """
    global _ENGINE
    if want == "numpy":
        return "numpy"
    if _ENGINE is None:
        try:
            import numba
        except ImportError:  # pragma: no cover - numba is a dependency
            _ENGINE = "numpy"
        else:
            _compile_all(numba)
            _ENGINE = "numba"
    if want == "numba" and _ENGINE != "numba":
        raise ConecalError("numba is not available")
    return _ENGINE
