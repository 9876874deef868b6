"""Bad input to the range models (`six-dof`, `point-mass`): one-line errors naming
the shot and the station; missing channels are allowed.

The shot is the catalog's example (`six_dof.EXAMPLE`: 50 stations over 150 m) and its
fits are the default ones, so that they run the compiled corrections the catalog's
own test of the model runs (`test_models_catalog.py`), not programs of their own."""

from __future__ import annotations

import numpy as np
import pytest

import freeflight as ff
from freeflight.models import six_dof

NOISE = {"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1}


@pytest.fixture(scope="module")
def shot():
    example = six_dof.EXAMPLE
    return ff.synthesize("six-dof", example.values, stations=example.stations, length=example.length,
                         first=example.first, constants=dict(example.constants), noise=NOISE)[0].replace(name="shot7")


def _fit(flight):
    return ff.fit("six-dof", [flight], noise=NOISE)


def _changed(flight, column, index, value):
    values = np.array(flight.columns[column], dtype=float)
    values[index] = value
    return flight.with_columns(**{column: values})


def test_missing_constant_names_the_shot_and_the_constant(shot):
    columns = {k: v for k, v in shot.columns.items() if k != "Iy"}
    with pytest.raises(ff.DataError, match=r"shot7.*'Iy'"):
        _fit(shot.replace(columns=columns))


def test_time_of_arrival_that_decreases_names_the_station(shot):
    bad = _changed(shot, "t", 9, shot.columns["t"][7])
    with pytest.raises(ff.DataError, match=rf"shot 'shot7': time of arrival does not increase.*x = {shot.x[9]:g}") \
            as error:
        _fit(bad)
    assert "\n" not in str(error.value)


def test_angles_in_radians_are_detected(shot):
    radians = shot.with_columns(theta=np.radians(shot.columns["theta"]), psi=np.radians(shot.columns["psi"]))
    with pytest.raises(ff.DataError, match=r"shot 'shot7': the angles theta, psi look like radians"):
        _fit(radians)


def test_position_without_time_names_the_station(shot):
    bad = _changed(shot, "t", 4, np.nan)
    with pytest.raises(ff.DataError, match=rf"station x = {shot.x[4]:g} has a position \(y\) but no time"):
        _fit(bad)


def test_non_positive_constant(shot):
    with pytest.raises(ff.DataError, match=r"shot 'shot7': known constant 'mass' must be positive"):
        _fit(shot.with_columns(mass=0.0))


def test_channels_may_be_missing_at_stations_and_altogether(shot):
    """A station without angles, and a range that photographs no angle at all (time
    and position only): both fit."""
    gaps = _changed(_changed(shot, "theta", 5, np.nan), "psi", 6, np.nan)
    assert _fit(gaps).n_observations == 5 * 50 - 2
    columns = {k: v for k, v in shot.columns.items() if k not in ("theta", "psi")}
    positions_only = ff.fit("point-mass", [shot.replace(columns=columns)], noise={"t": 1e-6, "y": 5e-4, "z": 5e-4})
    assert positions_only.converged and positions_only.n_observations == 3 * 50


def test_a_twist_of_zero_is_refused(shot):
    with pytest.raises(ff.DataError, match=r"shot 'shot7': column 'twist' .* must be finite and non-zero"):
        _fit(shot.with_columns(twist=0.0))


def test_roll_angles_that_six_dof_does_not_fit_are_named(shot):
    with pytest.warns(UserWarning, match=r"roll angles 'phi'.*'six-dof-roll' fits them"):
        _fit(shot.with_columns(phi=np.zeros(shot.n_stations)))


def test_periodic_channel_is_compared_to_the_nearest_turn():
    """A roll read modulo 360 deg: the residual is to the integrated roll shifted by
    whole turns to the nearest; its derivative is the roll's own."""
    import jax.numpy as jnp

    from freeflight._evaluate import nearest

    model = ff.models.get("six-dof-roll")
    c = model.channel_names.index("phi")
    observed = np.zeros((1, 3, len(model.channel_names)))
    observed[0, :, c] = [10.0, 3610.0, -725.0]
    measured = np.zeros_like(observed)
    measured[0, :, c] = [-200.0, 5.0, 0.0]
    shifted = np.asarray(nearest(model, jnp.asarray(observed), jnp.asarray(measured)))
    np.testing.assert_allclose(shifted[0, :, c], [10.0 - 360.0, 10.0, -5.0])
    np.testing.assert_array_equal(np.delete(shifted, c, axis=2), np.delete(observed, c, axis=2))
    observed[0, 0, c] = np.inf  # a failed integration stays failed
    assert np.isinf(np.asarray(nearest(model, jnp.asarray(observed), jnp.asarray(measured)))[0, 0, c])
