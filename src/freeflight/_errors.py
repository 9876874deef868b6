"""The one exception hierarchy of freeflight, and its warnings.

Every error that freeflight raises on purpose derives from `FreeflightError`, so a
caller can catch them all with one ``except``. Messages are one line and name what
is wrong and where (file, flight, row, column or parameter).

- `DataError`: a data file or `Flight` is malformed (missing column, non-numeric
  value, duplicated station, too few stations, ...).
- `ModelError`: a model name is unknown or a model definition is inconsistent.
- `ParameterError`: a parameter or flight name in ``fix``, ``guess``, ``per_flight``
  or ``free`` does not exist, or a value is unusable.
- `SimulationError`: an integration failed where no fallback exists (e.g. the
  starting values of a fit, or `simulate`).
- `FitError`: a fit could not be started at all.

Warnings derive from `FreeflightWarning`:

- `IdentifiabilityWarning`: the data cannot determine some parameter combination.
- `UnitsWarning`: angles look like radians where degrees are expected.
"""

from __future__ import annotations


class FreeflightError(Exception):
    """Base class of every error freeflight raises on purpose."""


class DataError(FreeflightError, ValueError):
    """Malformed data: a file, flight, row or column that cannot be used."""


class ModelError(FreeflightError, ValueError):
    """An unknown model name or an inconsistent model definition."""


class ParameterError(FreeflightError, ValueError):
    """An unknown parameter or flight name, or an unusable parameter value."""


class SimulationError(FreeflightError, RuntimeError):
    """An integration that failed where the caller needs its result."""


class FitError(FreeflightError, RuntimeError):
    """A fit that could not be started (e.g. the starting point does not integrate)."""


class FreeflightWarning(UserWarning):
    """Base class of freeflight's warnings."""


class IdentifiabilityWarning(FreeflightWarning):
    """Some parameter combination is not (or barely) determined by the data."""


class StartWarning(FreeflightWarning):
    """The given starting values were set aside: the fit from them failed and was
    redone from the data-based start."""


class UnitsWarning(FreeflightWarning):
    """Values look like they are in other units than the model expects."""
