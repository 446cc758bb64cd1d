"""Import itk-rtk only where it is needed, without its SWIG DeprecationWarnings.

itk's SWIG wrappers (SWIG < 4.4) warn "builtin type swigvarlink has no __module__ attribute"
twice: at import, and again when the interpreter shuts down and each wrapper module makes its
table of global variables (printed as ``sys:1: DeprecationWarning: ...`` after conecal's last
line). The import runs with DeprecationWarnings ignored (with warnings turned into errors the
warning would be raised inside the extension's initialisation and crash it), and a filter for
exactly that message is added to the filters in force when itk loads. At shutdown the warnings
module is gone and the interpreter applies the last filter list a warning was checked against;
in the command line that is the list of its ``catch_warnings`` ("always"), which holds this
filter too.
"""

from __future__ import annotations

import warnings

from conecal.errors import ConecalError

#: The SWIG message, and only it (swig/swig#2881, fixed in SWIG 4.4).
SWIG_MESSAGE = r"builtin type (swigvarlink|SwigPyObject|SwigPyPacked) has no __module__ attribute"


def load_itk_rtk():
    """Return ``(itk, itk.RTK)``; a clear error if itk-rtk is not installed."""
    warnings.filterwarnings("ignore", message=SWIG_MESSAGE, category=DeprecationWarning)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            import itk
            from itk import RTK
        except ImportError:
            raise ConecalError("itk-rtk is not installed; run: pip install itk-rtk") from None
    return itk, RTK
