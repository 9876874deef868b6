"""Behaviour of fit(): user models, choices of unknowns, failures reported as failures."""

import warnings

import numpy as np
import pytest

import freeflight as ff
from problems import GEMINI, gemini_flights


def decay(x, state, coef, inputs):
    return {"a": -coef["k"] * state["a"], "b": coef["k"] * state["a"]}


DECAY = ff.Model(name="decay", states=("a", "b"), coefficients=("k",), vector_field=decay,
                 channels={"a": "a", "b": "b"})


def decay_flights(k=2e-3, noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    x = np.linspace(10, 1000, 30)
    a = 100 * np.exp(-k * x)
    return ff.Flights([ff.Flight("d1", x, {"a": a + rng.normal(0, noise, 30), "b": 100 - a + rng.normal(0, noise, 30)})])


def test_user_model_any_ode():
    result = ff.fit(DECAY, decay_flights(), fix={"a0": 100.0, "b0": 0.0}, guess={"k": 1e-3})
    assert result.converged
    assert result.parameters["k"].value == pytest.approx(2e-3, rel=1e-3)
    assert result.parameters["a0[d1]"].fixed


def test_guess_overrides_start_and_fit_started_at_its_answer_stays():
    flights = gemini_flights(seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        first = ff.fit("pitch-cubic", flights)
        again = ff.fit("pitch-cubic", flights, guess=first.values)
    assert again.sd_history[0] == pytest.approx(first.sd, rel=1e-9)
    for name in first.free:
        assert again.parameters[name].value == pytest.approx(first.parameters[name].value, rel=1e-6, abs=1e-12)


def test_fixed_and_per_flight_choices_are_honoured():
    flights = gemini_flights(seed=1, overrides={"run582": {"C3": GEMINI["C3"] * 0.94}})
    result = ff.fit("pitch-cubic", flights, per_flight=["C3[run582]"], fix={"C2": GEMINI["C2"], "C4": GEMINI["C4"]})
    assert result.parameters["C2"].fixed and result.parameters["C2"].value == GEMINI["C2"]
    assert result.parameters["C3[run582]"].value == pytest.approx(GEMINI["C3"] * 0.94, rel=0.02)
    assert result.parameters["C3"].value == pytest.approx(GEMINI["C3"], rel=0.02)
    assert result.values_of("run582")["C3"] == result.parameters["C3[run582]"].value


def test_non_convergence_returns_best_iterate_flagged():
    # A budget of 3, as test_cli's diagnose test gives its base fit of the same
    # shapes: the two share their compiled corrections (a budget is part of a program).
    result = ff.fit("pitch-cubic", gemini_flights(seed=0), max_iterations=3)
    assert not result.converged
    assert result.status == "max-iterations"
    assert all(np.isfinite(p.value) for p in result.parameters.values())
    assert result.sd <= result.sd_history[0]


def test_starting_values_that_do_not_integrate_raise_fit_error():
    with pytest.raises(ff.FitError, match="do not integrate"):
        ff.fit("pitch-cubic", gemini_flights(seed=0), guess={"C3": -50.0, "C4": 1.0}, restart=False)


# Guesses from which the corrections fail: one that does not integrate (run585 passes
# the separatrix of the softening moment), one 20% off that LM alone does not bring
# home within 12 iterations (the data-based start needs 11).
FAILING_GUESSES = [
    pytest.param({"C3": -50.0, "C4": 1.0}, "does not integrate", {}, id="not-integrating"),
    pytest.param({**GEMINI, "C3": GEMINI["C3"] * 0.8}, "did not converge", {"max_iterations": 12},
                 id="not-converging"),
]


@pytest.mark.parametrize("guess, why, options", FAILING_GUESSES)
def test_a_failing_guess_is_redone_from_the_data_based_start_and_says_so(guess, why, options):
    flights = gemini_flights(seed=0)
    own = ff.fit("pitch-cubic", flights, **options)
    with pytest.warns(ff.StartWarning, match=why):
        result = ff.fit("pitch-cubic", flights, guess=guess, **options)
    assert own.converged and result.converged and result.ssr == pytest.approx(own.ssr, rel=1e-9)
    assert why in result.message and why in result.warnings[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ff.StartWarning)  # a converging guess is left alone
        ff.fit("pitch-cubic", flights, guess={n: p.value for n, p in own.parameters.items() if not p.fixed})


def test_fewer_measured_values_than_unknowns_names_the_flight():
    x = np.array([10.0])
    short = ff.Flight("tiny", x, {"alpha": np.array([1.0])})
    flights = ff.Flights([*gemini_flights(seed=0), short])
    with pytest.raises(ff.DataError, match="tiny"):
        ff.fit("pitch-cubic", flights)


def test_undetermined_combination_warns_and_names_it():
    """C1 and C2 from one small-amplitude flight (the paper's footnote): C2 alpha^2 is
    indistinguishable from C1 when alpha barely changes."""
    x = np.linspace(5, 200, 24)
    values = {**GEMINI, "alpha0": 2.0, "dalpha0": 0.0}
    alpha = ff.simulate(ff.models.get("pitch-cubic"), values, x)["alpha"]
    rng = np.random.default_rng(0)
    flight = ff.Flight("small", x, {"alpha": alpha + rng.normal(0, 0.01, x.size)})
    with pytest.warns(ff.IdentifiabilityWarning, match="C2|C4"):
        result = ff.fit("pitch-cubic", flight, guess=values)
    assert result.warnings
    poorly = [p for p in result.parameters.values() if not p.fixed and (not p.determined or p.relative_error > 0.5)]
    assert {p.base for p in poorly} & {"C2", "C4"}


def test_result_never_carries_nan_and_serialises():
    result = ff.fit("pitch-cubic", gemini_flights(seed=2))
    data = result.to_dict()
    assert np.isfinite(data["sd"]) and all(np.isfinite(v["value"]) for v in data["parameters"].values())
    text = result.to_json()
    assert "NaN" not in text and "Infinity" not in text
    frame = result.to_dataframe()
    assert set(frame.index) == set(result.parameters)
    assert "C3" in result.summary()


def _window_jaxpr(problem, candidates, max_steps=20):
    """The jaxpr of the compiled corrections that `fit` runs for `problem`."""
    import equinox as eqx

    from freeflight import _corrections, _fit

    corrections = _fit.corrections(problem, "levenberg-marquardt", max_steps)
    window = _corrections.stack([problem.member(candidates)])
    slots = _corrections._idle_slots(corrections, window)
    return str(eqx.filter_make_jaxpr(lambda *a: _corrections._run_window(corrections, *a))(
        slots, window, np.array([0]), np.asarray(1), np.asarray(True))[0])


def test_the_compiled_solve_keeps_its_log_without_a_host_callback():
    """A program with a host callback is never stored by JAX's persistent compilation
    cache; the iteration log lives in the loop's state instead. (equinox's runtime
    checks are callbacks too: freeflight traces its programs with them as NaNs,
    `freeflight._cache.quiet_checks`.)"""
    flights = decay_flights()
    problem = ff.Problem.build(DECAY, flights)
    assert "debug_callback" not in _window_jaxpr(problem, problem.starting_values({"k": 1e-3})[None])
    result = ff.fit(DECAY, flights, guess={"k": 1e-3}, noise="common")  # one solve (no per-channel relaxation)
    assert result.converged and len(result.log) >= 2 and result.sd_history[-1] < result.sd_history[0]


def test_the_solve_ranks_start_candidates_itself_with_one_trace_of_the_integration(monkeypatch):
    """`solve` given every candidate start picks the one `starting_values` picks (the
    smallest sum of squares), and tracing it runs the forward-mode integration's
    Python once (each trace costs ~1 s of a fresh process's first fit)."""
    from freeflight import _evaluate

    flights = gemini_flights(seed=2)
    unique = ff.Integrator(max_steps=4097)  # nothing traced with it yet (tolerances are data: they would not do)
    problem = ff.Problem.build(ff.models.get("pitch-cubic"), flights, integrator=unique)
    candidates = problem.start_candidates()
    assert len(candidates) >= 2
    best = problem.starting_values()  # ranked on the host (an integration without tangents)
    traced = []
    original = _evaluate.solve_flight
    monkeypatch.setattr(_evaluate, "solve_flight", lambda *args: (traced.append(1), original(*args))[1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        ranked = ff.solve(problem, candidates, solver="levenberg-marquardt")
        chosen = ff.solve(problem, best, solver="levenberg-marquardt")
    assert len(traced) == 1
    assert ranked.sd_history == chosen.sd_history
    assert ranked.values == chosen.values


def _state_parts(corrections, member, objective):
    """optimistix's initial state for `member` made from `objective`: the static
    part's leaves as text (its linearisation's jaxpr among them) and the dynamic
    part's structure and shapes."""
    import jax
    import equinox as eqx

    from freeflight._evaluate import output_shapes
    from freeflight._objective import Frame

    p = member.candidates.shape[-1]
    shapes = output_shapes(corrections.evaluation, member.data.mask.shape, p)
    structs = (jax.ShapeDtypeStruct(shapes[0], float), jax.ShapeDtypeStruct(shapes[1], float))
    frame = Frame(np.zeros(p), np.ones(p), member)
    state = corrections.optimistix.init(objective(shapes), np.zeros(p), frame, {}, structs[0], structs, frozenset())
    dynamic, static = eqx.partition(state, eqx.is_array)
    return ([str(leaf) for leaf in jax.tree.leaves(static)], jax.tree.structure(dynamic),
            [np.shape(leaf) for leaf in jax.tree.leaves(dynamic)])


@pytest.mark.parametrize("solver", ["levenberg-marquardt", "damped-gauss-newton", "gauss-newton"])
@pytest.mark.parametrize("by_blocks", [False, True], ids=["dense", "blocks"])
def test_the_solver_state_made_without_the_integration_is_the_objectives(solver, by_blocks):
    """The corrections make optimistix's initial state from `ShapedObjective`
    (zeros, no integration traced): its step applies the state's jaxpr of the
    linearisation to the Jacobian it evaluates, so that jaxpr, and the state's
    shapes, must be those the objective itself gives, dense and by blocks."""
    import dataclasses

    from freeflight import _fit
    from freeflight._objective import Objective, ShapedObjective

    flights = gemini_flights(seed=0)
    if by_blocks:  # a joint fit of enough flights to go by blocks
        flights = ff.Flights([dataclasses.replace(f, name=f"{f.name}-{i}") for i in range(2) for f in flights])
    problem = ff.Problem.build(ff.models.get("pitch-cubic"), flights)
    assert (problem.blocks is not None) == by_blocks
    corrections = _fit.corrections(problem, solver, 20)
    member = problem.member(problem.start_candidates())
    shaped = _state_parts(corrections, member, lambda shapes: ShapedObjective(corrections.evaluation, shapes))
    real = _state_parts(corrections, member, lambda shapes: Objective(corrections.evaluation))
    assert shaped == real
    assert any("dot_general" in leaf for leaf in shaped[0])  # the linearisation's jaxpr is among them


def test_a_program_of_many_slots_traces_the_integration_once(monkeypatch):
    """The idle slots and a window of a 4-slot program (a batch, a diagnosis round)
    run the forward-mode integration's Python once, for the slots: optimistix's
    `init` costs none (`ShapedObjective`), nor the unbatched function that JAX
    traces at every call of the evaluation's `custom_vmap` (`evaluator(...,
    batched=True)`); a second trace, for one member, cost ~1.2-2 s per program.
    That function, called unbatched, gives NaNs shaped as the evaluation's output."""
    import equinox as eqx
    import jax

    from freeflight import _corrections, _evaluate, _fit

    unique = ff.Integrator(max_steps=4099)  # nothing traced with it yet
    problem = ff.Problem.build(ff.models.get("pitch-cubic"), gemini_flights(seed=1), integrator=unique)
    corrections = _fit.corrections(problem, "levenberg-marquardt", 5, slots=4)
    window = _corrections.stack([problem.member(problem.start_candidates())] * 4)
    traced = []
    original = _evaluate.solve_flight
    monkeypatch.setattr(_evaluate, "solve_flight", lambda *args: (traced.append(1), original(*args))[1])
    eqx.filter_make_jaxpr(lambda w: _corrections._idle_slots(corrections, w))(window)
    assert traced == []
    eqx.filter_make_jaxpr(lambda *a: _corrections._run_window(corrections, *a))(
        _corrections._idle_slots(corrections, window), window, np.arange(4), np.asarray(4), np.asarray(True))
    assert len(traced) == 1
    member = jax.tree.map(lambda a: a[0], window)
    arguments = (member.candidates[0], member.fixed, member.coefficient_slots, member.initial_slots, member.data)
    placeholder = _evaluate.evaluator(corrections.evaluation, batched=True)(*arguments)
    real = jax.eval_shape(_evaluate.evaluator(corrections.evaluation), *arguments)
    assert [(a.shape, a.dtype) for a in placeholder] == [(a.shape, a.dtype) for a in real]
    assert all(np.isnan(a).all() for a in placeholder)


def test_the_compiled_solve_holds_one_copy_of_the_integration():
    """Candidates, corrections and the final evaluation are all the solver's own
    steps (one evaluation site in the loop): each copy of the forward-mode
    integration in the program costs ~1 s of XLA compilation in a fresh process."""
    problem = ff.Problem.build(ff.models.get("pitch-cubic"), gemini_flights(seed=0))
    jaxpr = _window_jaxpr(problem, problem.start_candidates())
    assert jaxpr.count("name=_members") == 1


@pytest.mark.parametrize("position", [0, 1, 2])
def test_a_candidate_that_does_not_integrate_is_passed_over_wherever_it_stands(position):
    problem = ff.Problem.build(ff.models.get("pitch-cubic"), gemini_flights(seed=0))
    good = problem.starting_values()
    bad = problem.starting_values({"C3": -50.0, "C4": 1.0})
    assert problem.failed_flights(bad)
    candidates = np.insert(np.array([good, good * 1.3]), position, bad, axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        ranked = ff.solve(problem, candidates, solver="levenberg-marquardt")
        alone = ff.solve(problem, good, solver="levenberg-marquardt")
    assert ranked.converged and ranked.values == alone.values and ranked.sd_history == alone.sd_history


@pytest.mark.parametrize("flights", [
    pytest.param(lambda: gemini_flights(seed=0), id="four-gemini-flights"),
    pytest.param(lambda: ff.Flights([gemini_flights(seed=1, noise=0.1, first=0.0)[0]]), id="one-flight-0.1-deg"),
])
def test_the_corrections_stop_at_the_minimum_instead_of_rejecting_noise(flights):
    """At the minimum the next correction's outcome is rounding or integration noise:
    `policy.TRUST_REGION` (`freeflight._solvers.TrustRegion`) accepts a negligible one and `policy.NOISE_FLOOR` ends the fit
    once a correction would gain less than the noise (optimistix's own tests rejected
    14-15 such steps in a row on these flights, each an integration)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        result = ff.fit("pitch-cubic", flights(), solver="levenberg-marquardt")
    assert result.converged
    assert result.steps - result.iterations <= 3, (result.steps, result.iterations)  # rejected trial points
    # ... and at the minimum: the Gauss-Newton correction left is below 1e-2 standard errors.
    jacobian, residuals = np.asarray(result.jacobian), result.residual_vector
    correction = np.linalg.lstsq(jacobian, -residuals, rcond=None)[0]
    sigma2 = np.sum(residuals**2) / (result.n_observations - jacobian.shape[1])
    stderr = np.sqrt(np.diag(np.linalg.inv(jacobian.T @ jacobian)) * sigma2)
    assert np.all(np.abs(correction) <= 1e-2 * stderr)


def test_fit_takes_a_dataframe_in_the_long_layout():
    pd = pytest.importorskip("pandas")
    flights = gemini_flights(seed=0)
    # each flight's rows last station first: read_flights sorts them back
    frame = pd.concat([pd.DataFrame({"flight": f.name, "x": f.x, **f.columns}).iloc[::-1] for f in flights])
    from_frame = ff.fit("pitch-cubic", frame)
    assert from_frame.flights.names == flights.names
    assert from_frame.values == pytest.approx(ff.fit("pitch-cubic", flights).values, rel=1e-12)


def test_an_optimistix_solver_instance_is_used_as_given():
    """`solver=` also takes an optimistix solver (e.g. tighter tolerances for a
    reference minimum, as B1 and B2 do): it runs alone, and lands where the default
    fit does, to the integration's resolution (0.004 standard errors here)."""
    import optimistix as optx

    flights = decay_flights()
    default = ff.fit(DECAY, flights, guess={"k": 1e-3})
    tight = ff.fit(DECAY, flights, guess={"k": 1e-3}, solver=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10))
    assert tight.converged and tight.solver == "LevenbergMarquardt"
    assert all(abs(tight.values[k] - default.values[k]) <= 0.01 * default.parameters[k].stderr for k in default.values)
    with pytest.raises(ff.ParameterError, match="unknown solver"):
        ff.fit(DECAY, flights, solver="newton")


def _poor(result):
    return [w for w in result.warnings if w.startswith("converged, but")]


@pytest.mark.parametrize("case", ["specified", "exact data", "fixed wrong", "one flight off", "sigma too small"])
def test_a_converged_fit_far_above_comparable_fits_is_warned(case):
    """"converged" says the corrections stopped: a fit whose residuals are many times
    what comparable fits reach (the data's own scatter, the other flights, the stated
    sigmas) carries a warning that says so; a fit at the noise, or exact data fitted to
    integration error, carries none. (On sparse stations, 24 over ~3 cycles, the
    scatter about local cubics is several times the noise: wrong fixed values that
    spoil every flight alike are then not caught; `diagnose` is the check there.)"""
    noise, fix, overrides, kwargs, stations = GEMINI_NOISE_LEVEL, {}, {}, {}, 24
    if case == "exact data":
        noise = 0.0
    elif case == "fixed wrong":  # dense stations: the data's own scatter resolves the motion
        fix, stations = {"C2": 0.0, "C4": 0.0}, 120
    elif case == "one flight off":
        overrides = {"run585": {"C3": GEMINI["C3"] * 0.7}}  # its own fit breaks away
    elif case == "sigma too small":
        kwargs = {"noise": {"alpha": GEMINI_NOISE_LEVEL / 6}}
    flights = gemini_flights(seed=2, noise=noise, overrides=overrides, stations=stations)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ff.fit("pitch-cubic", flights, fix=fix, **kwargs)
    assert result.converged
    poor = _poor(result)
    if case in ("specified", "exact data"):
        assert not poor, poor
    else:
        assert len(poor) == 1, result.warnings
        expected = {"fixed wrong": "times", "one flight off": "run585", "sigma too small": "stated sigmas"}[case]
        assert expected in poor[0], poor[0]


@pytest.mark.parametrize("actual, warned", [(1.0, False), (1.35, True)])
def test_stated_sigmas_too_small_by_a_third_are_warned_by_a_chi_square_test(actual, warned):
    """Noise `actual` times the stated sigma: a third more (residuals 1.52 times the
    sigma over 96 residuals) is far beyond chance (p = 8e-11 against `policy.STATED_P`)
    and above `policy.STATED_SHARE`, so the fit says so (the old bound, 4 times, did
    not); the stated sigma itself is no poor fit."""
    flights = gemini_flights(seed=3, noise=actual * GEMINI_NOISE_LEVEL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ff.fit("pitch-cubic", flights, noise={"alpha": GEMINI_NOISE_LEVEL})
    poor = _poor(result)
    assert bool(poor) == warned, (result.sd, poor)
    if warned:
        assert "stated sigmas" in poor[0] and "chi-square test rejects" in poor[0], poor[0]


def test_correlated_noise_at_the_stated_sigma_is_no_poor_fit():
    """AR(1) noise of lag-1 correlation 0.9 at 120 stations is smooth enough that local
    cubics follow part of it (its scatter about them is a quarter of its level): with
    the sigma stated, the stated sigma is the reference, and no seed of ten is called
    a poor fit (before: 3 of 30 were, by the scatter). Estimated, the reason says the
    noise may be correlated."""
    import reference_equations as ref
    from problems import GEMINI_FLIGHTS, ar1_series

    dense = np.linspace(5.0, 200.0, 120)
    clean = {n: ref.trajectory_pitch_cubic(GEMINI, {"alpha0": a, "dalpha0": d}, dense)
             for n, (a, d) in GEMINI_FLIGHTS.items()}
    flagged = []
    for seed in (4, 10, 24, 0, 1, 2, 3, 5, 6, 7):  # the first three: flagged before
        rng = np.random.default_rng(seed)
        flights = ff.Flights([ff.Flight(name, dense, {"alpha": clean[name] + GEMINI_NOISE_LEVEL
                                                      * ar1_series(rng, dense.size, 0.9)}) for name in clean])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            stated = ff.fit("pitch-cubic", flights, noise={"alpha": GEMINI_NOISE_LEVEL})
            if seed == 4:
                estimated = ff.fit("pitch-cubic", flights)
        flagged += [(seed, stated.sd)] * bool(_poor(stated))
        if seed == 4:
            (why,) = _poor(estimated)
            assert "autocorrelated along the stations" in why and "the noise is correlated" in why, why
    assert not flagged, flagged

GEMINI_NOISE_LEVEL = 0.5


def test_the_stated_sigma_test_counts_correlated_residuals_as_fewer():
    """`stated_sigma_test` (the poor-fit warning's and the diagnosis's): white
    residuals give the plain chi-square tail; AR(1) residuals of lag-1 correlation 0.9
    (variance inflation 19) count as a nineteenth as many, so the same reduced
    chi-square is far less surprising."""
    from scipy import stats

    from freeflight._statistics import stated_sigma_test

    dof, p = stated_sigma_test(1.3 * 380, 380, [np.ones(1)])
    assert dof == 380 and p == pytest.approx(stats.chi2.sf(1.3 * 380, 380), rel=1e-10)
    correlated = 0.9 ** np.arange(400)
    dof, p_correlated = stated_sigma_test(1.3 * 380, 380, [np.ones(1), correlated])
    assert dof == pytest.approx(20.0, rel=1e-6)
    assert p_correlated == pytest.approx(stats.chi2.sf(1.3 * 20.0, 20.0), rel=1e-8) and p_correlated > 1e3 * p
