"""The extension registry: built-ins, user extensions in a few lines, and extensions
that misbehave without stopping a diagnosis.

Diagnoses here use the shapes of test_diagnose_null (three Gemini-like flights of 20
stations, `pitch-cubic`), so that they share its compiled solve.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import freeflight as ff
from freeflight._diagnose import variants
from problems import gemini_flights

BUILT_IN = ("nonlinear-static", "nonlinear-damping", "flight-specific", "channel-bias", "density-variation",
            "roll-acceleration", "trim", "magnus")


def three_flights(seed=0, overrides=None):
    flights = gemini_flights(seed=seed, noise=0.5, stations=20, overrides=overrides)
    return ff.Flights([flights["run575"], flights["run582"], flights["run585"]])


def quiet_diagnose(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.diagnose(*args, **kwargs)


def test_built_ins_are_registered_in_order():
    assert ff.extensions.names()[: len(BUILT_IN)] == BUILT_IN
    for name in BUILT_IN:
        extension = ff.extensions.get(name)
        assert isinstance(extension, ff.Extension) and extension.name == name
    with pytest.raises(ff.ModelError, match="unknown extension"):
        ff.extensions.get("no-such-thing")
    with pytest.raises(ff.ModelError, match="already registered"):
        ff.extensions.register(ff.extensions.get("trim"))
    with pytest.raises(ff.ModelError, match="not an Extension"):
        ff.extensions.register(object())


@pytest.mark.parametrize("model, applicable", [
    ("pitch-cubic", {"nonlinear-static", "nonlinear-damping", "channel-bias", "density-variation"}),
    ("tricyclic", {"channel-bias", "density-variation", "trim", "magnus"}),
    ("rolling-trim", {"nonlinear-static", "channel-bias", "density-variation", "roll-acceleration", "trim"}),
])
def test_which_built_ins_apply(model, applicable):
    """On one flight; a second flight adds flight-specific, a density column removes
    density-variation."""
    model = ff.models.get(model)
    columns = {c: np.ones(10) for c in (*model.channel_names, *model.constants)}
    flight = ff.Flight("one", np.linspace(1.0, 10.0, 10), columns)

    def applying(flights):
        problem = ff.Problem.build(model, flights)
        return {name for name in BUILT_IN if ff.extensions.get(name).applies(problem)}

    assert applying([flight]) == applicable
    assert applying([flight, flight.replace(name="two")]) == applicable | {"flight-specific"}
    assert applying([flight.with_columns(density=np.ones(10))]) == applicable - {"density-variation"}


@pytest.mark.parametrize("name", ["pitch-cubic", "tricyclic", "rolling-trim"])
def test_extended_model_reproduces_the_model_at_null(name):
    """Biases and the density gradient held at 0 change nothing; a bias adds, the
    gradient scales the aerodynamic terms only."""
    model = ff.models.get(name)
    home = ff.extensions.extended(model)
    assert ff.extensions.extended(home) is home and variants.original(home) is model
    extras = set(home.coefficients) - set(model.coefficients)
    assert extras == {f"bias_{c}" for c in model.channel_names} | {ff.extensions.GRADIENT}
    assert all(home.held[e] == 0.0 for e in extras)
    rng = np.random.default_rng(0)
    state = {s: jnp.asarray(rng.normal()) for s in model.states}
    coef = {c: jnp.asarray(abs(rng.normal()) + 0.1) for c in model.coefficients}
    inputs = {k: jnp.asarray(1.1) for k in model.constants}
    null = {**coef, **{e: jnp.asarray(0.0) for e in extras}}
    x = 3.0
    for s, value in model.vector_field(x, state, coef, inputs).items():
        assert float(home.vector_field(x, state, null, inputs)[s]) == pytest.approx(float(value), rel=1e-14)
    for c, value in model.observation(x, state, coef, inputs).items():
        shifted = home.observation(x, state, {**null, f"bias_{c}": jnp.asarray(0.25)}, inputs)
        assert float(shifted[c]) == pytest.approx(float(value) + 0.25)
    # The gradient leaves x = 0 alone and changes the motion downstream.
    graded = {**null, ff.extensions.GRADIENT: jnp.asarray(-0.01)}
    at_zero = home.vector_field(0.0, state, graded, inputs)
    assert all(float(at_zero[s]) == pytest.approx(float(v)) for s, v in
               model.vector_field(0.0, state, coef, inputs).items())
    downstream = home.vector_field(x, state, graded, inputs)
    assert any(float(downstream[s]) != pytest.approx(float(v)) for s, v in
               model.vector_field(x, state, coef, inputs).items())


def test_a_density_variant_is_a_field_of_the_model():
    custom = ff.models.get("pitch-cubic").replace(name="my-pitch", density_variant=None)
    assert ff.extensions.GRADIENT not in ff.extensions.extended(custom).coefficients
    field = ff.extensions.scaled_coefficients(custom.vector_field, ("C1", "C2", "C3", "C4"))
    opted = custom.replace(name="my-pitch-2", density_variant=field)
    assert ff.extensions.GRADIENT in ff.extensions.extended(opted).coefficients


class PerFlightDamping(ff.Extension):
    """Every flight its own damping coefficient at once (a user's extension)."""

    name = "per-flight-damping"

    def candidates(self, result):
        if "C1" not in result.free:  # already per flight
            return []
        return [ff.extensions.Candidate(per_flight=("C1",), label="C1 per flight")]

    def describe(self, before, after, target):
        values = ", ".join(f"{after.parameters[n].value:.3g}" for n in after.free if n.startswith("C1["))
        return f"the flights are damped differently: C1 = {values}"


@pytest.fixture
def registered():
    extension = ff.extensions.register(PerFlightDamping())
    yield extension
    ff.extensions.unregister(extension.name)


def test_a_user_extension_takes_part(registered):
    assert "per-flight-damping" in ff.extensions.names()
    flights = three_flights(1, overrides={"run575": {"C1": -0.012}, "run585": {"C1": 0.0}})
    diagnosis = quiet_diagnose("pitch-cubic", flights, extensions=["per-flight-damping"], max_rounds=2)
    top = diagnosis.findings[0]
    assert top.effect == "per-flight-damping" and top.accepted
    assert set(top.parameters) == {"C1[run575]", "C1[run582]", "C1[run585]"}  # 2 more unknowns than shared C1
    assert top.cause.startswith("the flights are damped differently")
    assert len(diagnosis.candidates) == 1  # nothing left to propose after it
    # Registered extensions join the default list.
    default = quiet_diagnose("pitch-cubic", flights, max_rounds=1)
    assert "per-flight-damping" in {f.effect for f in default.candidates[0]}


class Misbehaving(ff.Extension):
    name = "misbehaving"

    def candidates(self, result):
        return [
            ff.extensions.Candidate(free=("C9",), label="unknown name"),  # cannot be set up
            ff.extensions.Candidate(free=("C4",), guess={"C4": 50.0}, label="blows up"),  # does not integrate
            ff.extensions.Candidate(label="adds nothing"),  # not an extension at all
        ]

    def describe(self, before, after, target):
        raise RuntimeError("a bug in describe")


class Broken(ff.Extension):
    name = "broken"

    def candidates(self, result):
        raise KeyError("a bug in candidates")


class NeverApplies(ff.Extension):
    name = "never"

    def applies(self, problem):
        raise ValueError("a bug in applies")

    def candidates(self, result):
        raise AssertionError("never called")


def test_misbehaving_extensions_never_stop_a_diagnosis():
    flights = three_flights(0)
    diagnosis = quiet_diagnose("pitch-cubic", flights, fix={"C4": 0.0},
                               extensions=[Misbehaving(), Broken(), NeverApplies(), "nonlinear-static"])
    tried = {f.label: f for f in diagnosis.candidates[0]}
    assert set(tried) == {"unknown name", "blows up", "adds nothing", "C4"}
    assert not any(tried[label].accepted for label in ("unknown name", "blows up", "adds nothing"))
    assert tried["unknown name"].after is None and "could not be set up" in tried["unknown name"].cause
    assert tried["blows up"].after is None and not tried["blows up"].converged
    assert "do not integrate" in tried["blows up"].cause
    assert "adds no unknowns" in " ".join(tried["adds nothing"].notes)
    assert any("'broken' failed to propose candidates" in n for n in diagnosis.notes)
    for finding in tried.values():
        finding.to_dict()  # JSON-safe even when failed
    diagnosis.to_json()


def _doc_example():
    text = (Path(__file__).resolve().parents[1] / "docs" / "diagnosis.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    return next(b for b in blocks if "class PerFlightDamping" in b)


def test_the_documented_extension_example_runs():
    """docs/diagnosis.md shows how to add an extension; the example must run as written."""
    namespace = {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
            exec(compile(_doc_example(), "docs/diagnosis.md", "exec"), namespace)
        diagnosis = namespace["diagnosis"]
        assert diagnosis.findings and diagnosis.findings[0].effect == "per-flight-damping"
    finally:
        ff.extensions.unregister("per-flight-damping")
