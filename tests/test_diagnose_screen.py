"""Many-flight diagnoses refit a bounded number of one-flight candidates: where a round
proposes more than `ONE_FLIGHT_REFITS` (a flight's own value of a shared coefficient,
two per flight of a pitch-cubic fit), those of largest score statistic at the current
fit are refitted. The score is checked against the term library's (an explicit least
squares per column), and the hidden flight's candidate must survive the cut.
Data from the independent SciPy reference."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from freeflight._diagnose import extensions, search, terms
from problems import GEMINI

STATIONS = np.linspace(5.0, 200.0, 24)
ODD = "s07"


@pytest.fixture(scope="module")
def base():
    """A fit of twelve flights sharing C1..C4, of which s07's C3 is 6% smaller."""
    rng = np.random.default_rng(3)
    flights = []
    for i in range(12):
        truth = {**GEMINI, "C3": GEMINI["C3"] * (0.94 if f"s{i:02d}" == ODD else 1.0)}
        ic = {"alpha0": rng.uniform(5, 15) * rng.choice([-1, 1]), "dalpha0": rng.uniform(-0.3, 0.3)}
        alpha = ref.trajectory_pitch_cubic(truth, ic, STATIONS) + rng.normal(0, 0.3, STATIONS.size)
        flights.append(ff.Flight(f"s{i:02d}", STATIONS, {"alpha": alpha}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ff.fit("pitch-cubic", ff.Flights(flights))


def test_the_one_flight_candidates_are_cut_to_the_most_significant(base):
    specific = extensions.get("flight-specific")
    others = [(extensions.get("channel-bias"), c) for c in extensions.get("channel-bias").candidates(base)]
    proposals = [(specific, c) for c in specific.candidates(base)] + others
    assert len(proposals) - len(others) == 24 > search.ONE_FLIGHT_REFITS
    kept, set_aside = search._screened(proposals, base)
    assert set_aside == 24 - search.ONE_FLIGHT_REFITS and len(kept) == len(proposals) - set_aside
    assert all(p in kept for p in others)  # only one-flight candidates are cut
    assert f"C3[{ODD}]" in {c.per_flight[0] for _, c in kept if c.per_flight}


def test_the_screen_score_equals_an_explicit_least_squares(base):
    """The statistic both screens rank by (`terms.Complement`: one SVD, then the
    flight's rows only) equals the score by an explicit least squares against the
    whole Jacobian (`terms._score`), for a column of one flight and of all flights."""
    jacobian, residuals = np.asarray(base.jacobian), np.asarray(base.residual_vector).ravel()
    rows = jacobian.shape[0] // len(base.flights)
    complement = terms.Complement(jacobian)
    rng = np.random.default_rng(0)
    for name in ("C3", "C1"):
        column = list(base.free).index(name)
        for flight in (0, 7):
            where = slice(flight * rows, (flight + 1) * rows)
            z = np.zeros(jacobian.shape[0])
            z[where] = jacobian[where, column]
            ours = complement.score(z[where], residuals[where], where)
            assert ours == pytest.approx(terms._score(z, residuals, jacobian, 1.0), rel=1e-9)
    g = rng.normal(size=jacobian.shape[0])  # a column of every flight
    assert complement.score(g, residuals) == pytest.approx(terms._score(g, residuals, jacobian, 1.0), rel=1e-9)
    assert complement.score(jacobian[:, 0], residuals) is None  # in the span: no test


def test_few_flights_refit_every_candidate(base):
    small = base.flights[:4]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        four = ff.fit("pitch-cubic", small)
    specific = extensions.get("flight-specific")
    proposals = [(specific, c) for c in specific.candidates(four)]
    assert search._screened(proposals, four) == (proposals, 0)
