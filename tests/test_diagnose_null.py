"""Diagnosis of correctly specified models: no false findings, calibrated tests.

The problem: three Gemini-like flights (run575, run582, run585; 20 stations over 200
ft, 0.5 deg of noise) fitted with `pitch-cubic`, the model that generated them. Every
round tries 8 candidates (C1 and C3 of each flight, a bias of alpha, a density
gradient), so the Bonferroni bound is alpha / 8 per candidate. All seeds share one
problem shape, so one compiled, batched solve serves the whole file.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import freeflight as ff
from problems import GEMINI, gemini_flights

SEEDS = range(40)
NOISE = 0.5
STATIONS = 20


def three_flights(seed, overrides=None):
    flights = gemini_flights(seed=seed, noise=NOISE, stations=STATIONS, overrides=overrides)
    return ff.Flights([flights["run575"], flights["run582"], flights["run585"]])


@pytest.fixture(scope="module")
def null_diagnoses():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return [ff.diagnose("pitch-cubic", three_flights(seed)) for seed in SEEDS]


def test_at_most_five_percent_false_findings(null_diagnoses):
    false = [seed for seed, d in zip(SEEDS, null_diagnoses) if d.findings]
    assert len(false) <= 0.05 * len(SEEDS), [(s, [f.label for f in null_diagnoses[s].findings]) for s in false]
    for d in null_diagnoses:
        assert d.base.converged
        assert d.final is d.base if not d.findings else True
        # and library terms where flagged, a station's offset where the station check points at one
        assert len([f for f in d.candidates[0] if f.effect not in ("term", "station-offset")]) == 8


def test_candidate_p_values_are_calibrated(null_diagnoses):
    """Under the null the F-test p-values are uniform: about 5% below 0.05 (320
    candidates, correlated within a seed; the range allows for that)."""
    p_values = np.array([f.p_value for d in null_diagnoses for f in d.candidates[0] if f.effect != "term"])
    assert np.all((p_values >= 0) & (p_values <= 1))
    assert 0.01 <= np.mean(p_values < 0.05) <= 0.10


def test_residual_checks_rarely_flag_a_correct_model(null_diagnoses):
    """Checks are flagged at a 1% family-wise level; residuals of a fit are slightly
    dependent (the fit removes 10 directions), so allow up to 10% of the seeds."""
    flagged = [seed for seed, d in zip(SEEDS, null_diagnoses) if d.flagged]
    assert len(flagged) <= 0.10 * len(SEEDS), [c.text for s in flagged for c in null_diagnoses[s].flagged]
    names = {c.name for c in null_diagnoses[0].checks}
    assert names == {"sd", "bias", "runs", "ljung-box", "phase-drift", "period-drift", "amplitude", "outlier",
                     "station"}


def test_holdout_is_measured_and_json_is_clean(null_diagnoses):
    import json

    diagnosis = null_diagnoses[0]
    gains = [f.holdout_gain for f in diagnosis.candidates[0]]
    assert all(g is not None for g in gains)
    data = json.loads(diagnosis.to_json())
    assert data["findings"] == [] and data["final"]["sd"] == pytest.approx(diagnosis.base.sd)
    assert "Bonferroni" in data["rule"]
    assert "No extension passed the rule" in diagnosis.summary()


def test_data_too_short_for_holdout_falls_back_to_the_in_sample_rule():
    """Every other station missing (10 measured per flight, under the 15 that held-out
    validation needs; same shapes as above): a strong hidden effect (run582's C3 10%
    smaller) is still found, by the in-sample rule, and both the finding and the
    diagnosis say so."""
    flights = three_flights(7, overrides={"run582": {"C3": 0.9 * GEMINI["C3"]}})
    sparse = ff.Flights([f.with_columns(alpha=np.where(np.arange(f.n_stations) % 2 == 0, f.columns["alpha"], np.nan))
                         for f in flights])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", sparse)
    assert any("too short for held-out validation" in n for n in diagnosis.notes)
    top = diagnosis.findings[0]
    assert (top.effect, top.target) == ("flight-specific", "run582")
    assert top.holdout_gain is None and any("in-sample" in n for n in top.notes)


def test_no_extensions_means_no_candidates():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", three_flights(0), extensions=[])
    assert diagnosis.findings == () and diagnosis.candidates == () and diagnosis.final is diagnosis.base
    with pytest.raises(ValueError):
        ff.diagnose("pitch-cubic", three_flights(0), alpha=1.5)


def test_an_unconverged_base_fit_accepts_nothing_and_says_so(monkeypatch):
    """A base fit that does not converge (forced here: the fit of the given model
    reports the iteration budget spent) is no ground for extensions: no candidate is
    tried, the final fit is the base, and the notes say why."""
    import dataclasses

    from freeflight._diagnose import search

    fit = search.fit

    def budget_spent(*args, **options):
        return dataclasses.replace(fit(*args, **options), converged=False, status="max-iterations")

    monkeypatch.setattr(search, "fit", budget_spent)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", three_flights(0, overrides={"run582": {"C3": 0.8 * GEMINI["C3"]}}))
    assert not diagnosis.base.converged and diagnosis.final is diagnosis.base
    assert diagnosis.findings == () and diagnosis.candidates == ()
    assert any("did not converge" in n for n in diagnosis.notes)


def test_the_base_fit_of_a_diagnosis_is_the_fit():
    """`diagnose(...).base` is `fit(...)`: the same start, solvers and policy, hence the
    same iterations and values."""
    flights = three_flights(3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        diagnosis = ff.diagnose("pitch-cubic", flights, max_rounds=1)
        fitted = ff.fit("pitch-cubic", flights)
    base = diagnosis.base
    assert base.iterations == fitted.iterations and base.sd_history == fitted.sd_history
    for name, parameter in fitted.parameters.items():
        if not parameter.fixed:
            assert abs(base.parameters[name].value - parameter.value) <= 1e-6 * parameter.stderr
