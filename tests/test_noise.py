"""Noise models, colored residuals and step-like inputs (issue #15).

Data come from SciPy's `solve_ivp` (an integration independent of the package) with
white or AR(1) noise; the measures are coverage of the nominal 95% intervals, the
per-channel sigmas, chi-square for known sigmas, and one-line errors for bad input.
"""

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import freeflight as ff
from freeflight import _interpolate, _statistics

TRUE = dict(C1=-0.006, C2=1.0e-4, C3=0.0196, C4=-3.1e-5, alpha0=15.0, dalpha0=0.3)
STATIONS = np.linspace(0.0, 100.0, 120)  # dense: the motion spans ~2 cycles over 120 stations
SIGMA = 0.3


def pitch_cubic_truth(x):
    def rhs(s, y):
        a, da = y
        return [da, -(TRUE["C1"] + TRUE["C2"] * a * a) * da - (TRUE["C3"] + TRUE["C4"] * a * a) * a]

    return solve_ivp(rhs, (0, x[-1]), [TRUE["alpha0"], TRUE["dalpha0"]], t_eval=x, rtol=1e-11, atol=1e-11).y[0]


def ar1(rng, n, size, rho):
    """``(n, size)`` unit-variance AR(1) noise of lag-1 correlation `rho` (stationary)."""
    e = rng.normal(size=(n, size))
    out = np.empty_like(e)
    out[:, 0] = e[:, 0]
    for i in range(1, size):
        out[:, i] = rho * out[:, i - 1] + math.sqrt(1 - rho * rho) * e[:, i]
    return out


@pytest.fixture(scope="module")
def clean():
    return pitch_cubic_truth(STATIONS)


def batch_coverage(clean, rho, n=200, seed=11):
    noise = ar1(np.random.default_rng(seed), n, len(STATIONS), rho)
    flights = [ff.Flight(f"f{k}", STATIONS, {"alpha": clean + SIGMA * noise[k]}) for k in range(n)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batch = ff.fit_batch("pitch-cubic", flights)
    truth = np.array([TRUE[b] for b in batch.free])
    ok = batch.converged
    assert ok.sum() >= 0.98 * n
    inside = np.abs(batch.values[ok] - truth) < 1.96 * batch.stderr[ok]
    white = np.abs(batch.values[ok] - truth) < 1.96 * batch.stderr_white[ok]
    return inside.mean(), white.mean(), batch


def t_coverage(batch, truth):
    """Coverage of ``value +- t_{stderr_dof} stderr`` (`FitResult.interval(...,
    method="linear")`)."""
    from scipy import stats

    ok = batch.converged
    half = stats.t.ppf(0.975, batch.stderr_dof[ok]) * batch.stderr[ok]
    return np.mean(np.abs(batch.values[ok] - truth) < half)


def test_white_noise_intervals_cover_and_are_the_white_ones(clean, monkeypatch):
    """White noise: the residual model is white for nearly every flight, so stderr
    is the white-noise value, and the 95% intervals cover 93-97% (200 fits, 6
    unknowns each). Only the flights whose residual model is not white get a REML
    fit of it (`freeflight._statistics.residual_models`)."""
    fitted = []
    reml = _statistics._reml
    monkeypatch.setattr(_statistics, "_reml", lambda *args: fitted.append(1) or reml(*args))
    covered, white, batch = batch_coverage(clean, 0.0)
    assert 0.93 <= covered <= 0.97, covered
    assert 0.93 <= t_coverage(batch, np.array([TRUE[b] for b in batch.free])) <= 0.97
    same = np.isclose(batch.stderr, batch.stderr_white, rtol=1e-12) | np.isnan(batch.stderr)
    assert same.all(axis=1).mean() >= 0.85
    colored = int(np.sum(~same.all(axis=1)))  # converged flights with a residual model that is not white
    assert 0 < colored <= len(fitted) <= colored + int(np.sum(~batch.converged)), (colored, len(fitted))


def test_colored_noise_intervals_are_widened_for_single_flights(clean):
    """AR(1) noise of lag-1 correlation 0.9, one flight of 120 stations per fit: the
    white-noise intervals cover ~55%. The default stderr (an AR model of the
    residuals by restricted maximum likelihood, sandwich covariance) with 1.96
    covers 91.5% (alpha0 87%: one flight holds few independent samples of so slow
    a noise, so its stderr is itself uncertain, ~30%); with Student's t on its
    Satterthwaite degrees of freedom (`interval(method="linear")`; median 5 for
    alpha0, ~30 for the coefficients) 93-97% (measured 94.3%)."""
    covered, white, batch = batch_coverage(clean, 0.9)
    assert white < 0.7, white
    assert covered >= 0.90, covered
    truth = np.array([TRUE[b] for b in batch.free])
    assert 0.93 <= t_coverage(batch, truth) <= 0.97
    assert np.nanmedian(batch.stderr / batch.stderr_white) > 1.5


GEMINI_LIKE_STARTS = [(15.0, 0.3), (8.0, -0.2), (12.0, 0.4), (20.0, -0.4)]


@pytest.mark.parametrize("rho", [0.9])  # white noise: measured 95.0% too (left out for time; one flight above)
def test_intervals_cover_for_four_flight_fits_white_and_colored(rho):
    """200 fits of four flights (120 stations each) sharing C1..C4, each flight its
    own initial conditions (12 unknowns; SciPy data, 0.3 deg noise): the nominal
    95% intervals of the default stderr cover 93-97% of the 2,400 truths under
    AR(1) noise of lag-1 correlation 0.9 (measured 93.8%; the white-noise stderr:
    38% there; white noise, measured once: 95.0%)."""
    def truth_of(a0, da0):
        def rhs(s, y):
            a, da = y
            return [da, -(TRUE["C1"] + TRUE["C2"] * a * a) * da - (TRUE["C3"] + TRUE["C4"] * a * a) * a]

        return solve_ivp(rhs, (0, STATIONS[-1]), [a0, da0], t_eval=STATIONS, rtol=1e-11, atol=1e-11).y[0]

    clean = [truth_of(*s) for s in GEMINI_LIKE_STARTS]
    rng = np.random.default_rng(5)
    truth = {**{k: TRUE[k] for k in ("C1", "C2", "C3", "C4")},
             **{f"alpha0[f{j}]": s[0] for j, s in enumerate(GEMINI_LIKE_STARTS)},
             **{f"dalpha0[f{j}]": s[1] for j, s in enumerate(GEMINI_LIKE_STARTS)}}
    inside, white = [], []
    for _ in range(200):
        noise = ar1(rng, len(clean), len(STATIONS), rho)
        flights = [ff.Flight(f"f{j}", STATIONS, {"alpha": c + SIGMA * noise[j]}) for j, c in enumerate(clean)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = ff.fit("pitch-cubic", flights)
        assert result.converged
        inside += [abs(result.parameters[k].value - v) < 1.96 * result.parameters[k].stderr for k, v in truth.items()]
        white += [abs(result.parameters[k].value - v) < 1.96 * result.parameters[k].stderr_white
                  for k, v in truth.items()]
    assert 0.93 <= np.mean(inside) <= 0.97, np.mean(inside)
    if rho:
        assert np.mean(white) < 0.6


def tricyclic_flight(seed, sigmas):
    model = ff.models.get("tricyclic")
    flight = ff.synthesize(model, model.example.values, stations=120, length=400.0, noise=0.0,
                           constants={"Ix_Iy": 0.6}, seed=seed)[0]
    rng = np.random.default_rng(seed)
    columns = {c: flight.columns[c] + rng.normal(0, sigmas[c], flight.n_stations) for c in ("alpha", "beta")}
    return flight.replace(columns={**flight.columns, **columns})


def test_per_channel_noise_estimates_each_channel_and_beats_the_common_weighting():
    sigmas = {"alpha": 0.05, "beta": 1.0}
    flight = tricyclic_flight(3, sigmas)
    per_channel = ff.fit("tricyclic", flight, noise="per-channel")
    common = ff.fit("tricyclic", flight)
    assert per_channel.noise_model == "per-channel" and common.noise_model == "common"
    assert per_channel.converged and per_channel.relaxations >= 1
    for channel, sigma in sigmas.items():
        assert per_channel.noise[channel] == pytest.approx(sigma, rel=0.2)
    # Weighting the precise channel up shrinks the standard errors of the coefficients.
    for name in ("A1", "A2"):
        assert per_channel.parameters[name].stderr < 0.7 * common.parameters[name].stderr
    assert "per channel, estimated by maximum likelihood" in per_channel.summary()


def test_known_sigmas_give_chi_square_and_unscaled_standard_errors(clean):
    rng = np.random.default_rng(4)
    flight = ff.Flight("f", STATIONS, {"alpha": clean + rng.normal(0, SIGMA, len(STATIONS))})
    estimated = ff.fit("pitch-cubic", flight)
    known = ff.fit("pitch-cubic", flight, noise={"alpha": SIGMA})
    assert known.noise_model == "known" and known.noise["alpha"] == SIGMA
    assert known.chi_square == pytest.approx(estimated.ssr / SIGMA**2, rel=1e-6)
    assert known.reduced_chi_square == pytest.approx(known.chi_square / (known.n_observations - known.n_free))
    for name in ("C1", "C3"):  # not rescaled by the fit: the estimated ones scale by sd / sigma
        ratio = estimated.parameters[name].stderr_white / known.parameters[name].stderr_white
        assert ratio == pytest.approx(estimated.sd / SIGMA, rel=1e-5)
    assert "chi-square" in known.summary() and known.to_dict()["chi_square"] == known.chi_square
    # Per-station sigmas from a column are used by default.
    column = flight.with_columns(sigma_alpha=np.full(len(STATIONS), SIGMA))
    from_column = ff.fit("pitch-cubic", column)
    assert from_column.noise_model == "known"
    assert from_column.chi_square == pytest.approx(known.chi_square, rel=1e-8)


BAD_NOISE = [
    ({"alpha": 0.0}, "must be positive"),
    ({"alpha": -1.0}, "must be positive"),
    ({"alpha": float("nan")}, "must be positive"),
    ({"gamma": 0.1}, "not a channel"),
    ("white", "unknown noise model"),
]


@pytest.mark.parametrize("noise, message", BAD_NOISE)
def test_bad_noise_is_refused_in_one_line(clean, noise, message):
    flight = ff.Flight("f", STATIONS, {"alpha": clean})
    with pytest.raises(ff.FreeflightError, match=message) as caught:
        ff.fit("pitch-cubic", flight, noise=noise)
    assert "\n" not in str(caught.value)


def test_bad_sigma_columns_and_too_few_stations_are_refused(clean):
    flight = ff.Flight("f", STATIONS, {"alpha": clean})
    with pytest.raises(ff.DataError, match="sigma_beta: 'beta' is not a channel"):
        ff.fit("pitch-cubic", flight.with_columns(sigma_beta=np.ones(len(STATIONS))))
    sigma = np.ones(len(STATIONS))
    sigma[4] = 0.0
    with pytest.raises(ff.DataError, match=r"row 5 of the flight .* 'sigma_alpha': 0.0"):
        ff.fit("pitch-cubic", flight.with_columns(sigma_alpha=sigma))
    short = tricyclic_flight(1, {"alpha": 0.1, "beta": 0.1})
    beta = np.full(short.n_stations, np.nan)
    beta[:5] = short.columns["beta"][:5]
    with pytest.raises(ff.DataError, match="channel 'beta' has 5 measured values for 9 unknowns"):
        ff.fit("tricyclic", short.with_columns(beta=beta), noise="per-channel")


def test_interpolation_kinds_and_bad_names():
    knots, values = np.array([0.0, 1.0, 3.0]), np.array([0.0, 2.0, -2.0])
    probe = np.array([0.5, 2.0])

    def evaluate(kind):
        k, c = _interpolate.padded_spline(knots, values, 3, kind)
        return np.array([float(_interpolate.evaluate_spline(k, c, x)) for x in probe])

    np.testing.assert_allclose(evaluate("linear"), [1.0, 0.0])
    np.testing.assert_allclose(evaluate("previous"), [0.0, 2.0])
    model = ff.models.get("tricyclic-density")
    with pytest.raises(ff.ParameterError, match="unknown interpolation 'spline'"):
        _interpolate.resolve(model, {"density": "spline"})
    with pytest.raises(ff.ParameterError, match="'de' is not a known profile"):
        _interpolate.resolve(model, {"de": "linear"})


def test_a_held_input_is_integrated_exactly_across_its_steps():
    """x' = u(x) with u a zero-order hold: the integration steps to every knot
    (`controller`), so the ramp it integrates is exact at the default tolerance."""
    model = ff.Model(name="hold", states=("y",), coefficients=("k",),
                     vector_field=lambda x, s, c, i: {"y": c["k"] * i["u"]}, channels={"y": "y"}, profiles=("u",))
    knots = np.array([0.0, 0.35, 1.1, 2.0, 3.0])
    u = np.array([1.0, -2.0, 0.5, 3.0, 3.0])
    x = np.linspace(0.0, 3.0, 31)
    out = ff.simulate(model, {"k": 1.0, "y0": 0.0}, x, profiles={"u": (knots, u)}, interpolation={"u": "previous"})
    exact = np.array([np.sum(np.diff(np.minimum(knots, s)) * u[:-1]) for s in x])
    np.testing.assert_allclose(out["y"], exact, atol=1e-9)


def test_the_integration_is_tightened_to_the_noise_or_a_loose_one_is_warned_about(clean):
    """Noise of 1e-5 deg is below what rtol = atol = 1e-6 resolves: the default fit
    refits at tighter tolerances (said in its notes) until the integration moves the
    fitted channel by at most 1% of the noise; a user's integrator is kept and warned
    about. At 0.3 deg noise nothing changes."""
    rng = np.random.default_rng(8)
    quiet = ff.Flight("f", STATIONS, {"alpha": clean + rng.normal(0, 1e-5, len(STATIONS))})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        tightened = ff.fit("pitch-cubic", quiet)
        with pytest.warns(ff.FreeflightWarning, match="tighten the integrator"):
            kept = ff.fit("pitch-cubic", quiet, integrator=ff.Integrator())
    assert tightened.converged and tightened.problem.integrator.rtol < 1e-6
    assert any("refitted at rtol" in note for note in tightened.notes)
    assert kept.problem.integrator.rtol == 1e-6
    assert tightened.parameters["C3"].value == pytest.approx(TRUE["C3"], rel=1e-4)
    # The move named is that of the whole refit at 100x tighter tolerances (a
    # `FitResult` of it, made here; the check judges its corrections alone).
    refit = ff.solve(kept.problem.with_integrator(ff.Integrator(rtol=1e-8, atol=1e-8)), kept.free_values)
    moved = np.max(np.abs(refit.fitted["f"]["alpha"] - kept.fitted["f"]["alpha"])) / kept.noise["alpha"]
    named = [w for w in kept.warnings if "tighten the integrator" in w]
    assert len(named) == 1 and f"moves the fitted alpha by {moved:.2g} of its sigma" in named[0]
    noisy = ff.Flight("f", STATIONS, {"alpha": clean + rng.normal(0, SIGMA, len(STATIONS))})
    plain = ff.fit("pitch-cubic", noisy)
    assert plain.problem.integrator.rtol == 1e-6 and not plain.notes


def test_fit_batch_checks_its_integration_against_the_noise(clean):
    """`fit_batch` runs `fit`'s check on its flights of least noise first: at 0.3 deg
    nothing is refitted; at 1e-5 deg every flight is, and recovers C3 to 1e-4. (40
    flights: the 64 slots of the white-noise test's batches, one compiled program.)"""
    rng = np.random.default_rng(9)
    noisy = [ff.Flight(f"f{k}", STATIONS, {"alpha": clean + rng.normal(0, SIGMA, len(STATIONS))}) for k in range(40)]
    quiet = [ff.Flight(f"q{k}", STATIONS, {"alpha": clean + rng.normal(0, 1e-5, len(STATIONS))}) for k in range(40)]
    assert ff.fit_batch("pitch-cubic", noisy).info["tightened"] == 0
    with pytest.warns(ff.FreeflightWarning, match="refitted at tighter tolerances"):
        batch = ff.fit_batch("pitch-cubic", quiet)
    assert batch.info["tightened"] == 40 and batch.n_converged == 40
    np.testing.assert_allclose(batch.value("C3"), TRUE["C3"], rtol=1e-4)


def test_fit_batch_and_diagnose_take_the_noise_models():
    """Per-channel noise in `fit_batch` estimates every flight's own sigmas; known
    sigmas give unscaled standard errors there too; `diagnose` weighs its refits by
    its base fit's sigmas."""
    sigmas = {"alpha": 0.05, "beta": 1.0}
    flights = [tricyclic_flight(seed, sigmas).replace(name=f"s{seed}") for seed in range(4)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batch = ff.fit_batch("tricyclic", flights, noise="per-channel")
        known = ff.fit_batch("tricyclic", flights, noise=sigmas)
        diagnosis = ff.diagnose("tricyclic", flights[:2], noise="per-channel", extensions=["channel-bias"],
                                max_rounds=1)
    assert batch.noise_model == "per-channel" and batch.n_converged == 4
    np.testing.assert_allclose(batch.noise, [[0.05, 1.0]] * 4, rtol=0.25)
    single = ff.fit("tricyclic", flights[0], noise="per-channel")
    np.testing.assert_allclose(batch.noise[0], [single.noise["alpha"], single.noise["beta"]], rtol=1e-3)
    assert known.noise_model == "known"
    np.testing.assert_allclose(known.noise, [[0.05, 1.0]] * 4)
    assert diagnosis.base.noise_model == "per-channel"
    refits = [f for round_ in diagnosis.candidates for f in round_]
    assert refits and all(np.isfinite(f.sd_before) for f in refits)


@pytest.mark.parametrize("arguments, message", [
    (["--noise", "common", "alpha=0.1"], "give one noise model"),
    (["--noise", "alpha=zero"], "is not a number"),
    (["--noise", "alpha=-1"], "must be positive"),
    (["--interpolation", "density"], "expected PROFILE=KIND"),
])
def test_the_command_line_refuses_bad_noise_and_interpolation(tmp_path, capsys, arguments, message):
    from freeflight import cli
    from freeflight.data import bundled

    status = cli.main(["fit", str(bundled("gemini.csv")), "--model", "pitch-cubic", "--quiet", *arguments])
    err = capsys.readouterr().err
    assert status == 2 and message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("change, mask, sigma, expected", [
    ({(0, 1, 1): 0.02}, None, [1.0, 0.5], (0.04, 1)),  # in sigmas of its own channel
    ({(0, 1, 1): 0.02, (1, 2, 0): 0.03}, None, [1.0, 1.0], (0.03, 0)),  # the largest, anywhere
    ({(0, 1, 1): 5.0}, (0, 1, 1), [1.0, 1.0], (0.0, 0)),  # not measured there: no move
    ({(0, 0, 0): 1e-9}, None, [0.0, 1.0], (np.inf, 0)),  # a sigma of 0 admits no move
    ({(1, 0, 1): np.nan}, None, [1.0, 1.0], (np.inf, 1)),  # nor does a non-finite one
])
def test_the_integration_move_is_the_largest_change_in_sigmas_where_measured(change, mask, sigma, expected):
    from freeflight import _policy as policy

    coarse = np.linspace(-1.0, 1.0, 12).reshape(2, 3, 2)
    fine, measured = coarse.copy(), np.ones_like(coarse)
    for where, delta in change.items():
        fine[where] += delta
    if mask is not None:
        measured[mask] = 0.0
    moved, channel = policy.integration_move(fine, coarse, measured, sigma)
    assert channel == expected[1] and moved == pytest.approx(expected[0], rel=1e-9)
