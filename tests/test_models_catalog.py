"""Every catalog model fits its own example flight from its own starting values.

Parametrised over `freeflight.models.names()`, so a model added to the catalog (one
file in `freeflight/models/`) is tested the day it is added: its `Example` is
synthesized (SciPy-independent check of the equations lives in the reference tests;
here the model's own integration at 1e-10 makes the data), Gaussian noise added, and
the fit from the model's `start` must reach the noise and give back the truth.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats

import freeflight as ff
from freeflight._model import check_functions

SEEDS = (0, 1)


def example_flights(model, seed):
    example = model.example
    return ff.synthesize(model, example.values, stations=example.stations, length=example.length,
                         first=example.first, constants=dict(example.constants), profiles=dict(example.profiles),
                         noise=example.noise, seed=seed)


@pytest.mark.parametrize("name", ff.models.names())
def test_every_catalog_model_traces(name):
    """The check a user's model gets when built (the catalog's are not traced at
    import: `freeflight._model._CATALOG_IMPORT`)."""
    check_functions(ff.models.get(name))


@pytest.mark.parametrize("name", ff.models.names())
def test_every_catalog_model_has_what_a_fit_and_a_diagnosis_need(name):
    model = ff.models.get(name)
    assert model.example is not None, f"{name}: no example flight"
    assert model.start is not None, f"{name}: no starting values from the data"
    assert set(model.example.values) | set(model.held) >= set(model.parameters)
    if "density" not in model.profiles:
        assert model.density_variant is not None, f"{name}: no density variant for diagnosis"


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", ff.models.names())
def test_every_catalog_model_fits_its_example_from_its_own_start(name, seed):
    model = ff.models.get(name)
    flights = example_flights(model, seed)
    noise = model.example.noise
    known = isinstance(noise, dict)  # channels in their own units (a spark range): the sigmas are given
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        result = ff.fit(model, flights, noise=dict(noise) if known else None)
    assert result.converged, result.message
    # The fit reaches the noise: sd^2 dof / noise^2 is chi-square with dof degrees of freedom
    # (known sigmas: the normalised sd, whose noise is 1).
    dof = result.n_observations - result.n_free
    low, high = np.sqrt(stats.chi2.ppf([0.0005, 0.9995], dof) / dof) * (1.0 if known else noise)
    assert low < result.sd < high, (result.sd, noise, low, high)
    for parameter in result.parameters.values():
        if parameter.fixed:
            continue
        truth = model.example.values[parameter.base]
        assert abs(parameter.value - truth) < 4 * parameter.stderr, (parameter.name, parameter.value, truth)
