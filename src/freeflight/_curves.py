"""The static moment and the damping of a fit against angle, with their bands (the
paper's Figs. 2-3).

A model names the coefficients that play each part (`Model.roles`): the restoring
moment per unit inertia is ``(static + static-cubic alpha^2) alpha`` and the damping
``damping + damping-cubic alpha^2`` (a missing cubic role counts as 0), in the
model's units (``pitch-cubic``: C3, C4 and C1, C2; ``tricyclic``: A2 and A1). The
band is one standard error, propagated linearly from the fit's covariance of those
coefficients; a fixed coefficient adds none.

The cubic terms are polynomial in the angle in degrees: a cubic coefficient whose
unit is not per deg^2 (``rolling-trim``'s K3 multiplies the sine squared of the total
angle) has another form, and its curve is not drawn.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: (curve, linear role, cubic role, the power of alpha the curve multiplies by)
CURVES = (("static", "static", "static-cubic", 1), ("damping", "damping", "damping-cubic", 0))


@dataclasses.dataclass(frozen=True)
class Curve:
    """One curve of `moment_curves`: `alpha` (deg), `value` and `stderr` at each angle,
    `label` (its formula in the model's coefficient names)."""

    alpha: np.ndarray
    value: np.ndarray
    stderr: np.ndarray
    label: str


def band(result, names, gradient) -> np.ndarray:
    """One standard error of a curve linear in the unknowns `names` with `gradient`
    ``(points, names)``, from the fit's covariance; a fixed unknown adds none."""
    free = [n for n in names if n in result.free]
    if not free:
        return np.zeros(gradient.shape[0])
    index = [result.free.index(n) for n in free]
    rows = gradient[:, [names.index(n) for n in free]]
    covariance = np.asarray(result.covariance)[np.ix_(index, index)]
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", rows, covariance, rows), 0.0))


def moment_curves(result, alpha=None) -> dict[str, Curve]:
    """``{"static": Curve, "damping": Curve}`` of `result` (a `FitResult`) at `alpha`
    (deg; default 0 .. the largest measured angle, 101 points), for the curves whose
    linear coefficient the model has and the fit shares between flights (a
    per-flight coefficient has no one curve)."""
    model = result.model
    if alpha is None:
        measured = [np.abs(f.columns[c]) for f in result.flights for c in model.channel_names if c in f.columns]
        largest = max((float(np.nanmax(m)) for m in measured if np.isfinite(m).any()), default=1.0)
        alpha = np.linspace(0.0, largest, 101)
    alpha = np.asarray(alpha, dtype=float)
    curves = {}
    for name, linear_role, cubic_role, power in CURVES:
        linear, cubic = model.coefficient_with_role(linear_role), model.coefficient_with_role(cubic_role)
        names = [n for n in (linear, cubic) if n is not None]
        if linear is None or any(n not in result.parameters for n in names):
            continue  # not in this model, or per flight
        if cubic is not None and "deg^2" not in model.units.get(cubic, ""):
            continue  # not a polynomial in degrees
        values = [result.parameters[n].value for n in names]
        gradient = np.stack([alpha**power, alpha ** (power + 2)][: len(names)], axis=1)
        value = gradient @ np.asarray(values)
        stderr = band(result, names, gradient)
        terms = linear if cubic is None else f"{linear} + {cubic} alpha^2"
        label = (f"({terms}) alpha" if cubic is not None else f"{terms} alpha") if power == 1 else terms
        curves[name] = Curve(alpha, value, stderr, label)
    return curves


@dataclasses.dataclass(frozen=True)
class MachCurve:
    """One curve of `mach_curves`: `mach`, `value` and `stderr` at each Mach number,
    `label` (the coefficient and its law)."""

    mach: np.ndarray
    value: np.ndarray
    stderr: np.ndarray
    label: str


def mach_curves(result, mach=None) -> dict[str, MachCurve]:
    """``{coefficient: MachCurve}`` of a range model's fit (`Model.mach_laws`): the
    drag and every coefficient given a Mach law, over the Mach numbers the shots flew
    (default: 101 points from the slowest station to the fastest launch, from the
    fitted motion), each with its band of one standard error. The laws are linear in
    their unknowns, so the band is exact: the law's gradient (one evaluation per
    unknown) against the fit's covariance. Empty for other models, or where a law's
    unknowns are per flight."""
    model = result.model
    if model.mach_laws is None:
        return {}
    if mach is None:
        speeds = []
        for flight in result.flights:
            path = result.predict(flight.name, points=41)
            speeds.append(np.sqrt(path["u"] ** 2 + path["v"] ** 2 + path["w"] ** 2) / flight.constant("sound_speed"))
        speeds = np.concatenate(speeds)
        mach = np.linspace(float(np.min(speeds)), float(np.max(speeds)), 101)
    mach = np.asarray(mach, dtype=float)
    values = result.values_of(result.flights.names[0])
    curves = {}
    for name, (label, unknowns) in model.mach_laws(None, None).items():
        if any(u not in result.parameters for u in unknowns):
            continue  # per flight: no one curve
        base = np.asarray(model.mach_laws(values, mach)[name][0], dtype=float)
        gradient = np.stack([np.asarray(model.mach_laws({**values, u: values[u] + 1.0}, mach)[name][0]) - base
                             for u in unknowns], axis=1)
        stderr = band(result, list(unknowns), gradient)
        curves[name] = MachCurve(mach, np.broadcast_to(base, mach.shape).copy(), stderr, label)
    return curves
