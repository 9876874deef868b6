"""The block-arrow least squares of joint fits (`freeflight._blocks`) against dense
linear algebra on random block-arrow Jacobians: the same solutions and inverses to
1e-10 relative, padding and rank deficiency included."""

import numpy as np
import pytest

from freeflight._blocks import Blocks, Factor, dense_inverse


def _problem(seed, flights=9, rows=12, shared=3, own=(2, 2, 3), zero_column=False):
    rng = np.random.default_rng(seed)
    counts = [own[f % len(own)] for f in range(flights)]
    p = shared + sum(counts)
    coefficient_slots, initial_slots, jacobian = [], [], np.zeros((flights * rows, p))
    begin = shared
    for f, k in enumerate(counts):
        mine = list(range(begin, begin + k))
        begin += k
        coefficient_slots.append(list(range(shared)))
        initial_slots.append(mine + [p] * (max(own) - k))  # a fixed value where a flight has fewer unknowns
        jacobian[f * rows:(f + 1) * rows, :shared] = rng.normal(size=(rows, shared))
        jacobian[f * rows:(f + 1) * rows, mine] = rng.normal(size=(rows, k))
    if zero_column:
        jacobian[:, shared] = 0.0  # an inert unknown of the first flight
    blocks = Blocks.of(np.array(coefficient_slots), np.array(initial_slots), p, rows)
    return blocks, jacobian, rng.normal(size=flights * rows)


@pytest.mark.parametrize("damping", [0.0, 0.3])
@pytest.mark.parametrize("zero_column", [False, True])
def test_schur_solve_and_inverse_equal_the_dense_ones(damping, zero_column):
    blocks, jacobian, residuals = _problem(1, zero_column=zero_column)
    p = jacobian.shape[1]
    assert blocks is not None and blocks.n_free == p
    js, jo = blocks.split(jacobian)
    probes = blocks.probes()
    assert np.array_equal(np.concatenate(blocks.from_probes(probes @ jacobian.T), axis=2),
                          np.concatenate((js, jo), axis=2))  # one product per own position gives every flight's
    factor = Factor.of(js, jo, damping)
    step = blocks.scatter(*factor.solve(*blocks.gradient(js, jo, residuals)))
    normal = jacobian.T @ jacobian + damping * np.eye(p)
    dense = np.linalg.pinv(normal, rcond=1e-13) @ (jacobian.T @ residuals)
    np.testing.assert_allclose(step, dense, rtol=1e-10, atol=1e-12)
    if damping == 0.0:
        np.testing.assert_allclose(dense_inverse(blocks, factor), np.linalg.pinv(normal, rcond=1e-13),
                                   rtol=1e-10, atol=1e-12)
        assert int(factor.rank) == p - zero_column
    shared, own = blocks.gather(np.arange(p, dtype=float))
    np.testing.assert_array_equal(blocks.scatter(shared, own), np.arange(p, dtype=float))


def test_few_flights_or_nothing_own_are_dense():
    _, jacobian, _ = _problem(0)
    assert Blocks.of(np.zeros((4, 3), int), np.zeros((4, 2), int) + 3, 3, 10) is None  # 4 flights
    assert Blocks.of(np.tile(np.arange(3), (9, 1)), np.full((9, 2), 3), 3, 10) is None  # all shared


def test_projection_rows_give_the_projection_within_each_flight():
    blocks, jacobian, _ = _problem(2)
    from freeflight._blocks import inverse_and_null_space, projection_rows

    js, jo = blocks.split(jacobian)
    inverse, _, null = inverse_and_null_space(blocks, js, jo)
    assert not null.any()
    left, right = projection_rows(blocks, js, jo, inverse)
    projection = jacobian @ np.linalg.pinv(jacobian)
    n = blocks.rows
    for f in range(blocks.n_flights):
        rows = slice(f * n, (f + 1) * n)
        np.testing.assert_allclose(left[rows] @ right[rows].T, projection[rows, rows], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("zero_column", [False, True])
def test_statistics_by_blocks_equal_the_dense_ones(zero_column):
    """Covariance, standard errors, what is undetermined and the residual model
    (white: order 0 after the fit's own correlation is taken out) from the blocks
    equal the SVD path's."""
    from freeflight._statistics import statistics

    blocks, jacobian, residuals = _problem(3, flights=10, rows=12, zero_column=zero_column)
    layout = (blocks.n_flights, blocks.rows, 1)
    dense = statistics(residuals, jacobian, residuals.size, layout=layout)
    by_blocks = statistics(residuals, jacobian, residuals.size, layout=layout, blocks=blocks)
    np.testing.assert_array_equal(by_blocks.determined, dense.determined)
    assert by_blocks.determined.all() == (not zero_column)
    np.testing.assert_allclose(by_blocks.covariance, dense.covariance, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(by_blocks.stderr, dense.stderr, rtol=1e-9)
    np.testing.assert_array_equal(by_blocks.ar_order, dense.ar_order)


def test_a_joint_fit_by_blocks_equals_the_dense_fit(monkeypatch):
    """Issue #22's measure: 12 Gemini-like flights (SciPy data, each its own initial
    conditions, C1..C4 shared), fitted by blocks and by the dense SVD solve: values
    and standard errors equal within 1e-8 relative."""
    import warnings

    import freeflight as ff
    from freeflight import _blocks
    from problems import GEMINI, GEMINI_FLIGHTS
    import reference_equations as ref

    rng = np.random.default_rng(4)
    x = np.linspace(5.0, 200.0, 24)
    data = []
    for i in range(12):
        a0, da0 = list(GEMINI_FLIGHTS.values())[i % 4]
        alpha = ref.trajectory_pitch_cubic(GEMINI, {"alpha0": a0 * (0.6 + 0.03 * i), "dalpha0": da0}, x)
        data.append(ff.Flight(f"f{i:02d}", x, {"alpha": alpha + rng.normal(0, 0.3, x.size)}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        by_blocks = ff.fit("pitch-cubic", data)
        assert by_blocks.problem.blocks is not None
        monkeypatch.setattr(_blocks, "MIN_FLIGHTS", 10**9)
        dense = ff.fit("pitch-cubic", data)
        assert dense.problem.blocks is None
    assert by_blocks.converged and dense.converged
    for name in dense.free:
        b, d = by_blocks.parameters[name], dense.parameters[name]
        assert b.value == pytest.approx(d.value, rel=1e-8, abs=1e-8 * d.stderr), name
        assert b.stderr == pytest.approx(d.stderr, rel=1e-8), name
