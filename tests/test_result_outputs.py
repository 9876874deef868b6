"""Issue 18 (part): what a result shows a reader: units in the tables and the JSON,
the goodness of fit, the start and the provenance in the JSON, and a short display
in a notebook instead of the record's dump."""

from __future__ import annotations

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


def test_notebooks_show_the_summary_not_the_record(result):
    assert result._repr_markdown_() == result.summary()
    assert len(repr(result)) < 120 and "converged" in repr(result)
    assert ff.Flights(list(result.flights)).sha256 is None
