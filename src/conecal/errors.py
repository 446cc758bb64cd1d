"""Exceptions raised by conecal.

Every error a user can cause carries a one-line message that names the problem and says what
to do about it. The command line prints that line and exits non-zero, without a traceback.
"""


class ConecalError(Exception):
    """Base class of every error conecal raises on bad input or untrustworthy data.

    Examples
    --------
    Catch this one class to catch every refusal (each subclass says what kind it is):

    >>> issubclass(NoRedundancyError, ConecalError), issubclass(FormatError, ValueError)
    (True, False)
    """


class FormatError(ConecalError):
    """A file does not follow its documented format (see ``docs/formats.md``)."""


class DegenerateConfigurationError(ConecalError):
    """The data do not determine the geometry (markers on one ray, axis perpendicular, ...)."""


class NoRedundancyError(DegenerateConfigurationError):
    """As many measured coordinates as unknowns: a fit is exact and says nothing about the noise."""


class InconsistentDataError(ConecalError):
    """The data contradict an assumption of the chosen method (declared angles, beta = 0, ...)."""
