"""Numerical edges of the input (issue 17, items 5 and 6; issue 14's bad-input rule):
a zero sum of squares, absurd magnitudes, and nothing left to fit.

Each gives a clear result or a one-line `FreeflightError`; none a traceback, and
nothing from LAPACK on stderr. Every fit here has the same shapes (one flight of 12
stations, or batches of 7 fitted flights at those stations, each flight with its own
steps), so that the file compiles few programs (~17 s in all, most of it compiling).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

import freeflight as ff
from freeflight import _corrections
from freeflight._errors import DataError, FitError, FreeflightError, FreeflightWarning, ParameterError
from freeflight._problem import LARGEST, Problem, magnitude_problem
from freeflight._start import extrapolate_to_origin

X = np.linspace(5.0, 200.0, 24)  # the stations of test_batch.py: single fits share its program
GEMINI = ff.models.get("pitch-cubic").example.values
ALL_FIXED = dict(GEMINI)


def one_line(error: BaseException) -> str:
    text = str(error)
    assert isinstance(error, FreeflightError) and text and "\n" not in text
    return text


def strict_json(text: str) -> dict:
    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def good():
    """Noisy flights at the stations X."""
    return ff.synthesize("pitch-cubic", dict(GEMINI), stations=X, noise=0.3, flights=6, seed=3)


def quiet(call, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreeflightWarning)
        return call(*args, **kwargs)


# -- 1. a zero sum of squares ------------------------------------------------------------------


@pytest.mark.parametrize("value", [0.0, 5e-324], ids=["zero", "subnormal"])
def test_a_zero_sum_of_squares_gives_a_clear_fit_and_diagnosis(value, capfd):
    """A constant 0 (or subnormal) channel: the fit is exact. AIC and BIC are -inf
    (`_statistics.information_criteria`), the summary and strict JSON are made, and
    the diagnosis runs (no "math domain error")."""
    flight = ff.Flight("flat", X, {"alpha": np.full(X.size, value)})
    result = quiet(ff.fit, "pitch-cubic", [flight])
    assert result.converged and result.ssr == 0.0 and result.sd == 0.0
    assert result.aic == -math.inf and result.bic == -math.inf
    assert "flat" in result.summary()
    strict_json(result.to_json())
    # The base fit, its residual checks and the report (a candidate's refit costs a
    # compilation of its own, ~6 s: checked by hand, not here).
    diagnosis = quiet(ff.diagnose, "pitch-cubic", [flight], extensions=[])
    assert diagnosis.base.ssr == 0.0 and not diagnosis.findings
    assert diagnosis.summary()
    strict_json(diagnosis.to_json())
    assert "domain" not in capfd.readouterr().err


def test_exact_synthetic_data_fit_to_the_integration_noise():
    """Synthetic data without noise: the fit is exact to the integration tolerance;
    its information criteria are numbers (or -inf at a zero sum of squares)."""
    flights = ff.synthesize("pitch-cubic", dict(GEMINI), stations=X, noise=0.0)
    result = quiet(ff.fit, "pitch-cubic", flights)
    assert result.converged and result.sd < 1e-3
    assert (result.aic == -math.inf) if result.ssr == 0 else math.isfinite(result.aic)
    strict_json(result.to_json())


# -- 2. absurd magnitudes ------------------------------------------------------------------------


def _absurd(kind: str) -> ff.Flight:
    alpha = 10.0 * np.cos(0.1 * X)
    x = X.copy()
    if kind == "cell-1e150":
        alpha[3] = 1e150
    elif kind == "flight-1e150":
        alpha = alpha * 1e150
    elif kind == "cell-1e308":
        alpha[3] = 1e308
    elif kind == "x-1e308":
        x[-1] = 1e308
    elif kind == "x-times-1e300":
        x = x * 1e300
    elif kind == "at-the-limit":
        alpha[3] = LARGEST
    return ff.Flight("absurd", x, {"alpha": alpha})


ABSURD = ["cell-1e150", "flight-1e150", "cell-1e308", "x-1e308", "x-times-1e300", "at-the-limit"]
WHERE = {"cell-1e150": ("row 4", "'alpha'"), "flight-1e150": ("row 1", "'alpha'"), "cell-1e308": ("row 4", "'alpha'"),
         "x-1e308": (f"row {X.size}", "'x'"), "x-times-1e300": ("row 1", "'x'"), "at-the-limit": ("row 4", "'alpha'")}


@pytest.mark.parametrize("kind", ABSURD)
def test_absurd_magnitudes_are_refused_in_one_line(kind, good, capfd):
    """A value of magnitude 1e15 or more: `Problem.build` refuses it with a
    `DataError` naming the flight, row, column and limit; `fit` and `diagnose` go
    through it. Nothing reaches stderr (once "SVD did not converge" and LAPACK's
    "On entry to DLASCL" lines)."""
    flights = [good[0], _absurd(kind)]
    for call in (lambda: Problem.build(ff.models.get("pitch-cubic"), flights),
                 lambda: ff.fit("pitch-cubic", flights),
                 lambda: ff.diagnose("pitch-cubic", flights)):
        with pytest.raises(DataError) as raised:
            quiet(call)
        text = one_line(raised.value)
        row, column = WHERE[kind]
        assert "'absurd'" in text and f"{row} of the flight" in text and f"column {column}" in text
        assert "1e+15" in text
    assert magnitude_problem(ff.models.get("pitch-cubic"), good[0]) is None
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("kind", ["cell-below-the-limit", "x-below-the-limit", "tiny-x"])
def test_large_or_tiny_values_within_the_rule_give_a_result_and_no_lapack_output(kind, capfd):
    """Below the limit a fit gives a result, whatever its status; stations 1e-300
    apart (their splines overflow in the starting-value heuristics) too."""
    alpha, x = 10.0 * np.cos(0.1 * X), X.copy()
    if kind == "cell-below-the-limit":
        alpha[3] = 0.9 * LARGEST
    elif kind == "x-below-the-limit":
        x[-1] = 0.9 * LARGEST
    else:
        x = x * 1e-300
    try:
        result = quiet(ff.fit, "pitch-cubic", [ff.Flight("edge", x, {"alpha": alpha})], solver="levenberg-marquardt")
    except FreeflightError as error:  # e.g. the start does not integrate to x = 9e14
        assert "'edge'" in one_line(error) or "edge" in str(error)
    else:
        assert result.status in _corrections.STATUS + ("integration-failed",)
        result.summary()
        strict_json(result.to_json())
    assert capfd.readouterr().err == ""


def test_extrapolation_to_the_origin_is_the_same_at_any_scale_of_x():
    """The default initial state: no squares of x that under- or overflow (numpy's
    polyfit on stations ~1e-300 raised LinAlgError after LAPACK's stderr lines)."""
    values = np.array([3.0, 2.5, 1.0, -1.0])
    reference = extrapolate_to_origin(X[:4], values)
    for scale in (1e-300, 2.0**-1000, 1.0, 1e14):
        assert extrapolate_to_origin(X[:4] * scale, values) == pytest.approx(reference, rel=1e-12)
    rows = extrapolate_to_origin(X[:4] * 1e-300, np.stack([values, 2 * values]))
    assert rows == pytest.approx([reference, 2 * reference], rel=1e-12)


@pytest.fixture(scope="module")
def alone(good):
    """The batch of `test_an_absurd_flight_fails_alone_in_a_batch` without it: an
    exact flight (a zero sum of squares) and six noisy ones. Each flight integrated
    with its own steps: that program compiles in 2/3 of the time of the shared one."""
    flat = ff.Flight("flat", X, {"alpha": np.zeros(X.size)})
    return [flat, *good[:6]], quiet(ff.fit_batch, "pitch-cubic", [flat, *good[:6]], shared_steps=False)


def test_a_zero_sum_of_squares_in_a_batch(alone):
    _, batch = alone
    assert batch["flat"].converged and batch["flat"].sd == 0.0
    strict_json(batch.to_json())


@pytest.mark.parametrize("kind", ["flight-1e150", "cell-1e308", "x-times-1e300"])
def test_an_absurd_flight_fails_alone_in_a_batch(kind, alone, capfd):
    """In `fit_batch` the flight is not fitted: status "refused", the reason
    in ``info["refused"]`` and a warning; the other flights fit as they do without
    it (the whole batch once raised LinAlgError)."""
    flights, reference = alone
    with pytest.warns(FreeflightWarning, match="absurd") as caught:
        batch = ff.fit_batch("pitch-cubic", [*flights[:4], _absurd(kind), *flights[4:]], shared_steps=False)
    assert {w.filename for w in caught if "absurd" in str(w.message)} == {__file__}  # the caller's line
    record = batch["absurd"]
    assert record.status == "refused" and not record.converged
    assert all(math.isnan(v) for v in record.values.values())
    assert len(batch.info["refused"]) == 1 and "'absurd'" in batch.info["refused"][0]
    others = [i for i, name in enumerate(batch.flights) if name != "absurd"]
    assert [batch.status[i] for i in others] == list(reference.status)
    np.testing.assert_array_equal(batch.values[others], reference.values)
    document = strict_json(batch.to_json())
    assert document["info"]["refused"] == list(batch.info["refused"])
    assert capfd.readouterr().err == ""


def test_failed_flights_name_the_flight_and_row():
    """`Problem.failed_flights` (in `fit`'s "do not integrate" message): a flight
    whose integration fails by name, one whose residuals or Jacobian overflow by
    name and row (once "flight(s) ?")."""
    flight = ff.Flight("edge", X, {"alpha": 10.0 * np.cos(0.1 * X)})
    problem = Problem.build(ff.models.get("pitch-cubic"), [flight])
    start = problem.starting_values()
    assert problem.failed_flights(start) == []
    theta = dict(zip(problem.free, start))
    overflow = np.array([{"alpha0[edge]": 1e100}.get(n, 0.0) for n in problem.free])  # alpha^3 x^2 overflows
    assert problem.failed_flights(overflow) == ["edge (row 1 of the flight, x = 5.0, alpha)"]
    theta["alpha0[edge]"] = 1e200
    assert problem.failed_flights(np.array([theta[n] for n in problem.free])) == ["edge"]
    with pytest.raises(FitError, match=r"flight\(s\) edge") as raised:
        quiet(ff.fit, "pitch-cubic", [flight], guess={"alpha0": 1e200}, restart=False)
    one_line(raised.value)


# -- 3. nothing to fit ---------------------------------------------------------------------------


@pytest.mark.parametrize("call", ["build", "fit", "diagnose", "fit_batch"])
def test_every_parameter_fixed_is_a_parameter_error(call, good):
    """Once ZeroDivisionError (fit) and IndexError (diagnose)."""
    flights = list(good[:2])
    run = {
        "build": lambda: Problem.build(ff.models.get("pitch-cubic"), flights, fix=ALL_FIXED),
        "fit": lambda: ff.fit("pitch-cubic", flights, fix=ALL_FIXED),
        "diagnose": lambda: ff.diagnose("pitch-cubic", flights, fix=ALL_FIXED),
        "fit_batch": lambda: ff.fit_batch("pitch-cubic", flights, fix=ALL_FIXED),
    }[call]
    with pytest.raises(ParameterError, match="every unknown is fixed") as raised:
        run()
    text = one_line(raised.value)
    assert "nothing to fit" in text and "simulate" in text and "C1" in text


def _outcome(code, bad=None):
    """One member's outcome row of 2 unknowns and 3 residuals, `bad` (a field name)
    holding a NaN."""
    arrays = dict(theta=np.ones(2), residuals=np.ones(3), jacobian=np.ones((3, 2)))
    if bad is not None:
        arrays[bad] = np.where(np.arange(arrays[bad].size).reshape(arrays[bad].shape) == 0, np.nan, arrays[bad])
    return _corrections.Outcome(ident=np.asarray(0), start=np.ones(2), scale=np.ones(2), status=np.asarray(code),
                                steps=np.asarray(3), count=np.asarray(3), history_loss=np.ones(5),
                                history_y=np.zeros((5, 0)), **arrays)


@pytest.mark.parametrize("code", range(len(_corrections.STATUS)))
@pytest.mark.parametrize("bad", [None, "theta", "residuals", "jacobian"])
def test_every_result_names_an_outcome_by_one_rule(code, bad):
    """`fit`, `fit_batch`, `profile` and `diagnose` all name a member's outcome by
    `outcome_status` (each had its own rule before): the solver's status, but
    "integration-failed" wherever the solution is not finite, whatever the solver
    said; a start that failed stays "start-failed". Only a finite, converged outcome
    is converged."""
    status = _corrections.STATUS[code]
    expected = status if bad is None or status == "start-failed" else "integration-failed"
    outcome = _outcome(code, bad)
    assert _corrections.outcome_status(outcome) == expected
    assert _corrections.converged(outcome) == (expected == "converged")
