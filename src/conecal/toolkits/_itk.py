"""Import itk-rtk only where it is needed, without its SWIG import-time DeprecationWarnings.

itk's SWIG wrappers warn at import ("builtin type ... has no __module__ attribute"); with
warnings turned into errors that warning is raised inside the extension's initialisation and
crashes the interpreter, so the import runs with DeprecationWarnings ignored.
"""

from __future__ import annotations

import warnings

from conecal.errors import ConecalError


def load_itk_rtk():
    """Return ``(itk, itk.RTK)``; a clear error if itk-rtk is not installed."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            import itk
            from itk import RTK
        except ImportError:
            raise ConecalError("itk-rtk is not installed; run: pip install itk-rtk") from None
    return itk, RTK
