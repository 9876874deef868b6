"""Issue 18 (part): what a result shows a reader: units in the tables and the JSON,
the goodness of fit, the start and the provenance in the JSON, and a short display
in a notebook instead of the record's dump."""

from __future__ import annotations

import datetime
import hashlib
import json
import shutil

import pytest

import freeflight as ff
from freeflight.data import bundled


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "gemini.csv"
    shutil.copy(bundled("gemini.csv"), path)
    return ff.fit("pitch-cubic", ff.read_flights(path), fix={"C2": 0.0})


def test_units_in_the_summary_the_dataframe_and_the_json(result):
    units = ff.models.get("pitch-cubic").units
    lines = {line.split(" | ")[0].lstrip("| "): line for line in result.summary().splitlines() if line.startswith("| ")}
    assert f"| {units['C3']} |" in lines["C3"] and "| deg | |" in lines["alpha0[run575]"]
    assert f"| {units['C2']} | fixed |" in lines["C2"]
    assert result.to_dataframe().loc["C3", "unit"] == units["C3"]
    document = json.loads(result.to_json())
    assert document["parameters"]["dalpha0[run582]"]["unit"] == units["dalpha0"]


def test_the_json_carries_fit_statistics_start_and_provenance(result):
    document = json.loads(result.to_json())
    assert document["n_free"] == result.n_free == 11
    assert document["ssr"] == pytest.approx(result.ssr)
    assert document["aic"] == pytest.approx(result.aic) and document["bic"] == pytest.approx(result.bic)
    assert document["start"] == "data" and set(document["start_values"]) == set(result.free)
    source = document["provenance"]
    assert source["input"] == result.flights.source
    assert source["input_sha256"] == hashlib.sha256(bundled("gemini.csv").read_bytes()).hexdigest()
    assert source["freeflight"] == ff.__version__ and source["jax"] and source["optimistix"]
    assert result.flights[:2].sha256 == result.flights.sha256  # derived flights keep it
    created = datetime.datetime.fromisoformat(source["created"])
    assert created.utcoffset() == datetime.timedelta(0)
    assert abs((datetime.datetime.now(datetime.timezone.utc) - created).total_seconds()) < 600
    assert "command" not in source  # only the command line knows one


def test_notebooks_show_the_summary_not_the_record(result):
    assert result._repr_markdown_() == result.summary()
    assert len(repr(result)) < 120 and "converged" in repr(result)
    assert ff.Flights(list(result.flights)).sha256 is None


def test_the_cli_gives_the_coefficient_table_with_reference(tmp_path, capsys):
    from freeflight.cli import main

    data = tmp_path / "gemini.csv"
    shutil.copy(bundled("gemini.csv"), data)
    out, report = tmp_path / "fit.json", tmp_path / "report"
    reference = ["--reference", "rho=0.0023769", "S=0.785", "d=1.0", "Iy=0.5"]
    status = main(["fit", str(data), "--model", "pitch-cubic", *reference, "--json", str(out), "--report", str(report),
                   "--quiet"])
    text = capsys.readouterr().out
    assert status == 0 and "| Cm_alpha | all |" in text
    rows = json.loads(out.read_text())["coefficients"]["coefficients"]
    assert {r["name"] for r in rows} >= {"Cm_alpha", "Cmq+Cm_alpha_dot"}
    assert "| Cm_alpha | all |" in (report / "report.md").read_text()
    assert json.loads((report / "fit.json").read_text())["coefficients"]["coefficients"] == rows
    status = main(["fit", str(data), "--model", "pitch-cubic", "--reference", "rho=1", "bogus=2", "--quiet"])
    err = capsys.readouterr().err
    assert status == 2 and "unknown bogus" in err and "missing S, d, Iy" in err


def test_moment_curves_against_the_hand_computation(result, tmp_path):
    """The static moment (C3 + C4 alpha^2) alpha and the damping C1 + C2 alpha^2 (C2
    fixed here: no band from it), each band propagated by hand, term by term."""
    import numpy as np

    curves = ff.moment_curves(result, alpha=[0.0, 5.0, 12.0, 20.0])
    p = {n: result.parameters[n].value for n in ("C1", "C2", "C3", "C4")}
    a = np.array([0.0, 5.0, 12.0, 20.0])
    np.testing.assert_allclose(curves["static"].value, (p["C3"] + p["C4"] * a**2) * a, rtol=1e-12)
    np.testing.assert_allclose(curves["damping"].value, p["C1"] + p["C2"] * a**2, rtol=1e-12)
    i, j = result.free.index("C3"), result.free.index("C4")
    cov = result.covariance
    by_hand = np.sqrt(a**2 * cov[i, i] + 2 * a**4 * cov[i, j] + a**6 * cov[j, j])
    np.testing.assert_allclose(curves["static"].stderr, by_hand, rtol=1e-10)
    k = result.free.index("C1")
    np.testing.assert_allclose(curves["damping"].stderr, np.sqrt(cov[k, k]), rtol=1e-10)
    assert curves["static"].label == "(C3 + C4 alpha^2) alpha"
    path = ff.write_report(result, tmp_path / "report")
    assert (path.parent / "moments.png").exists() and "moments.png" in path.read_text()


def test_the_length_unit_is_written_for_L(result):
    text = result.summary(length_unit="m")
    assert "| 1/m^2 | |" in next(line for line in text.splitlines() if line.startswith("| C3 |"))
    assert "unit (L: unit of x)" in result.summary()  # symbolic when the unit is not given
