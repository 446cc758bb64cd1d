"""Import itk-rtk only where it is needed, without its SWIG DeprecationWarnings.

itk's SWIG wrappers (SWIG < 4.4, swig/swig#2881) warn "builtin type swigvarlink has no
__module__ attribute" twice: at import, and again when the interpreter shuts down and each
wrapper module makes its table of global variables (printed as ``sys:1: DeprecationWarning:
...`` after conecal's last line). The import runs with DeprecationWarnings ignored (with
warnings turned into errors the warning would be raised inside the extension's initialisation
and crash it). For the shutdown, the filter for exactly that message is added to the filters in
force, and again at exit (:mod:`atexit`, while the warnings module still works): at shutdown the
interpreter applies the last filter list a warning was checked against, which a ``catch_warnings``
block (the command line's, pytest's) may have left without it, so the exit handler checks one
warning of that message against the list it completes, which makes that list the last one.
"""

from __future__ import annotations

import atexit
import warnings

from conecal.errors import ConecalError

#: The SWIG messages, and only them.
SWIG_MESSAGE = r"builtin type (swigvarlink|SwigPyObject|SwigPyPacked) has no __module__ attribute"
_AT_EXIT: list = []


def _ignore_swig_message() -> None:
    warnings.filterwarnings("ignore", message=SWIG_MESSAGE, category=DeprecationWarning)


def _ignore_at_shutdown() -> None:
    """At exit: the filter in the current list, and that list made the one the shutdown uses."""
    _ignore_swig_message()
    warnings.warn("builtin type swigvarlink has no __module__ attribute", DeprecationWarning)  # ignored by the filter


def load_itk_rtk():
    """Return ``(itk, itk.RTK)``; a clear error if itk-rtk is not installed."""
    _ignore_swig_message()
    if not _AT_EXIT:
        atexit.register(_ignore_at_shutdown)
        _AT_EXIT.append(True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            import itk
            from itk import RTK
        except ImportError:
            raise ConecalError("itk-rtk is not installed; run: pip install itk-rtk") from None
    return itk, RTK
