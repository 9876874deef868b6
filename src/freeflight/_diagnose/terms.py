"""A library of candidate terms, screened by the score test: discovery beyond the
registry's named effects.

A `Term` is ``c * f(x, state)`` added to the derivative of one state (a moment term:
an angular acceleration gains it) or to one measured channel (a drift of the
measurement). With ``c = 0`` the model is unchanged, so the Jacobian column of the
residuals with respect to ``c`` at the current fit costs one forward-mode tangent and
no refit. The score (Lagrange multiplier) test of adding term g to a fit with
residuals r and Jacobian J is::

    T = (g^T r)^2 / Var(g^T r),   Var(g^T r) = sigma^2 g_perp^T R g_perp,   T ~ chi-square(1)

with ``g_perp`` the part of g that J's columns leave and R the identity: the screen
ranks by the independent-noise score, because where the residuals are colored their
model also absorbs the structure a term would explain. Every term is screened shared
by all flights and for each flight alone; those whose score p-value is below
``SCREEN_ALPHA / (terms screened)``, best first and at most `TOP_TERMS`, are refitted
and judged by the search's rule like any candidate (`freeflight._diagnose.search`),
colored residuals allowed for there, with every term screened added to the round's
Bonferroni count.

The built-in library (`builtin_terms`) is derived from the model: every state whose
derivative is another state (an angle whose rate is a state) pairs the angle ``a``
with its rate ``m``; the rate's derivative (the angular acceleration ``a''``) gets
powers and products (``a^2``, ``a|a|``, ``a^3``, ``a A^2`` with A^2 the sum of the
squared angles, ``sin 2a``, ``m^3``, ``m a^2``), trends (``x a``, ``x m``, ``x``) and a
constant, and every channel a drift (``x``, ``x^2``). A model without such pairs gets
the drifts only. Users add terms with ``diagnose(..., terms=[Term(...)])``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from .._model import Model
from .extensions import Candidate, Extension
from .stats import chi2_sf

#: Family-wise level of the screening (Bonferroni over every term screened), and the
#: most terms refitted per round.
SCREEN_ALPHA = 0.01
TOP_TERMS = 3
#: Prefix of the library coefficients in the library model.
PREFIX = "term_"


@dataclasses.dataclass(frozen=True)
class Term:
    """One candidate term with one coefficient c: for each ``target: function`` of
    `effects`, ``c * function(x, state)`` is added to the derivative of state
    `target` (a moment term), or with `channel` to the observed channel `target`.

    - `label`: how the term reads (``"alpha'' ~ alpha^3"``);
    - `effects`: ``{target: function(x, state) -> value}`` (JAX; ``state`` the dict of
      named states); a symmetric body's term acts on every angle alike, so one
      coefficient may reach several states;
    - `meaning`: what a nonzero coefficient says physically, or a callable of the
      fitted coefficient that returns it;
    - `channel`: the targets are measured channels.
    """

    label: str
    effects: Mapping[str, Callable]
    meaning: str | Callable[[float], str] = ""
    channel: bool = False

    def sentence(self, value: float) -> str:
        return self.meaning(value) if callable(self.meaning) else self.meaning

    def __hash__(self):
        return hash((self.label, tuple(self.effects), self.channel))


def kinematic_pairs(model: Model) -> list[tuple[str, str]]:
    """``[(angle, rate)]``: states whose derivative is another state, found by
    evaluating the vector field at random values (none if that fails)."""
    rng = np.random.default_rng(0)
    state = {s: float(rng.uniform(0.2, 0.9)) for s in model.states}
    coef = {c: float(rng.uniform(0.2, 0.9)) for c in model.coefficients}
    inputs = {i: 1.0 for i in model.inputs}
    try:
        derivative = model.vector_field(0.3, state, coef, inputs)
        pairs = [(s, t) for s in model.states for t in model.states
                 if t != s and float(derivative[s]) == state[t]]
    except Exception:  # a user model the probe cannot evaluate: drifts only
        return []
    return pairs


def _stiffness(angle):
    def meaning(value):
        weak = "weakens" if value > 0 else "stiffens"
        return f"a static moment nonlinear in {angle}: the restoring moment {weak} at large angles"
    return meaning


@functools.lru_cache(maxsize=None)
def builtin_terms(model: Model) -> tuple[Term, ...]:
    """The built-in library of `model` (see the module docstring). With several
    angles (alpha and beta of a symmetric body) each moment term acts on every
    angle's equation alike, with one coefficient: ``a'' ~ a A^2`` for each angle a."""
    pairs = kinematic_pairs(model)
    angles = [a for a, _ in pairs]
    out = []
    one = len(pairs) == 1
    name = angles[0] if one else "a"
    rate = pairs[0][1] if one else "a'"

    def term(label, function, meaning):
        """`function(x, s, a, m)` for each pair (angle a, rate m)."""
        effects = {m: (lambda x, s, a=a, m=m: function(x, s, a, m)) for a, m in pairs}
        each = "" if one else f" (each angle a: {', '.join(angles)})"
        out.append(Term(f"{name}'' ~ {label}{each}", effects, meaning))

    if pairs:
        total = (lambda s: sum(s[b] ** 2 for b in angles))
        term(f"{name}^3", lambda x, s, a, m: s[a] ** 3, _stiffness(name))
        if not one:
            term(f"{name} A^2", lambda x, s, a, m: s[a] * total(s), _stiffness("the total angle A"))
        term(f"{name}|{name}|", lambda x, s, a, m: s[a] * jnp.abs(s[a]), _stiffness(name))
        term(f"{name}^2", lambda x, s, a, m: s[a] ** 2,
             f"a static moment asymmetric in {name} (different for positive and negative angles)")
        term(f"sin(2 {name})", lambda x, s, a, m: jnp.sin(2 * jnp.deg2rad(s[a])),
             f"a static moment periodic in {name} (sin 2{name}) that the polynomial terms do not give")
        term(f"{rate}^3", lambda x, s, a, m: s[m] ** 3, "a damping moment nonlinear in the angular rate")
        term(f"{rate} {name}^2", lambda x, s, a, m: s[m] * s[a] ** 2,
             "a damping moment that changes with the angle (nonlinear damping)")
        term(f"x {name}", lambda x, s, a, m: x * s[a], "a static moment that changes along the path")
        term(f"x {rate}", lambda x, s, a, m: x * s[m], "a damping that changes along the path")
        for a, m in pairs:  # moments that need not act alike on every angle
            out.append(Term(f"{a}'' ~ 1", {m: lambda x, s: jnp.ones_like(x)},
                            f"a constant moment on {a} (an asymmetry or trim)"))
            out.append(Term(f"{a}'' ~ x", {m: lambda x, s: x}, f"a moment on {a} that drifts along the path"))
    for c in model.channel_names:
        out.append(Term(f"{c} ~ x", {c: lambda x, s: x}, f"a drift of the {c} measurement along the path",
                        channel=True))
        out.append(Term(f"{c} ~ x^2", {c: lambda x, s: x * x},
                        f"a drift of the {c} measurement that grows along the path", channel=True))
    return tuple(out)


# One library model per (model, terms): its coefficients held at 0 reproduce the model.
_LIBRARY: dict = {}


def library_model(model: Model, terms: Sequence[Term]) -> Model:
    """`model` with one held-at-0 coefficient per term (``term_0``, ``term_1``, ...)."""
    key = (model, tuple(terms))  # Terms hash by label and targets
    if key in _LIBRARY:
        return _LIBRARY[key]
    names = [f"{PREFIX}{k}" for k in range(len(terms))]
    base_field, base_observe = model.vector_field, model.observation

    def vector_field(x, state, coef, inputs):
        derivative = dict(base_field(x, state, coef, inputs))
        for name, t in zip(names, terms):
            for target, function in ({} if t.channel else t.effects).items():
                derivative[target] = derivative[target] + coef[name] * function(x, state)
        return derivative

    def observe(x, state, coef, inputs):
        observed = dict(base_observe(x, state, coef, inputs))
        for name, t in zip(names, terms):
            for target, function in (t.effects if t.channel else {}).items():
                observed[target] = observed[target] + coef[name] * function(x, state)
        return observed

    def start(_, flights, fixed):
        return model.start(model, flights, fixed) if model.start is not None else {}

    result = model.replace(
        name=model.name + "+terms", coefficients=model.coefficients + tuple(names), vector_field=vector_field,
        channels=model.channel_names, observe=observe, held={**model.held, **{n: 0.0 for n in names}},
        start=start if model.start is not None else None, batch_start=None, density_variant=None,
        units={**model.units, **{n: "" for n in names}},
        description=f"{model.name} with {len(terms)} library terms held at 0. " + model.description)
    _LIBRARY[key] = result
    _TERMS_OF[result] = tuple(terms)
    from . import variants  # the library model holds every extension already: it is its own extended model

    variants._ORIGINAL[result] = variants.original(model)
    return result


class TermLibrary(Extension):
    """The library screened by the score test (``effect`` "term"); see the module."""

    name = "term"
    description = "a term of the library of powers, products, trends and drifts, screened by the score test"

    def candidates(self, result) -> list[Candidate]:  # proposed by `screen`, which sees the search's spec
        return []

    def describe(self, before, after, target) -> str:
        term, name = self._term(after)
        p = after.parameters[name]
        where = f" in {target}" if target else ""
        equation = term.label.split(" ~ ")
        return (f"{equation[0]} gains {p.value:+.3g} ± {p.stderr or math.nan:.2g} x {equation[1]}{where}: "
                f"{term.sentence(p.value)} (a library term: no registered effect explains it as well)")

    def _term(self, after):
        model = after.model
        terms = _TERMS_OF[model]
        for name in after.free:
            base = name.split("[")[0]
            if base.startswith(PREFIX) and base in model.coefficients:
                return terms[int(base[len(PREFIX):])], name
        raise KeyError("no library term in this fit")


_TERMS_OF: dict = {}  # library model -> its terms


def screen(spec, before, flights, integrator, terms: Sequence[Term] = ()):
    """``([(score p, candidate)], screened)``: the library terms of `spec`'s model
    that the score test calls significant against the fit `before` (p below
    ``SCREEN_ALPHA / screened``), best first, at most `TOP_TERMS`, each shared by all
    flights or of one flight (``target``); and how many terms were screened (the
    search adds them to its Bonferroni count). Empty where nothing passes or the
    library cannot be built."""
    from .._errors import FreeflightError

    if spec.model in _TERMS_OF:  # a term was adopted already: the same library model
        model = spec.model
        library = _TERMS_OF[model]
    else:
        library = builtin_terms(spec.model) + tuple(terms)
        if not library:
            return [], 0
        model = library_model(spec.model, library)
    names = [f"{PREFIX}{k}" for k in range(len(library))]
    taken = set(before.free)
    try:
        problem = spec.extend(Candidate(free=tuple(n for n in names if n not in taken), model=model),
                              model).problem(flights, integrator)
        layout = problem.layout
        theta = np.array([before.parameters[n].value if n in before.parameters else 0.0 for n in layout.free])
        residuals, jacobian = (np.asarray(a) for a in problem.residuals_and_jacobian(theta))
    except (FreeflightError, ValueError, ArithmeticError, KeyError):
        return [], 0
    free = list(layout.free)
    names = [n for n in names if n in free and n not in taken]
    columns = [free.index(n) for n in names]
    if not columns:
        return [], 0
    others = [i for i in range(len(free)) if i not in columns]
    if not np.all(np.isfinite(jacobian)) or not np.all(np.isfinite(residuals)):
        return [], 0
    j0, g_all = jacobian[:, others], jacobian[:, columns]
    shape = np.shape(problem.data.mask)  # (F, S, C)
    rows = shape[1] * shape[2]  # residual rows per flight
    complement = Complement(j0)
    variance = before.sd**2 if problem.noise.estimated else 1.0
    # The screen ranks by the independent-noise score: where the residuals are colored
    # their model also absorbs the structure a term would explain (smooth model error
    # looks like colored noise), and the colored score would hide it. The decision is
    # the search's rule on the refit, whose own residuals then show whether the term
    # took the correlation away; its Bonferroni count includes every term screened.
    proposals = []  # (statistic, p, term index, flight or None)
    flight_names = list(flights.names)
    versions = [None] + (list(range(shape[0])) if shape[0] > 1 else [])
    tested = len(names) * len(versions)
    for k in range(len(names)):
        for f in versions:
            where = slice(None) if f is None else slice(f * rows, (f + 1) * rows)
            g = g_all[where, k]
            if not np.any(g):
                continue
            statistic = complement.score(g, residuals[where], where, variance)
            if statistic is None:
                continue
            p = chi2_sf(statistic, 1.0)
            if p < SCREEN_ALPHA / tested:
                proposals.append((statistic, p, k, f))
    proposals.sort(key=lambda item: -item[0])
    out = []
    for statistic, p, k, f in proposals[:TOP_TERMS]:
        name = names[k] if f is None else f"{names[k]}[{flight_names[f]}]"
        target = None if f is None else flight_names[f]
        label = library[int(names[k][len(PREFIX):])].label + ("" if f is None else f" [{flight_names[f]}]")
        out.append((p, Candidate(target=target, free=(name,), model=model, label=label)))
    return out, tested


class Complement:
    """What the columns of a Jacobian `j0` ``(m, p)`` leave of other columns, for
    score statistics: one SVD (its rank cut as ``lstsq``'s), then each column costs
    only its rows, so that the columns of every flight alone (zero elsewhere) cost
    what one column of all flights does."""

    def __init__(self, j0):
        u, singular, _ = np.linalg.svd(np.asarray(j0, dtype=float), full_matrices=False)
        cut = singular[0] * max(np.shape(j0)) * np.finfo(float).eps if singular.size else 0.0
        self.basis = u[:, singular > cut]

    def score(self, g, r, where=slice(None), variance=1.0):
        """The score statistic ``(g^T r)^2 / (variance |g_perp|^2)`` of the column that
        is `g` on the rows `where` and zero elsewhere, against the residuals `r` on
        those rows (independent noise of `variance`), or None where `g` lies in the
        columns' span."""
        h = self.basis[where].T @ g
        left = variance * float(g @ g - h @ h)
        if not left > 1e-12 * variance * float(g @ g):
            return None
        return float(g @ r) ** 2 / left


def _score(g, r, j0, variance):
    """The score statistic of column `g` against residuals `r` and Jacobian `j0`
    (independent noise of `variance`) by an explicit least squares: `Complement`'s
    reference."""
    coefficients, *_ = np.linalg.lstsq(j0, g, rcond=None)
    g_perp = g - j0 @ coefficients
    denominator = variance * float(g_perp @ g_perp)
    if not denominator > 0:
        return None
    return float(g @ r) ** 2 / denominator
