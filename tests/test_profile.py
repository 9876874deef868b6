"""Profile-likelihood intervals (`freeflight._profile`; issue #15, item 3).

- On the bundled Gemini-like data the model is nearly linear in C3 and C4: their
  profile intervals agree with the linear ones, and every refit converges.
- Coverage: the 95% profile intervals of the strongly correlated C1/C2 (one flight
  of 120 stations; correlation about -0.998) cover the truth in 93-97% of data sets
  simulated independently (SciPy's `solve_ivp`, not freeflight's integrator). 200
  data sets at 11 grid points by default (their intervals lie within 1e-4 of their
  width of the 21-point ones): ~28 s on two idle cores, of which the 200 fits ~9 s,
  the 400 profiles (4400 refits in one batched call) ~8.5 s, compiling the fit and
  the refits ~11 s. ``FREEFLIGHT_LONG_TESTS=1`` runs 500 data sets at the default
  21 points (~55 s; measured coverage 95.0% for C1, 94.8% for C2).
- Bad names: one-line `ParameterError`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import freeflight as ff
from freeflight import _corrections, _profile
from freeflight._problem import Problem
from freeflight.data import bundled

LONG = os.environ.get("FREEFLIGHT_LONG_TESTS") == "1"
#: The coverage case: Gemini-like coefficients, one flight over 0..100 ft.
TRUE = {"C1": -0.006, "C2": 1.0e-4, "C3": 0.0196, "C4": -3.1e-5}
ALPHA0, DALPHA0, NOISE = 15.0, 0.3, 0.3
STATIONS = np.linspace(0.0, 100.0, 120)


def quiet_fit(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)  # C1/C2 are poorly determined, on purpose
        return ff.fit(*args, **kwargs)


@pytest.fixture(scope="module")
def gemini_flights():
    return ff.read_flights(bundled("gemini.csv"))


@pytest.fixture(scope="module")
def gemini(gemini_flights):
    result = quiet_fit("pitch-cubic", gemini_flights)
    assert result.converged
    return result


@pytest.fixture(scope="module")
def gemini_profiles(gemini):
    return dict(zip(("C3", "C4"), _profile.profiles([(gemini, "C3"), (gemini, "C4")])))


# -- 1. Gemini: nearly linear --------------------------------------------------------------


@pytest.mark.parametrize("name", ["C3", "C4"])
def test_profile_agrees_with_linear_interval_where_the_model_is_nearly_linear(gemini, gemini_profiles, name):
    profile = gemini_profiles[name]
    assert profile.converged.all() and not profile.errors
    assert len(profile.values) == 21  # |tau| passed the 99% level within 4 standard errors: no extension
    assert profile.estimate == gemini.parameters[name].value and profile.stderr == gemini.parameters[name].stderr
    centre = int(np.argmin(np.abs(profile.values - profile.estimate)))
    assert profile.values[centre] == pytest.approx(profile.estimate, rel=1e-12)
    assert abs(profile.tau[centre]) < 0.05  # the profile passes through 0 at the estimate
    assert profile.ssr[centre] == pytest.approx(gemini.ssr, rel=1e-6)
    assert np.all(np.diff(profile.tau) > 0)
    assert np.all(profile.ssr >= gemini.ssr * (1 - 1e-9))
    assert profile.s2 == pytest.approx(gemini.sd**2) and profile.scale == 1.0  # estimated, white noise
    low, high = profile.interval(0.95)
    lin_low, lin_high = profile.linear_interval(0.95)
    width = lin_high - lin_low
    assert lin_low == pytest.approx(profile.estimate - profile.critical(0.95) * profile.stderr)
    assert low < profile.estimate < high
    assert abs(low - lin_low) < 0.1 * width and abs(high - lin_high) < 0.1 * width
    assert abs((high - low) - width) < 0.1 * width
    assert _profile.interval(gemini, name, profile=profile) == (low, high)
    # The trace: the profiled unknown is the grid; the others moved with it.
    column = profile.free.index(name)
    np.testing.assert_allclose(profile.trace[:, column], profile.values)
    assert np.ptp(profile.trace[:, profile.free.index("C1")]) > 0


def test_interval_computes_the_profile_and_checks_the_one_given(gemini, gemini_profiles):
    assert _profile.interval(gemini, "C3", 0.9, profile=gemini_profiles["C3"]) == gemini_profiles["C3"].interval(0.9)
    with pytest.raises(ff.ParameterError, match="'C4'"):
        _profile.interval(gemini, "C4", profile=gemini_profiles["C3"])
    low, high = _profile.interval(gemini, "alpha0[run575]", 0.95)
    parameter = gemini.parameters["alpha0[run575]"]
    assert low < parameter.value < high and high - low == pytest.approx(4 * parameter.stderr, rel=0.2)


def test_summary_and_plot(gemini_profiles):
    profile = gemini_profiles["C4"]
    text = profile.summary((0.9, 0.95))
    assert "`C4`" in text and "90% interval" in text and "95% interval" in text and "1/(L^2 deg^2)" in text
    assert str(profile) == profile.summary()
    ax = profile.plot()
    assert ax.get_xlabel() == "C4 (1/(L^2 deg^2))"
    assert len(ax.lines) >= 2 + 2 + 2  # profile, linear, ±t, the interval's ends


def test_grid_is_extended_at_most_twice_and_open_ends_are_infinite(gemini):
    profile = _profile.profile(gemini, "C3", points=5, span=0.3)  # reaches |tau| ~0.3, then 0.6, 1.2
    assert len(profile.values) == 5 + 2 * 2 * 2 and profile.converged.all()
    assert np.max(np.abs(profile.values - profile.estimate)) == pytest.approx(1.2 * profile.stderr)
    assert profile.interval(0.95) == (-math.inf, math.inf)
    assert sum("open below (-inf)" in n or "open above (+inf)" in n for n in profile.notes) == 2
    low, high = profile.interval(0.5)  # t = 0.68: inside the grid
    lin_low, lin_high = profile.linear_interval(0.5)
    assert abs(low - lin_low) < 0.05 * (lin_high - lin_low) and abs(high - lin_high) < 0.05 * (lin_high - lin_low)
    assert "+inf" in profile.summary()


def test_known_sigmas_profile_in_chi_square_units(gemini_flights):
    known = quiet_fit("pitch-cubic", gemini_flights, noise={"alpha": 0.5})  # same shapes: no new compilation
    profile = _profile.profile(known, "C3")
    assert profile.s2 == 1.0 and profile.converged.all()
    low, high = profile.interval()
    lin_low, lin_high = profile.linear_interval()
    assert abs(low - lin_low) < 0.1 * (lin_high - lin_low) and abs(high - lin_high) < 0.1 * (lin_high - lin_low)


def test_the_refits_keep_every_other_choice_of_the_fit_and_its_weights(gemini_flights):
    model = ff.models.get("pitch-cubic")
    plain = Problem.build(model, gemini_flights)
    held = _profile._at(_profile._held_problem(plain, "C3"), "C3", 0.0201)
    built = Problem.build(model, gemini_flights, fix={"C3": 0.0201})
    assert held.layout.free == built.layout.free and dict(held.layout.fixed) == dict(built.layout.fixed)
    for slots in ("coefficient_slots", "initial_slots"):
        names = [[layout.names[i] for i in row] for layout in (held.layout, built.layout)
                 for row in getattr(layout, slots)]
        assert names[:4] == names[4:]
    np.testing.assert_array_equal(held.data.weight, plain.data.weight)
    assert not held.noise.relax
    # A flight with its own C3: fixing the shared C3 leaves run582's free (a base
    # name in `fix` would fix every flight's).
    own = Problem.build(model, gemini_flights, per_flight=["C3[run582]"])
    held = _profile._held_problem(own, "C3").layout
    assert "C3[run582]" in held.free and "C3" in held.fixed
    assert [held.names[row[model.coefficients.index("C3")]] for row in held.coefficient_slots] == \
        ["C3", "C3[run582]", "C3", "C3"]


# -- 3. bad input -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def only_c3(gemini_flights):
    """One flight with every unknown but C3 fixed."""
    return quiet_fit("pitch-cubic", gemini_flights["run575"],
                     fix={"C1": TRUE["C1"], "C2": TRUE["C2"], "C4": TRUE["C4"], "alpha0": 15.08, "dalpha0": 0.0})


@pytest.mark.parametrize("name, match", [("C4", "'C4': it is fixed"), ("C9", "'C9': not a free unknown"),
                                         ("alpha0[run582]", "not a free unknown"), (3, "3")])
def test_a_name_that_is_not_a_free_unknown_is_refused(only_c3, name, match):
    with pytest.raises(ff.ParameterError, match=match) as caught:
        _profile.profile(only_c3, name)
    assert "\n" not in str(caught.value)


def test_a_base_name_of_several_unknowns_is_refused(gemini):
    with pytest.raises(ff.ParameterError, match="'alpha0': it names 4 unknowns") as caught:
        _profile.profile(gemini, "alpha0")
    assert "\n" not in str(caught.value)
    with pytest.raises(ff.ParameterError, match="'C9'"):
        _profile.profiles([(gemini, "C3"), (gemini, "C9")])  # checked before any refit


@pytest.mark.parametrize("options", [{"points": 2}, {"points": 5.0}, {"span": 0}, {"span": math.inf}])
def test_unusable_grids_are_refused(gemini, options):
    with pytest.raises(ValueError, match="profile: (points|span)"):
        _profile.profile(gemini, "C3", **options)


def test_unusable_levels_are_refused(gemini_profiles):
    for level in (0, 1, 95, "0.95"):
        with pytest.raises(ValueError, match="level"):
            gemini_profiles["C3"].interval(level)


def test_the_only_free_unknown_is_profiled_by_evaluation(only_c3):
    assert only_c3.free == ("C3",)
    profile = _profile.profile(only_c3, "C3")
    # 21 points, extended where the 99% level lies beyond them (few degrees of freedom: colored residuals)
    assert profile.converged.all() and profile.trace.shape[1] == 1 and len(profile.values) >= 21
    p = only_c3.parameters["C3"]
    assert profile.scale == pytest.approx(p.stderr_white / p.stderr)
    low, high = profile.interval()
    lin_low, lin_high = profile.linear_interval()
    assert abs(low - lin_low) < 0.1 * (lin_high - lin_low) and abs(high - lin_high) < 0.1 * (lin_high - lin_low)


# -- 2. coverage --------------------------------------------------------------------------------


def simulated_flight(seed: int, clean: np.ndarray) -> ff.Flight:
    rng = np.random.default_rng(seed)
    return ff.Flight(f"seed{seed}", STATIONS, {"alpha": clean + rng.normal(0.0, NOISE, STATIONS.size)})


def reference_motion() -> np.ndarray:
    """alpha at `STATIONS` by SciPy (Eq. 2 written out here, not freeflight's)."""
    c1, c2, c3, c4 = TRUE["C1"], TRUE["C2"], TRUE["C3"], TRUE["C4"]

    def field(_, y):
        alpha, dalpha = y
        return [dalpha, -(c1 + c2 * alpha**2) * dalpha - (c3 + c4 * alpha**2) * alpha]

    solution = solve_ivp(field, (0.0, STATIONS[-1]), [ALPHA0, DALPHA0], t_eval=STATIONS, method="DOP853",
                         rtol=1e-11, atol=1e-11)
    assert solution.success
    return solution.y[0]


def test_profile_intervals_of_correlated_damping_coefficients_cover_the_truth(monkeypatch):
    seeds, points = (500, 21) if LONG else (200, 11)
    clean = reference_motion()
    fits = [quiet_fit("pitch-cubic", simulated_flight(seed, clean)) for seed in range(seeds)]
    assert all(f.converged for f in fits)
    assert np.mean([f.correlation[0, 1] for f in fits]) < -0.99  # C1, C2: strongly correlated

    calls = []
    run = _corrections.run
    monkeypatch.setattr(_corrections, "run", lambda *a, **k: calls.append(len(a[1])) or run(*a, **k))
    requests = [(f, name) for f in fits for name in ("C1", "C2")]
    profiles = _profile.profiles(requests, points=points)
    assert len(calls) <= 6  # one batched call per solver and round for all the profiles
    refits = sum(len(p.values) for p in profiles)
    assert sum(int(np.sum(~p.converged)) for p in profiles) <= 0.01 * refits

    covered = {"C1": [], "C2": []}
    linear = {"C1": [], "C2": []}
    for (fit, name), profile in zip(requests, profiles):
        low, high = profile.interval(0.95)
        lin_low, lin_high = profile.linear_interval(0.95)
        covered[name].append(low <= TRUE[name] <= high)
        linear[name].append(lin_low <= TRUE[name] <= lin_high)
        parameter = fit.parameters[name]
        assert profile.scale == pytest.approx(parameter.stderr_white / parameter.stderr)
    pooled = np.mean(covered["C1"] + covered["C2"])
    print(f"\n{seeds} data sets, {points} points, {refits} refits in {len(calls)} calls: 95% coverage profile "
          f"C1 {np.mean(covered['C1']):.3f} C2 {np.mean(covered['C2']):.3f} pooled {pooled:.3f}; linear "
          f"C1 {np.mean(linear['C1']):.3f} C2 {np.mean(linear['C2']):.3f}")
    assert 0.93 <= pooled <= 0.97


def test_profile_of_a_fit_that_did_not_converge_says_so(gemini):
    stalled = dataclasses.replace(gemini, converged=False, status="max-iterations")
    profile = _profile.profile(stalled, "C4", points=5)
    assert any("did not converge" in note for note in profile.notes)


def test_the_command_line_writes_profile_intervals_to_the_summary_json_and_report(tmp_path, capsys):
    """``freeflight fit --intervals profile``: the table in the summary, ``intervals``
    in the JSON (profile and linear ends), and ``profiles.png`` in the report."""
    import json

    from freeflight import cli
    from freeflight.data import bundled

    data = tmp_path / "gemini.csv"
    data.write_bytes(pathlib.Path(bundled("gemini.csv")).read_bytes())
    out, report = tmp_path / "fit.json", tmp_path / "report"
    status = cli.main(["fit", str(data), "--model", "pitch-cubic", "--intervals", "profile", "--json", str(out),
                       "--report", str(report), "--quiet"])
    assert status == 0
    assert "95% intervals (likelihood profile" in capsys.readouterr().out
    intervals = json.loads(out.read_text())["intervals"]
    assert set(intervals) == {"C1", "C2", "C3", "C4"}
    for entry in intervals.values():
        assert entry["low"] < entry["high"] and entry["failed"] == 0
        width = entry["linear_high"] - entry["linear_low"]
        assert abs(entry["low"] - entry["linear_low"]) < 0.2 * width
    assert (report / "profiles.png").is_file() and "profiles.png" in (report / "report.md").read_text()
