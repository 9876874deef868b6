"""Diagnosis of range programmes (`point-mass`, cheap to compile; `six-dof` shares the
extensions): a drag that changes with Mach number across launch speeds, a station
whose timer is late on every shot, and a null programme with nothing hidden."""

from __future__ import annotations

import warnings

import numpy as np

import freeflight as ff
from freeflight.models import _range, point_mass

NOISE = {"t": 1e-6, "y": 5e-4, "z": 5e-4}
SPEEDS = (714.0, 850.0, 986.0)  # Mach 2.1, 2.5, 2.9 at 340 m/s
CONSTANTS = {"mass": 0.10, "diameter": 0.02, "rho": 1.2, "sound_speed": 340.0}


def shots(slope=0.0, seed=0):
    model = point_mass.build({"CX0": _range.MachSlope(2.5)})
    rng = np.random.default_rng(seed)
    per = [{"u0": u + rng.uniform(-10, 10), "v0": rng.uniform(-1, 1), "w0": rng.uniform(-1, 1),
            "t0": rng.uniform(0, 1e-3)} for u in SPEEDS]
    values = {"CX0": 0.31, "CX0_M": slope, "t0": 0.0, "y0": 0.0, "z0": 0.0, "u0": 900.0, "v0": 0.0, "w0": 0.0}
    return ff.synthesize(model, values, stations=25, length=200.0, first=5.0, flights=len(SPEEDS),
                         constants=CONSTANTS, noise=NOISE, seed=seed, per_flight=per)


def _diagnose(flights):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ff.diagnose("point-mass", flights, noise=NOISE)


def test_drag_changing_with_mach_is_named():
    diagnosis = _diagnose(shots(slope=-0.08))
    assert [f.effect for f in diagnosis.findings] == ["mach-dependence"]
    slope = diagnosis.final.parameters["CX0_M"]
    assert abs(slope.value + 0.08) < 3 * slope.stderr
    assert "changes with Mach number" in diagnosis.findings[0].cause


def test_late_station_timer_is_named():
    flights = shots()
    late = 11  # the 12th station's timer runs 20 microseconds late on every shot
    flights = ff.Flights([f.with_columns(t=np.where(np.arange(f.n_stations) == late, f.columns["t"] + 2e-5,
                                                    f.columns["t"])) for f in flights])
    diagnosis = _diagnose(flights)
    assert [f.effect for f in diagnosis.findings] == ["station-offset"]
    name = next(n for n in diagnosis.final.parameters if n.startswith("offset_t"))
    offset = diagnosis.final.parameters[name]
    assert abs(offset.value - 2e-5) < 3 * offset.stderr
    assert f"x = {flights[0].x[late]:.4g}" in diagnosis.findings[0].cause


def test_null_programme_finds_nothing():
    diagnosis = _diagnose(shots())
    assert diagnosis.findings == ()
