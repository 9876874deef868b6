"""The model catalog: ``get(name)`` returns a `Model`; ``register`` adds one.

One module per family, each defining ``MODEL`` with everything known about it
(equations, starting values, density variant, an example flight): a new catalog
model is a new module here, found and registered at import, in module-name order.
The CLI takes the same names.
"""

from __future__ import annotations

import importlib
import pkgutil

from .. import _model
from .._errors import ModelError
from .._model import Model

_CATALOG: dict[str, Model] = {}


def register(model: Model, *, replace: bool = False) -> Model:
    """Add `model` to the catalog under ``model.name`` and return it."""
    if model.name in _CATALOG and not replace:
        raise ModelError(f"a model named {model.name!r} is already registered; pass replace=True")
    _CATALOG[model.name] = model
    return model


def get(name: str | Model) -> Model:
    """The catalog model called `name` (a `Model` is returned as it is)."""
    if isinstance(name, Model):
        return name
    try:
        return _CATALOG[name]
    except KeyError:
        raise ModelError(f"unknown model {name!r}; models: {', '.join(names())}") from None


def names() -> tuple[str, ...]:
    """Names of every catalog model, in registration order."""
    return tuple(_CATALOG)


def _discover():
    _model._CATALOG_IMPORT = True  # freeflight's own models: traced by the tests, not at every import
    try:
        for name in sorted(m.name for m in pkgutil.iter_modules(__path__)):
            module = importlib.import_module(f"{__name__}.{name}")
            if isinstance(getattr(module, "MODEL", None), Model):
                register(module.MODEL)
    finally:
        _model._CATALOG_IMPORT = False


_discover()
