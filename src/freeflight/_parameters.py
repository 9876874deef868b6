"""Naming and layout of the unknowns of a fit over several flights.

Names are stable and readable:

- ``C3``: a coefficient shared by every flight;
- ``C3[run582]``: run582's own value of C3 (``per_flight=["C3"]`` gives every flight
  its own, ``per_flight=["C3[run582]"]`` only run582, the others sharing ``C3``);
- ``alpha0[run575]``: the initial condition of state ``alpha`` at x = 0 of run575
  (initial conditions are always per flight).

In ``fix`` and ``guess`` a base name applies to every flight (``fix={"alpha0": 0}``
fixes alpha0 of every flight), a bracketed name to one flight. Coefficients a
model holds (``Model.held``, e.g. a Magnus term) stay fixed at their held value
unless named in ``free``.

The layout turns the vector of free unknowns into per-flight coefficient and
initial-state matrices by one gather from ``[free values, fixed values]``, which
keeps the compiled residual function independent of the values themselves.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable, Mapping

import jax.numpy as jnp
import numpy as np

from ._errors import ParameterError
from ._model import Model

_NAME = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(.+)\])?$")


def split_name(name: str) -> tuple[str, str | None]:
    """``"C3[run582]"`` -> ``("C3", "run582")``; ``"C3"`` -> ``("C3", None)``."""
    match = _NAME.match(name) if isinstance(name, str) else None
    if match is None:
        raise ParameterError(f"{name!r} is not a parameter name (expected NAME or NAME[flight])")
    return match.group(1), match.group(2)


def flight_name(base: str, flight: str) -> str:
    return f"{base}[{flight}]"


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where every unknown of every flight comes from.

    - `names`: every resolved parameter name, free ones first, in a stable order.
    - `free`: the free names (the unknowns of the least-squares problem).
    - `fixed`: ``{name: value}`` of the fixed ones.
    - `coefficient_slots`, `initial_slots`: ``(F, n)`` indices into
      ``concat(free values, fixed values)``.
    - `base`, `flight`: each name's base name and flight (None when shared).
    """

    model: Model
    flights: tuple[str, ...]
    free: tuple[str, ...]
    fixed: Mapping[str, float]
    coefficient_slots: np.ndarray
    initial_slots: np.ndarray
    base: Mapping[str, str]
    flight: Mapping[str, str | None]

    @property
    def names(self) -> tuple[str, ...]:
        return self.free + tuple(self.fixed)

    @property
    def fixed_values(self) -> np.ndarray:
        return np.array(list(self.fixed.values()), dtype=float)

    def unpack(self, free_values, fixed_values):
        """Per-flight ``(coefficients (F, n_coef), initial states (F, n_states))``."""
        full = jnp.concatenate([jnp.asarray(free_values), jnp.asarray(fixed_values)])
        return full[self.coefficient_slots], full[self.initial_slots]

    def free_by_flight(self) -> dict[str, tuple[str, ...]]:
        """``{flight: its own free names}`` for the flights that have any, in one
        pass over the names (per-flight look-ups would scan them once per flight)."""
        owned: dict[str, list[str]] = {}
        for name in self.free:
            if self.flight[name] is not None:
                owned.setdefault(self.flight[name], []).append(name)
        return {flight: tuple(names) for flight, names in owned.items()}

    def name_used(self, base: str, flight: str) -> str:
        """The resolved name that `flight` uses for `base` (``C3`` or ``C3[flight]``)."""
        slots = np.concatenate([self.coefficient_slots, self.initial_slots], axis=1)
        return self.names[slots[self.flights.index(flight), self.model.parameters.index(base)]]

    def resolve(self, name: str) -> tuple[str, ...]:
        """The resolved names a user-given `name` refers to (base: all flights)."""
        base, flight = split_name(name)
        self._check_base(base, name)
        if flight is None:
            return tuple(n for n in self.names if self.base[n] == base)
        self._check_flight(flight, name)
        return (self.name_used(base, flight),)

    def _check_base(self, base, given):
        if base not in self.model.parameters:
            raise ParameterError(
                f"unknown parameter {given!r} for model {self.model.name!r}; "
                f"parameters: {', '.join(self.model.parameters)}"
            )

    def _check_flight(self, flight, given):
        if flight not in self.flights:
            raise ParameterError(f"{given!r}: no flight {flight!r}; flights: {', '.join(self.flights)}")

    @classmethod
    def build(
        cls,
        model: Model,
        flights: Iterable[str],
        *,
        fix: Mapping[str, float] | None = None,
        per_flight: Iterable[str] = (),
        free: Iterable[str] = (),
    ) -> "Layout":
        """Resolve the user's choices into a layout (raises `ParameterError`)."""
        flights = tuple(flights)
        fix = mapping_argument(fix, "fix")
        free = names_argument(free, "free")
        per_flight = names_argument(per_flight, "per_flight")
        probe = cls(model, flights, (), {}, np.zeros(0), np.zeros(0), {}, {})
        own = {c: set() for c in model.coefficients}  # coefficient -> flights with their own value
        for entry in per_flight:
            base, flight = split_name(entry)
            probe._check_base(base, entry)
            if base not in model.coefficients:
                raise ParameterError(f"per_flight {entry!r}: initial conditions are always per flight")
            if flight is None:
                own[base].update(flights)
            else:
                probe._check_flight(flight, entry)
                own[base].add(flight)
        for name in list(fix) + list(free):
            base, flight = split_name(name)
            probe._check_base(base, name)
            if flight is not None:
                probe._check_flight(flight, name)
                if base in model.coefficients:
                    own[base].add(flight)  # fixing one flight's value gives it its own
        for name in free:
            base, _ = split_name(name)
            if base not in model.coefficients:
                raise ParameterError(f"free {name!r}: only coefficients can be freed")

        # Resolved names per flight, in a stable order: coefficients, then initial conditions.
        slots_by_flight = []
        ordered: list[str] = []
        base_of: dict[str, str] = {}
        flight_of: dict[str, str | None] = {}
        for f in flights:
            names = []
            for c in model.coefficients:
                name = flight_name(c, f) if f in own[c] else c
                names.append(name)
            names += [flight_name(s, f) for s in model.initial_conditions]
            for name, base in zip(names, model.parameters):
                if name not in base_of:
                    ordered.append(name)
                    base_of[name] = base
                    flight_of[name] = f if "[" in name else None
            slots_by_flight.append(names)
        # Shared coefficients first, then per-flight ones, keeping model order.
        ordered.sort(key=lambda n: (flight_of[n] is not None, model.parameters.index(base_of[n]),
                                    flights.index(flight_of[n]) if flight_of[n] else -1))

        fixed: dict[str, float] = {}
        freed = set()
        for name in free:
            base, flight = split_name(name)
            freed.update(n for n in ordered if base_of[n] == base and (flight is None or flight_of[n] == flight))
        for name in ordered:
            if base_of[name] in model.held and name not in freed:
                fixed[name] = model.held[base_of[name]]
        for given, value in fix.items():
            base, flight = split_name(given)
            targets = [n for n in ordered if base_of[n] == base and (flight is None or flight_of[n] == flight)]
            for name in targets:
                fixed[name] = parameter_value(value, f"fix {given!r}")
        free_names = tuple(n for n in ordered if n not in fixed)
        fixed = {n: fixed[n] for n in ordered if n in fixed}
        position = {n: i for i, n in enumerate(free_names + tuple(fixed))}
        n_coef = len(model.coefficients)
        slots = np.array([[position[n] for n in names] for names in slots_by_flight], dtype=np.int32)
        return cls(model, flights, free_names, fixed, slots[:, :n_coef], slots[:, n_coef:], base_of, flight_of)


def parameter_value(value, where: str) -> float:
    """`value` as a finite float: a real number (not a bool), or text read as the data
    files read numbers (ASCII digits, no ``_``); else `ParameterError` naming `where`."""
    text = value.strip() if isinstance(value, str) else None
    if isinstance(value, (bool, np.bool_)) or (text is not None and (not text.isascii() or "_" in text)):
        raise ParameterError(f"{where}: {value!r} is not a number")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}: {value!r} is not a number") from None
    if not np.isfinite(value):
        raise ParameterError(f"{where}: {value!r} is not finite")
    return value


def mapping_argument(value, argument: str) -> dict:
    """The ``fix``/``guess`` argument as a dict; `TypeError` unless it is None or a
    mapping ``{name: value}``."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise TypeError(f"{argument} must be a mapping {{name: value}} such as {{'C3': 0.02}}, "
                        f"not {type(value).__name__}")
    return dict(value)


def names_argument(value, argument: str) -> tuple[str, ...]:
    """The ``per_flight``/``free`` argument as a tuple of names: one name (a str) or an
    iterable of them; `TypeError` for anything else."""
    if isinstance(value, str):
        return (value,)
    if value is None:
        return ()
    if not isinstance(value, Iterable) or isinstance(value, Mapping):
        raise TypeError(f"{argument} must be a name or a list of names, not {type(value).__name__}")
    names = tuple(value)
    wrong = next((n for n in names if not isinstance(n, str)), None)
    if wrong is not None:
        raise TypeError(f"{argument} must hold names (str), not {type(wrong).__name__} {wrong!r}")
    return names
