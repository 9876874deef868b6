"""freeflight: differentiable trajectory fitting of free-flight and ballistic-range data.

The method of Chapman & Kirk (AIAA J. 1970) done with JAX: equations of motion are
pure JAX vector fields integrated by diffrax; forward-mode differentiation through the
solver gives the partial derivative of every observed angle with respect to every
unknown (the paper's parametric differentiation); optimistix Gauss-Newton /
Levenberg-Marquardt does the differential corrections, over several flights at once.

The path of the data: `read_flights` (data) -> `Model` (model) -> `simulate` ->
`jacobian` (sensitivities) -> `fit` -> `diagnose` -> report / CLI.
"""

import gc as _gc
import importlib as _importlib
import time as _time
from typing import TYPE_CHECKING as _TYPE_CHECKING

_IMPORT_BEGAN = _time.perf_counter()  # `freeflight fit --timings` reports the import
_COLLECTING = _gc.isenabled()
_gc.disable()  # no garbage collection while the libraries build their objects: ~0.1 s of the import
try:
    from ._cpu import quiet_scheduler as _quiet_scheduler

    _quiet_scheduler()  # before JAX starts its CPU backend: see freeflight._cpu

    import jax as _jax

    _jax.config.update("jax_enable_x64", True)  # fits run in float64

    from ._cache import enable_default as _enable_cache

    _enable_cache()  # compiled programs kept on disk: freeflight._cache (FREEFLIGHT_CACHE=off: not)

    from . import models as models
    from ._data import Flight as Flight, Flights as Flights
    from ._data import as_flights as as_flights, read_flights as read_flights, write_flights as write_flights
    from ._errors import (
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
    from ._fit import fit as fit, solve as solve
    from ._cache import enable_compilation_cache as enable_compilation_cache
    from ._compiled import release_programs as release_programs
    from ._cpu import use_cpu_cores as use_cpu_cores
    from ._model import Model as Model
    from ._parameters import Layout as Layout
    from ._problem import Problem as Problem
    from ._result import FitResult as FitResult, IterationRecord as IterationRecord, Parameter as Parameter
    from ._sensitivity import jacobian as jacobian
    from ._simulate import Integrator as Integrator, simulate as simulate
finally:
    if _COLLECTING:
        _gc.enable()

#: What is imported on first use, not by ``import freeflight`` (a one-off ``freeflight
#: fit`` needs none of it): ``{name: module}`` (the module itself where the names are
#: equal), as scientific Python's SPEC 1 (lazy loading) has it.
_LAZY = {
    "BatchResult": "._batch", "fit_batch": "._batch",
    "CoefficientTable": "._coefficients", "Reference": "._coefficients", "coefficients": "._coefficients",
    "Curve": "._curves", "moment_curves": "._curves",
    "Profile": "._profile", "profiles": "._profile",
    "describe_models": "._synthesize", "synthesize": "._synthesize",
    "write_report": "._report",
    "Check": "._diagnose", "Diagnosis": "._diagnose", "Extension": "._diagnose", "Finding": "._diagnose",
    "diagnose": "._diagnose",
    "Term": "._diagnose.terms",
    "extensions": ".extensions",
    "UnrolledTsit5": "._tsit5",
}

if _TYPE_CHECKING:  # what type checkers and editors see: the same names, imported
    from . import extensions as extensions
    from ._batch import BatchResult as BatchResult, fit_batch as fit_batch
    from ._coefficients import CoefficientTable as CoefficientTable, Reference as Reference, coefficients as coefficients
    from ._curves import Curve as Curve, moment_curves as moment_curves
    from ._diagnose import Check as Check, Diagnosis as Diagnosis, Extension as Extension, Finding as Finding
    from ._diagnose import diagnose as diagnose
    from ._diagnose.terms import Term as Term
    from ._profile import Profile as Profile, profiles as profiles
    from ._report import write_report as write_report
    from ._synthesize import describe_models as describe_models, synthesize as synthesize
    from ._tsit5 import UnrolledTsit5 as UnrolledTsit5


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'freeflight' has no attribute {name!r}")
    found = _importlib.import_module(module, __name__)
    value = found if module == f".{name}" else getattr(found, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__version__ = "0.1.0"
_IMPORT_SECONDS = _time.perf_counter() - _IMPORT_BEGAN
