"""freeflight: differentiable trajectory fitting of free-flight and ballistic-range data.

The method of Chapman & Kirk (AIAA J. 1970) done with JAX: equations of motion are
pure JAX vector fields integrated by diffrax; forward-mode differentiation through the
solver gives the partial derivative of every observed angle with respect to every
unknown (the paper's parametric differentiation); optimistix Gauss-Newton /
Levenberg-Marquardt does the differential corrections, over several flights at once.

The path of the data: `read_flights` (data) -> `Model` (model) -> `simulate` ->
`jacobian` (sensitivities) -> `fit` -> `diagnose` -> report / CLI.
"""

import time as _time

_IMPORT_BEGAN = _time.perf_counter()  # `freeflight fit --timings` reports the import

from ._cpu import quiet_scheduler as _quiet_scheduler  # noqa: E402

_quiet_scheduler()  # before JAX starts its CPU backend: see freeflight._cpu

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)  # fits run in float64

from ._cache import enable_default as _enable_cache  # noqa: E402

_enable_cache()  # compiled programs kept on disk: freeflight._cache (FREEFLIGHT_CACHE=off: not)

from . import models as models  # noqa: E402
from ._data import Flight as Flight, Flights as Flights  # noqa: E402
from ._data import as_flights as as_flights, read_flights as read_flights, write_flights as write_flights  # noqa: E402
from ._errors import (  # noqa: E402
    DataError as DataError,
    FitError as FitError,
    FreeflightError as FreeflightError,
    FreeflightWarning as FreeflightWarning,
    IdentifiabilityWarning as IdentifiabilityWarning,
    ModelError as ModelError,
    ParameterError as ParameterError,
    SimulationError as SimulationError,
    StartWarning as StartWarning,
    UnitsWarning as UnitsWarning,
)
from ._fit import fit as fit, solve as solve  # noqa: E402
from ._batch import BatchResult as BatchResult, fit_batch as fit_batch  # noqa: E402
from ._cache import enable_compilation_cache as enable_compilation_cache  # noqa: E402
from ._compiled import release_programs as release_programs  # noqa: E402
from ._cpu import use_cpu_cores as use_cpu_cores  # noqa: E402
from ._model import Model as Model  # noqa: E402
from ._parameters import Layout as Layout  # noqa: E402
from ._problem import Problem as Problem  # noqa: E402
from ._result import FitResult as FitResult, IterationRecord as IterationRecord, Parameter as Parameter  # noqa: E402
from ._sensitivity import jacobian as jacobian  # noqa: E402
from ._coefficients import CoefficientTable as CoefficientTable, Reference as Reference, coefficients as coefficients  # noqa: E402,E501
from ._curves import Curve as Curve, moment_curves as moment_curves  # noqa: E402
from ._profile import Profile as Profile, profiles as profiles  # noqa: E402
from ._synthesize import describe_models as describe_models, synthesize as synthesize  # noqa: E402
from ._simulate import Integrator as Integrator, simulate as simulate  # noqa: E402
from ._tsit5 import UnrolledTsit5 as UnrolledTsit5  # noqa: E402
from ._report import write_report as write_report  # noqa: E402
from ._diagnose import Check as Check, Diagnosis as Diagnosis, Extension as Extension, Finding as Finding, diagnose as diagnose  # noqa: E402,E501
from . import extensions as extensions  # noqa: E402
from ._diagnose.terms import Term as Term  # noqa: E402

__version__ = "0.1.0"
_IMPORT_SECONDS = _time.perf_counter() - _IMPORT_BEGAN
