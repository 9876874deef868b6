"""Simulated flights for users (`synthesize`, behind ``freeflight simulate``) and the
catalog listing (`describe_models`, behind ``freeflight models``)."""

import numpy as np
import pytest

import freeflight as ff
import reference_equations as ref
from freeflight._synthesize import describe_models, synthesize
from problems import GEMINI, TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY

LENGTH = 200.0
N = 41
X = np.linspace(0.0, LENGTH, N)
DENSITY_TRUTH = {"p": 0.05, "B1": 0.004, "B2": 0.0165, "B3": 0.0033, "B4": -0.00165}


def density(x):
    return np.exp(-np.asarray(x) / LENGTH * np.log(3.0))


TRICYCLIC_VALUES = {**TRICYCLIC, **TRICYCLIC_IC, "Ix_Iy": TRICYCLIC_IX_IY}  # a constant among the values, as --set


def _pitch_reference(x):
    return {"alpha": ref.trajectory_pitch_cubic(GEMINI, {"alpha0": 10.0, "dalpha0": 0.3}, x)}


def _tricyclic_reference(x):
    return dict(zip(("alpha", "beta"), ref.trajectory_tricyclic(TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, x)))


def _density_reference(x):
    return dict(zip(("alpha", "beta"), ref.trajectory_tricyclic_density(
        DENSITY_TRUTH, TRICYCLIC_IC, TRICYCLIC_IX_IY, density, x)))


EXACT = {  # model, synthesize arguments, independent SciPy reference, agreement (deg)
    "pitch-cubic": ("pitch-cubic", {"values": {**GEMINI, "alpha0": 10.0, "dalpha0": 0.3}}, _pitch_reference, 1e-6),
    "tricyclic": ("tricyclic", {"values": TRICYCLIC_VALUES}, _tricyclic_reference, 1e-6),
    # The density is written at the stations (every 5 ft) and integrated through their
    # spline, ~1e-8 from the exact exp at the ends: agreement to 1e-5 deg.
    "tricyclic-density": ("tricyclic-density", {
        "values": {**DENSITY_TRUTH, **TRICYCLIC_IC}, "constants": {"Ix_Iy": TRICYCLIC_IX_IY},
        "profiles": {"density": density}}, _density_reference, 1e-5),
}


@pytest.mark.parametrize("case", list(EXACT))
def test_exact_data_match_the_independent_reference(case):
    name, arguments, reference, tolerance = EXACT[case]
    flights = synthesize(name, stations=N, length=LENGTH, **arguments)
    model = ff.models.get(name)
    assert flights.names == ("sim1",)
    flight = flights[0]
    assert list(flight.columns) == [*model.channel_names, *model.constants, *model.profiles]
    np.testing.assert_array_equal(flight.x, X)
    expected = reference(X)
    for channel in model.channel_names:
        np.testing.assert_allclose(flight.columns[channel], expected[channel], rtol=0, atol=tolerance)
    for constant in model.constants:
        assert flight.constant(constant) == TRICYCLIC_IX_IY
    if "density" in model.profiles:
        np.testing.assert_allclose(flight.columns["density"], density(X), rtol=1e-15)


def test_several_flights_noise_and_seed():
    exact = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=3)
    noisy = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=3, noise=0.5, seed=7)
    again = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=3, noise=0.5, seed=7)
    other = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=3, noise=0.5, seed=8)
    assert noisy.names == ("sim1", "sim2", "sim3")
    errors = np.concatenate([noisy[i].columns[c] - exact[i].columns[c] for i in range(3) for c in ("alpha", "beta")])
    assert errors.size == 3 * 2 * N
    assert np.std(errors) == pytest.approx(0.5, rel=0.15)
    assert abs(np.mean(errors)) < 4 * 0.5 / np.sqrt(errors.size)
    for a, b, c in zip(noisy, again, other):
        np.testing.assert_array_equal(a.columns["alpha"], b.columns["alpha"])
        assert not np.array_equal(a.columns["alpha"], c.columns["alpha"])
        np.testing.assert_array_equal(a.columns["Ix_Iy"], np.full(N, TRICYCLIC_IX_IY))  # no noise on inputs
    # Same truth in every flight, independent noise per flight.
    np.testing.assert_array_equal(exact[0].columns["alpha"], exact[2].columns["alpha"])
    assert not np.array_equal(noisy[0].columns["alpha"], noisy[2].columns["alpha"])


def test_per_flight_values_and_first_station():
    per_flight = {"sim2": {"alpha0": 2.0, "A2": 0.02, "Ix_Iy": 0.8}}
    flights = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=2, per_flight=per_flight)
    assert flights[0].columns["alpha"][0] == pytest.approx(TRICYCLIC_IC["alpha0"])
    assert flights[1].columns["alpha"][0] == pytest.approx(2.0)
    assert flights[1].constant("Ix_Iy") == 0.8 and flights[0].constant("Ix_Iy") == TRICYCLIC_IX_IY
    as_list = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH, flights=2,
                         per_flight=[{}, per_flight["sim2"]])
    np.testing.assert_array_equal(as_list[1].columns["beta"], flights[1].columns["beta"])
    later = synthesize("tricyclic", TRICYCLIC_VALUES, stations=N, length=LENGTH + 5.0, first=5.0)[0]
    assert later.x[0] == 5.0 and later.x[-1] == LENGTH + 5.0
    # Initial conditions stay at x = 0: the state at x = 5 is the motion's there.
    expected = ref.trajectory_tricyclic(TRICYCLIC, TRICYCLIC_IC, TRICYCLIC_IX_IY, later.x)[0]
    np.testing.assert_allclose(later.columns["alpha"], expected, atol=1e-6)


def test_profiles_as_knots_array_or_number():
    values = {**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": TRICYCLIC_IX_IY}
    knots = np.linspace(0.0, LENGTH, 401)
    from_knots = synthesize("tricyclic-density", values, stations=N, length=LENGTH,
                            profiles={"density": (knots, density(knots))})[0]
    from_array = synthesize("tricyclic-density", values, stations=N, length=LENGTH,
                            profiles={"density": density(X)})[0]
    np.testing.assert_allclose(from_knots.columns["density"], density(X), rtol=1e-10)
    np.testing.assert_allclose(from_knots.columns["alpha"], from_array.columns["alpha"], atol=1e-6)
    uniform = synthesize("tricyclic-density", {**values, "density": 1.0}, stations=N, length=LENGTH)[0]
    plain = synthesize("tricyclic", {**TRICYCLIC_VALUES, **{f"A{i}": values[f"B{i}"] for i in range(1, 5)}},
                       stations=N, length=LENGTH)[0]
    np.testing.assert_allclose(uniform.columns["alpha"], plain.columns["alpha"], atol=1e-9)  # rho = 1: B = A
    np.testing.assert_array_equal(uniform.columns["density"], np.ones(N))


def test_written_data_read_back_exactly(tmp_path):
    flights = synthesize("tricyclic-density", {**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": 0.6}, stations=N,
                         length=LENGTH, flights=2, noise=0.2, profiles={"density": density})
    path = ff.write_flights(flights, tmp_path / "data.csv")
    back = ff.read_flights(path)
    assert back.names == flights.names
    for a, b in zip(flights, back):
        np.testing.assert_array_equal(a.x, b.x)
        for column in a.columns:
            np.testing.assert_array_equal(a.columns[column], b.columns[column])


BAD = {
    "missing constant": (ff.DataError, "known constant.*Ix_Iy",
                         dict(model="tricyclic", values={**TRICYCLIC, **TRICYCLIC_IC})),
    "missing profile": (ff.DataError, "profile 'density'.*needs",
                        dict(model="tricyclic-density", values={**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": 0.6})),
    "negative density": (ff.DataError, "'density'.*must be positive",
                         dict(model="tricyclic-density", values={**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": 0.6},
                              profiles={"density": lambda x: 1.0 - x / 100.0})),
    "short profile": (ff.DataError, "covers x = 0..100 but the stations span 0..200",
                      dict(model="tricyclic-density", values={**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": 0.6},
                           profiles={"density": (np.array([0.0, 50.0, 100.0]), np.ones(3))})),
    "wrong profile length": (ff.DataError, "5 values for 41 stations",
                             dict(model="tricyclic-density", values={**DENSITY_TRUTH, **TRICYCLIC_IC, "Ix_Iy": 0.6},
                                  profiles={"density": np.ones(5)})),
    "missing value": (ff.ParameterError, "missing values for dbeta0",
                      dict(model="tricyclic", values={k: v for k, v in TRICYCLIC_VALUES.items() if k != "dbeta0"})),
    "unknown value": (ff.ParameterError, "unknown parameters C9",
                      dict(model="tricyclic", values={**TRICYCLIC_VALUES, "C9": 1.0})),
    "not a number": (ff.ParameterError, "value of 'A1': 'fast' is not a number",
                     dict(model="tricyclic", values={**TRICYCLIC_VALUES, "A1": "fast"})),
    "unknown flight": (ff.ParameterError, "no flight 'sim3'",
                       dict(model="tricyclic", values=TRICYCLIC_VALUES, flights=2, per_flight={"sim3": {}})),
    "no length": (ff.ParameterError, "need the length", dict(model="tricyclic", values=TRICYCLIC_VALUES, length=None)),
    "negative noise": (ff.ParameterError, "noise", dict(model="tricyclic", values=TRICYCLIC_VALUES, noise=-1.0)),
    "zero flights": (ff.ParameterError, "flights", dict(model="tricyclic", values=TRICYCLIC_VALUES, flights=0)),
    "unknown model": (ff.ModelError, "unknown model 'spinning-top'", dict(model="spinning-top", values={})),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_refused(case):
    error, message, arguments = BAD[case]
    arguments = {"stations": N, "length": LENGTH, **arguments}
    with pytest.raises(error, match=message) as raised:
        synthesize(arguments.pop("model"), arguments.pop("values"), **arguments)
    assert "\n" not in str(raised.value)


def test_stations_as_an_array():
    x = np.array([0.0, 3.0, 10.0, 50.0, 120.0])
    flight = synthesize("pitch-cubic", {**GEMINI, "alpha0": 10.0, "dalpha0": 0.3}, stations=x)[0]
    np.testing.assert_array_equal(flight.x, x)
    with pytest.raises(ff.ParameterError, match="increasing"):
        synthesize("pitch-cubic", {**GEMINI, "alpha0": 10.0, "dalpha0": 0.3}, stations=x[::-1])


def test_describe_models_lists_the_catalog():
    text = describe_models()
    for name in ff.models.names():
        model = ff.models.get(name)
        row = next(line for line in text.splitlines() if line.startswith(f"| {name} |"))
        for item in (*model.initial_conditions, *model.channel_names, *model.inputs):
            assert item in row, (name, item)
        for coefficient in model.coefficients:
            assert coefficient in row
    assert "M (held at 0)" in text and "p1 (held at 0)" in text
    assert "density (profile)" in text and "Ix_Iy (constant)" in text
    assert "| pitch-cubic | C1, C2, C3, C4 | alpha0, dalpha0 | alpha | none |" in text
