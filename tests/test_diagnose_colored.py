"""Discovery on residuals as real data have them: colored noise, effects hidden in one
flight, causes outside the registry.

Data from the independent SciPy reference (`reference_equations`), never from
freeflight. The measures of the discovery issue:

- a correctly specified model under AR(1) noise of lag-1 correlation 0.9 (four
  Gemini flights of 120 stations, 0.5 deg) gives a finding in at most 5% of 40 seeds
  (measured: 1 of 40; the independent-noise rule found something in 4 of 4), and its
  final fit says its residuals are colored;
- a 4% smaller C3 hidden in run584 at 0.5 deg is found in at least 5 of 6 seeds
  (measured 6 of 6) and never given to another flight without run584 named as its
  rival;
- causes outside the registry (run584's stations recorded 3 ft short from x = 100
  ft on; a bias of run584 drifting to 2 deg) get no confident registry cause:
  either no finding and the structure described where it is, or findings that say
  they explain the data in part only; the drift, which the term library has, may be
  found as its library term;
- a softening cubic static moment in a linear tricyclic flight is found by the term
  library as ``a'' ~ a A^2`` with the truth's coefficient, a user's term where it
  was hidden, and a sin(2 alpha) static moment as that term or as C4 with the term
  named as its rival.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from problems import GEMINI, GEMINI_FLIGHTS, ar1_series, gemini_flights

DENSE = np.linspace(5.0, 200.0, 120)
STATIONS = np.linspace(5.0, 200.0, 24)
NOISE = 0.5


@pytest.fixture(scope="module")
def clean_dense():
    return {n: ref.trajectory_pitch_cubic(GEMINI, {"alpha0": a, "dalpha0": d}, DENSE)
            for n, (a, d) in GEMINI_FLIGHTS.items()}


def _diagnose(flights, model="pitch-cubic"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.diagnose(model, flights)


def test_colored_noise_gives_no_findings_and_says_it_is_colored(clean_dense):
    diagnoses = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        flights = ff.Flights([ff.Flight(n, DENSE, {"alpha": clean_dense[n] + NOISE * ar1_series(rng, DENSE.size, 0.9)})
                              for n in GEMINI_FLIGHTS])
        diagnoses.append(_diagnose(flights))
    found = [(seed, [f.label for f in d.findings]) for seed, d in enumerate(diagnoses) if d.findings]
    assert len(found) <= 2, found  # 5% of 40
    # The base checks allow for the correlation: they rarely flag (measured 0 of 10
    # with independent-noise tests flagging every seed before).
    flagged = [seed for seed, d in enumerate(diagnoses) if d.flagged]
    assert len(flagged) <= 4, [(s, [c.text for c in diagnoses[s].flagged]) for s in flagged]
    colored = [d for d in diagnoses if any("autocorrelated" in text for text in d.remaining)]
    assert len(colored) >= 36
    assert all(d.base.residual_model["alpha"][0] >= 1 for d in diagnoses)


@pytest.mark.parametrize("seed", range(6))
def test_a_flight_specific_c3_is_found_in_its_flight_or_the_rival_is_named(seed):
    flights = gemini_flights(seed=seed, noise=NOISE, stations=24, overrides={"run584": {"C3": 0.96 * GEMINI["C3"]}})
    diagnosis = _diagnose(flights)
    assert diagnosis.findings, diagnosis.summary()
    top = diagnosis.findings[0]
    assert top.label == "C3[run584]" or "C3[run584]" in top.rivals, diagnosis.summary()
    if top.label == "C3[run584]":
        assert top.parameters["C3[run584]"]["value"] < GEMINI["C3"]
    assert set(top.to_dict()) >= {"rivals", "moved"}


def _offset_or_drift(seed, kind):
    rng = np.random.default_rng(seed)
    flights = []
    for name, (a0, da0) in GEMINI_FLIGHTS.items():
        x_true = np.where(STATIONS >= 100, STATIONS + 3.0, STATIONS) if (kind == "offset" and name == "run584") \
            else STATIONS
        alpha = ref.trajectory_pitch_cubic(GEMINI, {"alpha0": a0, "dalpha0": da0}, x_true)
        if kind == "drift" and name == "run584":
            alpha = alpha + 2.0 * (STATIONS - STATIONS[0]) / (STATIONS[-1] - STATIONS[0])
        flights.append(ff.Flight(name, STATIONS, {"alpha": alpha + rng.normal(0.0, NOISE, STATIONS.size)}))
    return ff.Flights(flights)


@pytest.mark.parametrize("kind", ["offset", "drift"])
@pytest.mark.parametrize("seed", range(3))
def test_a_cause_outside_the_registry_gets_no_confident_registry_name(kind, seed):
    diagnosis = _diagnose(_offset_or_drift(seed, kind))
    for finding in diagnosis.findings:  # a registry finding must say it explains the data in part only
        assert finding.effect == "term" or diagnosis.remaining or finding.rivals, diagnosis.summary()
    if kind == "offset":
        # measured: no finding, and the structure named at run584 from x ~ 90 to 124 ft
        assert not diagnosis.findings, diagnosis.summary()
        where = [text for text in diagnosis.remaining if "run584 alpha" in text]
        assert where and "largest between x = 89.78 and 123.7" in where[0], diagnosis.remaining
        assert "no candidate explains" in where[0]
    else:
        # The drift is no registered effect but it is a library term (a drift of
        # run584's alpha, ``alpha ~ x [run584]``): found as that term, or as another
        # term of run584 with that one named as its rival (the cause not determined),
        # or, where the screen misses it, the residual correlation named at run584
        # with the drift it carries. (Before the screen's score was computed from one
        # SVD, terms already in the fit's span got rounding-noise statistics of 1e23
        # and took the screen's places: the structure was only described.)
        terms = [f for f in diagnosis.findings if f.effect == "term" and f.target == "run584"]
        drift = "alpha ~ x [run584]"
        assert (any(f.label == drift or drift in f.rivals for f in terms)
                or any("in run584" in text and "drift by +" in text for text in diagnosis.remaining)), \
            diagnosis.summary()
        assert all(f.effect == "term" for f in diagnosis.findings), diagnosis.summary()  # no registry cause


def test_checks_of_colored_noise_are_generalised_least_squares():
    """A bias check on AR(1) 0.9 noise alone: the independent-noise t-test would flag
    (|t| ~ 4 typical at 120 stations); the whitened one stays calibrated; a real
    offset of the same noise is still seen."""
    from freeflight._diagnose import checks

    flags, seen = 0, 0
    for seed in range(40):
        e = 0.5 * ar1_series(np.random.default_rng(100 + seed), 120, 0.9)
        flags += checks._bias(e, "f alpha")[2] < 0.01
        seen += checks._bias(e + 1.0, "f alpha")[2] < 0.01
    assert flags <= 3 and seen >= 30, (flags, seen)


# -- the term library: causes outside the registry found as terms ---------------------------------


def _softening_tricyclic(seed, cubic=5e-6):
    """Eq. 9 with a softening cubic static moment, A2 -> A2 - cubic (alpha^2 + beta^2)
    (SciPy, written here from the equation), 120 stations over 400 ft, 0.1 deg."""
    from problems import TRICYCLIC, TRICYCLIC_IX_IY

    p, a1, a2, a3, a4 = (TRICYCLIC[k] for k in ("p", "A1", "A2", "A3", "A4"))
    k = TRICYCLIC_IX_IY

    def rhs(x, y):
        a, da, b, db = y
        s, c = np.sin(p * x), np.cos(p * x)
        static = a2 - cubic * (a * a + b * b)
        return [da, -(a1 * da + static * a - a3 * s + a4 * c) - k * p * db,
                db, -(a1 * db + static * b + a3 * c + a4 * s) + k * p * da]

    x = np.linspace(0.0, 400.0, 120)
    y = ref._integrate(rhs, [12.0, 0.1, -8.0, 0.2], x, 1e-12, 1e-12)
    rng = np.random.default_rng(seed)
    return ff.Flight("tri", x, {"alpha": y[:, 0] + rng.normal(0, 0.1, x.size),
                                "beta": y[:, 2] + rng.normal(0, 0.1, x.size), "Ix_Iy": np.full(x.size, k)})


@pytest.mark.parametrize("seed", range(2))
def test_a_softening_cubic_in_a_tricyclic_flight_is_found_as_a_library_term(seed):
    """The linear tricyclic model has no cubic term; the independent-noise registry
    named a density change (5.7% along the path) with nothing left over. The score
    test screens the term library and "a'' ~ a A^2" wins the round against the
    density gradient (both named), with the truth's coefficient."""
    diagnosis = _diagnose(_softening_tricyclic(seed), "tricyclic")
    top = diagnosis.findings[0]
    assert top.effect == "term" and top.label.startswith("a'' ~ a A^2"), diagnosis.summary()
    value, stderr = top.parameters[next(iter(top.parameters))].values()
    assert abs(value - 5e-6) < 4 * stderr, (value, stderr)
    assert "weakens" in top.cause and "library term" in top.cause
    tried = {f.label for f in diagnosis.candidates[0]}
    assert "rho_gradient" in tried  # the registry's rival, judged in the same round


def test_a_user_term_joins_the_library():
    """A term a user adds (a moment growing like x^2 on alpha) is screened and found
    where it was hidden; the built-in library alone gives no such term."""
    import reference_equations as reference

    def rhs(x, y):
        a, da = y
        c = GEMINI
        return [da, -(c["C1"] + c["C2"] * a * a) * da - (c["C3"] + c["C4"] * a * a) * a + 4e-7 * x * x]

    flights = []
    rng = np.random.default_rng(3)
    for name, (a0, da0) in GEMINI_FLIGHTS.items():
        y = reference._integrate(rhs, [a0, da0], STATIONS, 1e-12, 1e-12)
        flights.append(ff.Flight(name, STATIONS, {"alpha": y[:, 0] + rng.normal(0.0, 0.2, STATIONS.size)}))
    term = ff.Term("alpha'' ~ x^2", {"dalpha": lambda x, s: x * x}, "a moment growing with the square of the distance")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", ff.Flights(flights), terms=[term])
    labels = [f.label for f in diagnosis.findings]
    assert "alpha'' ~ x^2" in labels, diagnosis.summary()
    found = diagnosis.findings[labels.index("alpha'' ~ x^2")]
    value, stderr = found.parameters[next(iter(found.parameters))].values()
    assert abs(value - 4e-7) < 4 * stderr and "square of the distance" in found.cause


@pytest.mark.parametrize("seed", range(3))
def test_a_periodic_static_moment_is_named_as_such_or_as_its_cubic_with_the_rival(seed):
    """A static moment C3 sin(2 alpha) / 2 (in deg, the linear model's slope at 0;
    SciPy data), fitted with C2 = C4 = 0: found as the library's sin(2 alpha) term, or
    as the registry's cubic C4 with the sin term named as its rival (measured: the
    term in 2 of 3 seeds, C4 with the rival in 1); nothing left unexplained."""
    import reference_equations as reference

    def rhs(x, y):
        a, da = y
        return [da, -GEMINI["C1"] * da - GEMINI["C3"] * np.degrees(np.sin(2 * np.radians(a))) / 2]

    rng = np.random.default_rng(seed)
    flights = ff.Flights([ff.Flight(n, STATIONS, {"alpha": reference._integrate(rhs, [a0, da0], STATIONS, 1e-12, 1e-12)
                                                  [:, 0] + rng.normal(0.0, NOISE, STATIONS.size)})
                          for n, (a0, da0) in GEMINI_FLIGHTS.items()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", flights, fix={"C2": 0.0, "C4": 0.0})
    top = diagnosis.findings[0]
    term = "alpha'' ~ sin(2 alpha)"
    assert top.label == term or (top.label == "C4" and term in top.rivals), diagnosis.summary()
    if top.label == term and "C4" in top.rivals:  # the term's physical reading is the registry's
        assert "read physically, as the registered C4" in top.cause, top.cause
    assert not diagnosis.remaining, diagnosis.remaining
