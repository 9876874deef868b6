"""Diagnosis finds effects hidden in the data, and names them.

Each case generates data with one effect that only the data carry (never passed to
`diagnose`), runs `diagnose` from the model without it, and requires:

- the effect and its target to be the first (top) finding, and the only one;
- the extended fit's standard deviation back at the noise actually added (15%);
- the added coefficient to match the hidden value;
- where a residual check looks for that signature, the check to flag it.

Cases share problem shapes (four Gemini flights of 24 stations; one tricyclic flight of
30 stations) so that one compiled, batched solve serves each group (see
`freeflight._diagnose.batch`).

The paper's story (case 2, run 582): run582's static moment differs by a few percent
from the other three flights. It is the flight with the smallest amplitude (6 deg), so
its misfit is small: at 0.3 and 0.5 deg of noise a 5% smaller C3 is found in every
seed tried (8 of 8); at 0.7 deg a 5% change sits at the edge of detection (found in 5
of 8 seeds, in one more the flight was named but through its damping), so the 0.7 deg
case hides a 7% change (found in 7 of 8 seeds). A *larger* C3 for run582 is harder:
a small-amplitude flight oscillating faster looks like a softer cubic static term C4,
which the shared C4 partly absorbs.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from freeflight._synthesize import synthesize
from freeflight.models import rolling_trim as rt
from problems import GEMINI, TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, gemini_flights, offset_guess

TRICYCLIC_STATIONS = np.linspace(0.0, 200.0, 30)
TRICYCLIC_NOISE = 0.1


@dataclasses.dataclass(frozen=True)
class Hidden:
    """One hidden effect: `make()` returns (flights, RMS of the noise added)."""

    id: str
    make: Callable
    effect: str
    target: str | None
    parameter: str  # the added coefficient of the top finding
    truth: float  # its hidden value
    tolerance: float  # relative
    options: dict = dataclasses.field(default_factory=dict)
    model: str = "pitch-cubic"
    flags: tuple[str, str] | None = None  # (check name, word in its text) that must be flagged


def _gemini(overrides=None, noise=0.5, seed=0):
    return lambda: gemini_flights(seed=seed, noise=noise, overrides=overrides, return_noise=True)


def _tricyclic(alpha, beta, seed=1):
    rng = np.random.default_rng(seed)
    noise = {c: rng.normal(0.0, TRICYCLIC_NOISE, TRICYCLIC_STATIONS.size) for c in ("alpha", "beta")}
    flight = ff.Flight("case1", TRICYCLIC_STATIONS, {
        "alpha": alpha + noise["alpha"], "beta": beta + noise["beta"],
        "Ix_Iy": np.full(TRICYCLIC_STATIONS.size, TRICYCLIC_IX_IY),
    })
    return ff.Flights([flight]), float(np.sqrt(np.mean(np.concatenate(list(noise.values())) ** 2)))


def _tricyclic_bias():
    alpha, beta = ref.trajectory_tricyclic(TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, TRICYCLIC_STATIONS)
    return _tricyclic(alpha, beta + 0.3)  # the beta reference is misaligned by 0.3 deg


DENSITY_GRADIENT = -0.002  # density falls by 40% over the 200 ft


def _tricyclic_density():
    b = {"p": TRICYCLIC["p"], **{f"B{i}": TRICYCLIC[f"A{i}"] for i in range(1, 5)}}
    alpha, beta = ref.trajectory_tricyclic_density(b, TRICYCLIC_IC, TRICYCLIC_IX_IY,
                                                   lambda x: 1.0 + DENSITY_GRADIENT * x, TRICYCLIC_STATIONS)
    return _tricyclic(alpha, beta)


MAGNUS = 0.04  # M p = 0.002 /ft, half the damping A1


def _tricyclic_magnus():
    motion = ff.simulate(ff.models.get("tricyclic"), {**TRICYCLIC, **TRICYCLIC_IC, "M": MAGNUS},
                         TRICYCLIC_STATIONS, constants={"Ix_Iy": TRICYCLIC_IX_IY})
    return _tricyclic(motion["alpha"], motion["beta"])


def _tricyclic_trimmed():
    return _tricyclic(*ref.trajectory_tricyclic(TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, TRICYCLIC_STATIONS))


ROLL_NOISE = 0.3
ROLL_ACCELERATION = -0.0004  # the roll rate falls by 8% over the 60 ft
ROLL_TRUTH = {**{k: v for k, v in rt.CASE4.items() if k != "Ix_Iy"}, "p1": ROLL_ACCELERATION}


def _rolling():
    exact = synthesize("rolling-trim", ROLL_TRUTH, stations=rt.CASE4_STATIONS, length=rt.CASE4_LENGTH,
                       constants={"Ix_Iy": rt.CASE4["Ix_Iy"]})[0]
    rng = np.random.default_rng(0)
    noise = {c: rng.normal(0.0, ROLL_NOISE, exact.n_stations) for c in ("theta", "psi")}
    flight = exact.with_columns(**{c: exact.columns[c] + noise[c] for c in noise})
    return ff.Flights([flight]), float(np.sqrt(np.mean(np.concatenate(list(noise.values())) ** 2)))


def _rolling_guess():
    """Near the constant-roll optimum (the path-mean roll rate): the model's own start
    is poor at these angles (see test_case4_rolling_trim), and the fitter's robustness
    is tested there, not here."""
    guess = {k: v for k, v in ROLL_TRUTH.items() if k != "p1"}
    guess["p0"] = ROLL_TRUTH["p0"] + ROLL_ACCELERATION * rt.CASE4_LENGTH / 2
    return offset_guess(guess, 0.02)


RUN582 = GEMINI["C3"]
CASES = [
    Hidden("run582-C3-5pct-noise0.3", _gemini({"run582": {"C3": 0.95 * RUN582}}, 0.3), "flight-specific", "run582",
           "C3[run582]", 0.95 * RUN582, 0.02),
    Hidden("run582-C3-5pct-noise0.5", _gemini({"run582": {"C3": 0.95 * RUN582}}, 0.5), "flight-specific", "run582",
           "C3[run582]", 0.95 * RUN582, 0.02),
    Hidden("run582-C3-7pct-noise0.7", _gemini({"run582": {"C3": 0.93 * RUN582}}, 0.7), "flight-specific", "run582",
           "C3[run582]", 0.93 * RUN582, 0.03),
    Hidden("nonlinear-static", _gemini(seed=3), "nonlinear-static", None, "C4", GEMINI["C4"], 0.15,
           {"fix": {"C4": 0.0}}, flags=("phase-drift", "the fit")),
    Hidden("nonlinear-damping", _gemini(seed=3), "nonlinear-damping", None, "C2", GEMINI["C2"], 0.15,
           {"fix": {"C2": 0.0}}),
    Hidden("channel-bias", _tricyclic_bias, "channel-bias", "beta", "bias_beta", 0.3, 0.15, model="tricyclic",
           flags=("bias", "offset")),
    Hidden("density-variation", _tricyclic_density, "density-variation", None, "rho_gradient", DENSITY_GRADIENT,
           0.1, model="tricyclic", flags=("period-drift", "lengthens")),
    Hidden("magnus", _tricyclic_magnus, "magnus", None, "M", MAGNUS, 0.1, model="tricyclic"),
    Hidden("trim", _tricyclic_trimmed, "trim", None, "A3", TRICYCLIC["A3"], 0.3, {"fix": {"A3": 0.0, "A4": 0.0}},
           model="tricyclic", flags=("roll-frequency", "trim")),
    Hidden("roll-acceleration", _rolling, "roll-acceleration", None, "p1", ROLL_ACCELERATION, 0.1,
           {"guess": "rolling", "integrator": ff.Integrator(blow_up=1e6)}, model="rolling-trim"),
]

_DIAGNOSES: dict[str, tuple] = {}


def diagnosed(case: Hidden):
    """``(diagnosis, noise)`` of a case, computed once per test session."""
    if case.id not in _DIAGNOSES:
        flights, noise = case.make()
        options = dict(case.options)
        if options.get("guess") == "rolling":
            options["guess"] = _rolling_guess()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
            _DIAGNOSES[case.id] = ff.diagnose(case.model, flights, **options), noise
    return _DIAGNOSES[case.id]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hidden_effect_is_the_top_finding(case):
    diagnosis, noise = diagnosed(case)
    assert diagnosis.base.converged, diagnosis.base.message
    assert diagnosis.findings, diagnosis.summary()
    top = diagnosis.findings[0]
    assert (top.effect, top.target) == (case.effect, case.target), diagnosis.summary()
    assert top.accepted and top.converged and top.p_value < diagnosis.alpha
    assert top.delta_bic < 0 and top.holdout_gain is not None and top.holdout_gain > 0
    assert case.parameter in top.parameters
    value = top.parameters[case.parameter]["value"]
    assert value == pytest.approx(case.truth, rel=case.tolerance), top.parameters
    # Back at the noise level, and nothing else found once the effect is in the model.
    assert top.sd_after == pytest.approx(noise, rel=0.15), (top.sd_after, noise)
    assert top.sd_before > top.sd_after
    assert len(diagnosis.findings) == 1, [f.label for f in diagnosis.findings]
    assert diagnosis.final is top.after


@pytest.mark.parametrize("case", [c for c in CASES if c.flags], ids=[c.id for c in CASES if c.flags])
def test_residual_checks_see_the_signature(case):
    diagnosis, _ = diagnosed(case)
    name, word = case.flags
    flagged = [c for c in diagnosis.checks if c.name == name and c.flagged]
    assert flagged, [c.text for c in diagnosis.checks if c.name == name]
    assert any(word in c.text for c in flagged)


@pytest.mark.parametrize("case", CASES[:3], ids=[c.id for c in CASES[:3]])
def test_run582_is_named_as_that_flights_static_moment(case):
    """The cause reads like the paper's diagnosis: which flight, which moment, which way."""
    top = diagnosed(case)[0].findings[0]
    assert top.cause.startswith(
        "run582 oscillates at a lower frequency than the other flights: its static moment C3 is")
    assert "smaller" in top.cause and "%" in top.cause
    assert list(top.parameters) == ["C3[run582]"]


def test_candidates_of_every_round_are_reported():
    diagnosis, _ = diagnosed(CASES[1])
    first = diagnosis.candidates[0]
    labels = {f.label for f in first}
    # 4 flights x (C1, C3), the channel bias and the density gradient.
    assert labels == {f"{c}[{f}]" for c in ("C1", "C3") for f in ("run575", "run582", "run584", "run585")} \
        | {"bias_alpha", "rho_gradient"}
    assert [f.accepted for f in first].count(True) == 1 and first[0].accepted
    assert len(diagnosis.candidates) == 2 and not any(f.accepted for f in diagnosis.candidates[1])
    for finding in first:
        assert finding.before is diagnosis.base
        assert math.isfinite(finding.p_value) and 0 <= finding.p_value <= 1


def test_report_and_json_carry_the_findings(tmp_path):
    import json

    diagnosis, _ = diagnosed(CASES[1])
    text = diagnosis.summary()
    assert "run582 oscillates at a lower frequency" in text and "### Rule" in text
    path = tmp_path / "diagnosis.json"
    data = json.loads(diagnosis.to_json(path))
    assert json.loads(path.read_text()) == data
    assert set(data) >= {"base", "findings", "final", "checks", "rule"}
    finding = data["findings"][0]
    assert set(finding) >= {"effect", "target", "parameters", "sd_before", "sd_after", "p_value", "delta_bic",
                            "holdout_gain", "cause", "accepted", "converged"}
    assert finding["effect"] == "flight-specific" and finding["target"] == "run582"
    assert set(finding["parameters"]["C3[run582]"]) == {"value", "stderr"}
    assert data["final"]["parameters"]["C3[run582]"]["value"] == pytest.approx(
        finding["parameters"]["C3[run582]"]["value"])


def test_linearized_holdout_matches_refitting_every_fold():
    """Held-out validation refits each training fold (contiguous blocks of stations)
    by one Gauss-Newton correction from the full-data solution. Refitting every fold
    to convergence (the same batched solve, the held-out stations removed) gives
    nearly the same gain."""
    from freeflight._diagnose import batch, search

    diagnosis, _ = diagnosed(CASES[1])
    top = diagnosis.findings[0]
    flights, home = diagnosis.base.flights, ff.extensions.extended(diagnosis.base.model)
    folds = search.HOLDOUT_FOLDS
    errors = []
    for spec, fitted in [(search.Spec(home, {}, (), ()), diagnosis.base),
                         (search.Spec(home, {}, ("C3[run582]",), ()), top.after)]:
        full = spec.problem(flights, None)
        assert full.free == fitted.free
        jobs = []
        for j in range(folds):
            assert search.correlation_length(fitted.residual_correlation) == 0  # white: no margin
            training = ff.Flights([f.with_columns(alpha=np.where(np.arange(f.n_stations) * folds // f.n_stations == j,
                                                                 np.nan,
                                                                 f.columns["alpha"])) for f in flights])
            jobs.append(batch.Job(spec.problem(training, None), fitted.free_values, width=16))
        total = 0.0
        for j, refit in enumerate(batch.refit_many(jobs)):
            assert refit.ok, refit.error
            observed = full.observed(refit.result.free_values)[..., 0]
            held = np.arange(observed.shape[1]) * folds // observed.shape[1] == j
            total += float(np.sum((np.asarray(full.data.measured)[..., 0] - observed)[:, held] ** 2))
        errors.append(total)
    # Contiguous blocks are extrapolated from their neighbours: one correction is a
    # little further from the refit than with interleaved folds (measured 0.182
    # against 0.152 here; interleaved: within 0.02).
    assert top.holdout_gain == pytest.approx(1.0 - errors[1] / errors[0], abs=0.04)


# -- real data: a large-amplitude pendulum ----------------------------------------------------


def _pendulum_path():
    root = Path(__file__).resolve().parents[1]
    for shared in (root / "shared", root.parent / "shared"):
        path = shared / "data" / "pendulum" / "wood-bob.csv"
        if path.exists():
            return path
    return None


GRAVITY_OVER_LENGTH = 9.81 / 0.334  # 1/s^2, the README's l = 0.315 m + d / 2
SIN_SERIES_C4 = -GRAVITY_OVER_LENGTH / 6 * (math.pi / 180) ** 2  # -5.08e-5 g/l per deg^2


@pytest.mark.skipif(_pendulum_path() is None, reason="shared/data/pendulum/wood-bob.csv not present")
def test_real_pendulum_has_a_softening_static_moment():
    """A wooden-bob pendulum released from 56 deg (x is time in s): from the linear
    model (C2 = C4 = 0) diagnosis must find the period growing with amplitude, C4 < 0,
    of the order of the sin series' -(g/l)/6 (pi/180)^2. Every second station of the
    first 15 s keeps the test short (213 stations, ~13 swings)."""
    record = ff.read_flights(_pendulum_path())[0]
    keep = (np.arange(record.n_stations) % 2 == 0) & (record.x <= 15.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", record.select(keep), fix={"C2": 0.0, "C4": 0.0})
    effects = [f.effect for f in diagnosis.findings]
    assert effects and effects[0] == "nonlinear-static", diagnosis.summary()
    c4 = diagnosis.findings[0].parameters["C4"]["value"]
    assert 3 * SIN_SERIES_C4 < c4 < SIN_SERIES_C4 / 3, (c4, SIN_SERIES_C4)
    assert diagnosis.findings[0].sd_after < 0.5 * diagnosis.base.sd
    # What follows the static moment is the record's offset from the equilibrium (a
    # channel bias, a constant moment from the term library, rivals named), or what
    # the final fit leaves unexplained is said.
    assert diagnosis.remaining or all(f.effect in ("channel-bias", "term") for f in diagnosis.findings[1:])
