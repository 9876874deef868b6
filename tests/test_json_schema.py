"""The JSON outputs against the JSON Schemas shipped in `freeflight/schemas/`.

Real outputs of a small fit, a diagnosis and batch fits (converged and not) must
validate; so must a finding whose refit failed (its numbers null). The schemas
require every key the outputs have today and allow keys added later.
"""

import importlib.resources
import json
import math

import numpy as np
import pytest

import freeflight as ff
from freeflight._diagnose.findings import Finding
from freeflight.data import bundled

jsonschema = pytest.importorskip("jsonschema")

NAMES = ("fit", "diagnosis", "batch")


def schema(name):
    text = importlib.resources.files("freeflight").joinpath(f"schemas/{name}.schema.json").read_text()
    return json.loads(text)


def validate(instance, name, definition=None):
    root = schema(name)
    if definition is not None:  # a part of the document: its definition, with the others to refer to
        root = {"$ref": f"#/$defs/{definition}", "$defs": root["$defs"]}
    jsonschema.Draft202012Validator(root).validate(instance)


@pytest.fixture(scope="module")
def flights():
    return ff.read_flights(bundled("gemini.csv"))


@pytest.mark.parametrize("name", NAMES)
def test_schemas_are_valid_and_accept_later_keys(name):
    root = schema(name)
    jsonschema.Draft202012Validator.check_schema(root)
    assert root["additionalProperties"] is True and root["required"] == [
        k for k in root["properties"] if k not in ("non_finite", "length_unit")]  # written documents only


def test_the_diagnosis_schema_holds_the_fit_schema():
    fit = {k: v for k, v in schema("fit").items() if k != "$schema"}
    assert schema("diagnosis")["$defs"]["fit"] == fit


def test_fit_output_validates(flights):
    result = ff.fit("pitch-cubic", flights, fix={"C4": 0.0})
    document = json.loads(result.to_json())
    validate(document, "fit")
    assert set(document) == set(schema("fit")["required"]) | {"non_finite"}  # every key today is required
    with pytest.raises(jsonschema.ValidationError):
        validate({k: v for k, v in document.items() if k != "history"}, "fit")


def test_diagnosis_output_validates(flights):
    diagnosis = ff.diagnose("pitch-cubic", flights, extensions=["flight-specific"])
    document = json.loads(diagnosis.to_json())
    validate(document, "diagnosis")
    assert set(document) == set(schema("diagnosis")["required"]) | {"non_finite"}
    assert document["candidates"] and document["checks"]
    tried = document["candidates"][0][0]
    assert set(tried) == set(schema("diagnosis")["$defs"]["finding"]["required"])
    failed = Finding("flight-specific", "run582", {}, 0.61, math.nan, math.nan, math.nan, None, False,
                     "the refit failed (no step); not accepted", diagnosis.base, None, False, "C3[run582]", ("no step",))
    validate(json.loads(json.dumps(failed.to_dict(), allow_nan=False)), "diagnosis", "finding")


def test_batch_output_validates(flights):
    """One batch with converged flights and one that fails (absurd values: its
    numbers null)."""
    absurd = ff.Flight("absurd", flights[0].x, {"alpha": np.full(flights[0].n_stations, 1e300)})
    batch = ff.fit_batch("pitch-cubic", list(flights) + [absurd])
    document = json.loads(batch.to_json())
    validate(document, "batch")
    assert set(document) == set(schema("batch")["required"]) | {"non_finite"}
    assert set(document["flights"][0]) == set(schema("batch")["properties"]["flights"]["items"]["required"])
    assert [f["converged"] for f in document["flights"]] == [True] * len(flights) + [False]
    assert all(v is None for v in document["flights"][-1]["values"].values())
