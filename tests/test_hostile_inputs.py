"""Issue 17: what a hostile (or unlucky) user does, and what freeflight must do then.

Nothing lost (no input or existing output overwritten, not even by a file that
appears during the fit), nothing confidently wrong (a guess is a candidate beside the
data-based start), every failure one line naming what and where, before any work
where it can be known before. The numerical edge cases (zero residual, absurd
magnitudes, every unknown fixed) are in test_numerical_edges.py, user-model mistakes
in test_model_errors.py.

The fits here use the bundled four-flight data, the shape test_cli.py compiles.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import freeflight as ff
import freeflight._fit
from freeflight import _io
from freeflight.cli import _assignments, _finite_float, _positive_int, main
from freeflight.data import bundled

#: A poor guess from which the corrections converge to a wrong minimum (sd 9.2 deg
#: against the data's 0.62), found by trying 300 random guesses.
POOR_GUESS = dict(C1=0.0386, C2=0.0, C3=0.0463, C4=0.0, alpha0=5.26, dalpha0=-0.287)


@pytest.fixture
def gemini(tmp_path):
    path = tmp_path / "gemini.csv"
    shutil.copy(bundled("gemini.csv"), path)
    return path


@pytest.fixture(scope="module")
def result():
    return ff.fit("pitch-cubic", ff.read_flights(bundled("gemini.csv")))


def run(argv, capsys):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def one_line_error(status, err, *fragments):
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("freeflight: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


# -- 1. the Python API never writes over the input or an existing file ------------------------


def test_to_json_refuses_the_input_and_existing_files(gemini, tmp_path):
    fitted = ff.fit("pitch-cubic", ff.read_flights(gemini))
    original = gemini.read_bytes()
    for overwrite in (False, True):
        with pytest.raises(ff.DataError, match="input data file"):
            fitted.to_json(gemini, overwrite=overwrite)
    assert gemini.read_bytes() == original
    out = tmp_path / "fit.json"
    out.write_text("mine")
    with pytest.raises(ff.DataError, match="exists; pass overwrite=True"):
        fitted.to_json(out)
    assert out.read_text() == "mine"
    fitted.to_json(out, overwrite=True)
    assert json.loads(out.read_text())["status"] == "converged"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".freeflight-")]


# -- 2. a guess is a candidate, not a command -------------------------------------------------


def test_a_poor_guess_loses_to_the_data_based_start(result):
    flights = result.flights
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = ff.fit("pitch-cubic", flights, guess=POOR_GUESS, restart=False)
    assert alone.converged and alone.start == "guess" and alone.sd > 5  # the confident wrong answer
    with pytest.warns(ff.StartWarning, match="worse fit") as caught:
        both = ff.fit("pitch-cubic", flights, guess=POOR_GUESS)
    assert {w.filename for w in caught if w.category is ff.StartWarning} == {__file__}  # the caller's line
    assert both.converged and both.start == "data"
    assert both.sd == pytest.approx(result.sd, rel=1e-6)
    assert "lost to the fit from the data-based start" in both.summary()
    assert json.loads(both.to_json())["start"] == "data"


def test_a_good_guess_is_kept_and_says_so(result):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ff.StartWarning)  # a tie is no defeat
        kept = ff.fit("pitch-cubic", result.flights, guess={"C3": 0.02})
    assert kept.start == "guess" and kept.sd == pytest.approx(result.sd, rel=1e-6)
    assert "from the guess" in kept.summary() and result.start == "data"


# -- 3 and 9. outputs checked before any work, and again when written --------------------------


@pytest.mark.parametrize("option, path, fragment", [
    ("--json", "/proc/x.json", "cannot create files in /proc"),
    ("--json", "", "the path is empty"),
    ("--json", "a" * 300 + ".json", "bytes long"),
    ("--json", "missing/x.json", "does not exist"),
    ("--report", "/proc/report", "cannot create files in /proc"),
    ("--report", "", "the path is empty"),
], ids=["proc", "empty", "long-name", "no-folder", "report-proc", "report-empty"])
def test_unwritable_outputs_are_refused_before_the_fit(gemini, capsys, monkeypatch, option, path, fragment):
    monkeypatch.chdir(gemini.parent)
    monkeypatch.setattr(freeflight._fit, "fit", lambda *a, **k: pytest.fail("fitted before checking outputs"))
    status, out, err = run(["fit", gemini, "--model", "pitch-cubic", option, path], capsys)
    one_line_error(status, err, fragment)
    assert out == ""


def test_demo_refuses_an_unwritable_folder_before_the_diagnosis(capsys):
    status, _, err = run(["demo", "--out", "/proc/demo"], capsys)
    one_line_error(status, err, "--out /proc/demo", "cannot create files")


def test_special_files_are_never_replaced(tmp_path, capsys, gemini):
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    status, _, err = run(["fit", gemini, "--model", "pitch-cubic", "--json", fifo, "--force"], capsys)
    one_line_error(status, err, "not a regular file")
    assert fifo.is_fifo()


def test_a_file_created_during_the_fit_is_left_alone(gemini, capsys, monkeypatch):
    out = gemini.parent / "fit.json"
    real = freeflight._fit.fit

    def fit_while_someone_writes(*args, **kwargs):
        fitted = real(*args, **kwargs)
        out.write_text("someone else's")
        return fitted

    monkeypatch.setattr(freeflight._fit, "fit", fit_while_someone_writes)
    status, _, err = run(["fit", gemini, "--model", "pitch-cubic", "--json", out, "--quiet"], capsys)
    one_line_error(status, err, "exists; pass --force")  # the check again, at write time
    assert out.read_text() == "someone else's"


def test_the_write_itself_is_create_exclusive(tmp_path):
    """Between that check and the write: the link into place fails, the file stays."""
    temporary, out = tmp_path / _io.temporary_name(), tmp_path / "fit.json"
    temporary.write_text("ours")
    out.write_text("theirs")
    with pytest.raises(ff.DataError, match="created by someone else"):
        _io.publish_file(temporary, out, label="--json", replace=False, how="--force")
    assert out.read_text() == "theirs"


def test_a_report_folder_filled_meanwhile_is_left_alone(tmp_path):
    from freeflight._report import _publish

    staging, folder = tmp_path / "staging", tmp_path / "report"
    staging.mkdir()
    (staging / "report.md").write_text("new")
    folder.mkdir()
    (folder / "report.md").write_text("other run")
    with pytest.raises(ff.DataError, match="someone else"):
        _publish(staging, folder, force=False)
    assert (folder / "report.md").read_text() == "other run"


def test_a_killed_run_leaves_nothing_after_the_next(tmp_path, result):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".freeflight-{dead.pid}-0badc0de.tmp"
    stale.mkdir()
    (stale / "fit_01_run575.png").write_bytes(b"partial")
    mine = tmp_path / _io.temporary_name()  # a live run's temporary stays
    mine.write_text("in progress")
    result.to_json(tmp_path / "fit.json")
    assert not stale.exists() and mine.exists()


def test_report_of_a_flight_with_a_very_long_name(tmp_path, result):
    rows = bundled("gemini.csv").read_text().replace("run575", "L" * 5000)
    data = tmp_path / "long.csv"
    data.write_text(rows)
    fitted = ff.fit("pitch-cubic", data)
    path = ff.write_report(fitted, tmp_path / "report")
    names = [p.name for p in path.parent.iterdir()]
    assert max(len(n) for n in names) < 100 and any(n.startswith("fit_01_LLL") for n in names)


def test_piping_into_head_still_writes_the_json(gemini):
    out = gemini.parent / "fit.json"
    command = f"{sys.executable} -m freeflight.cli fit {gemini} --model pitch-cubic --json {out} --quiet | head -c 10"
    done = subprocess.run(command, shell=True, capture_output=True, text=True, timeout=300)
    assert "BrokenPipe" not in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert json.loads(out.read_text())["converged"] is True


def test_json_to_stdout(gemini, capsys):
    status, out, _ = run(["fit", gemini, "--model", "pitch-cubic", "--json", "-", "--quiet"], capsys)
    assert status == 0 and json.loads(out)["model"] == "pitch-cubic"


# -- 4. strict JSON, no inf or nan in text ------------------------------------------------------


def test_json_is_strict_and_says_what_was_not_finite():
    text = _io.dumps({"sd": float("inf"), "history": [1.0, float("nan")], "nested": {"aic": -float("inf")}})
    document = json.loads(text)
    assert document["sd"] is None and document["history"] == [1.0, None] and document["nested"]["aic"] is None
    assert document["non_finite"] == {"sd": "inf", "history[1]": "nan", "nested.aic": "-inf"}
    assert "Infinity" not in text and "NaN" not in text


def test_a_failed_gauss_newton_fit_writes_finite_text_and_json(gemini, capsys):
    out = gemini.parent / "gn.json"
    status, text, _ = run(["fit", gemini, "--model", "pitch-cubic", "--solver", "gauss-newton",
                           "--json", out, "--quiet"], capsys)
    assert status in (0, 1)
    assert "inf" not in text.replace("info", "") and "nan" not in text
    assert json.loads(out.read_text())["status"]


# -- 7. a model file that exits -----------------------------------------------------------------


def test_a_model_file_calling_sys_exit_is_an_error(gemini, capsys):
    model = gemini.parent / "mine.py"
    model.write_text("import sys\nsys.exit(0)\n")
    status, _, err = run(["fit", gemini, "--model", model], capsys)
    one_line_error(status, err, "sys.exit(0)")


# -- 8. sizes that would exhaust memory ---------------------------------------------------------


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--model", "pitch-cubic", "--set", "C3=0.02", "--stations", "1000000000", "--length", "100",
      "--out", "s.csv"], "FREEFLIGHT_MAX_STATIONS"),
    (["simulate", "--model", "pitch-cubic", "--set", "C3=0.02", "--stations", "100000", "--flights", "1000",
      "--length", "100", "--out", "s.csv"], "limit of 10,000,000"),
    (["fit", "DATA", "--model", "pitch-cubic", "--max-iterations", "1000000000"], "FREEFLIGHT_MAX_ITERATIONS"),
], ids=["stations", "stations-x-flights", "iterations"])
def test_sizes_beyond_the_limits_are_refused_up_front(gemini, capsys, monkeypatch, argv, fragment):
    monkeypatch.chdir(gemini.parent)
    status, _, err = run([gemini if a == "DATA" else a for a in argv], capsys)
    one_line_error(status, err, fragment)
    assert not (gemini.parent / "s.csv").exists()


def test_the_api_checks_the_iteration_limit_and_its_variable(result, monkeypatch):
    with pytest.raises(ff.ParameterError, match="limit of 100,000"):
        ff.fit("pitch-cubic", result.flights, max_iterations=10**9)
    monkeypatch.setenv("FREEFLIGHT_MAX_ITERATIONS", "5")
    with pytest.raises(ff.ParameterError, match="limit of 5 "):
        ff.fit("pitch-cubic", result.flights, max_iterations=6)


# -- 10. the smaller ones --------------------------------------------------------------------------


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--model", "pitch-cubic", "--stations", "10", "--length", "100", "--seed", "-1", "--out", "s.csv"],
     "--seed"),
    (["fit", "DATA", "--model", "pitch-cubic", "--guess", "C3=5_0"], "'5_0' is not a number"),
    (["fit", "DATA", "--model", "pitch-cubic", "--guess", "C3=\u0661"], "is not a number"),
    (["fit", "DATA", "--model", "pitch-cubic", "--fix", "C4=\uff10"], "is not a number"),
    (["simulate", "--model", "pitch-cubic", "--stations", "1_0", "--length", "100", "--out", "s.csv"],
     "not an integer"),
], ids=["negative-seed", "underscore", "arabic-indic", "full-width", "underscore-integer"])
def test_numbers_are_parsed_strictly(gemini, capsys, monkeypatch, argv, fragment):
    monkeypatch.chdir(gemini.parent)
    status, _, err = run([gemini if a == "DATA" else a for a in argv], capsys)
    one_line_error(status, err, fragment)


def test_flight_names_with_option_syntax_are_addressable_and_escaped(tmp_path, capsys):
    data = tmp_path / "odd.csv"
    data.write_text(bundled("gemini.csv").read_text().replace("run582", "run=1").replace("run584", "a|b"))
    status, out, err = run(["fit", data, "--model", "pitch-cubic", "--fix", "alpha0[run=1]=6.4", "--quiet"], capsys)
    assert status == 0, err
    assert "| alpha0[run=1] | 6.4 | | | deg | fixed |" in out
    assert r"| alpha0[a\|b] |" in out and "| alpha0[a|b] |" not in out


# -- fuzz: the option parser and the API's argument types -----------------------------------------

TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=30)


@settings(max_examples=300, deadline=None)
@given(TEXT)
def test_fuzz_option_values(text):
    for parse in (_finite_float, _positive_int):
        try:
            value = parse(text)
        except Exception as error:  # argparse turns ArgumentTypeError into the one-line error
            assert type(error).__name__ == "ArgumentTypeError", error
        else:
            assert np.isfinite(float(value)) and text.strip().isascii()
    try:
        values = _assignments([text], "--fix")
    except ff.ParameterError as error:
        assert "\n" not in str(error)
    else:
        assert all(np.isfinite(v) for v in values.values())


WRONG = st.one_of(st.none(), st.integers(), st.floats(), TEXT, st.lists(st.integers(), max_size=3),
                  st.dictionaries(TEXT, st.one_of(TEXT, st.none(), st.floats()), max_size=2))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["fix", "per_flight", "free", "guess", "solver", "max_iterations"]), WRONG)
def test_fuzz_api_arguments(result, name, value):
    """A wrong argument raises a documented error (a FreeflightError, or TypeError for
    a wrong type), never an IndexError, KeyError or AttributeError from inside."""
    # A budget of 1 to 100,000 steps is no wrong argument, and each would compile
    # corrections of its own (a budget is part of the program): drawn, not tried.
    assume(not (name == "max_iterations" and type(value) is int and 1 <= value <= 100_000))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ff.fit("pitch-cubic", result.flights, **{name: value})
    except (ff.FreeflightError, TypeError) as error:
        assert "\n" not in str(error)


def test_fit_batch_also_treats_a_guess_as_a_candidate(result):
    """Per flight as in `fit`: run585 from this guess converges to sd 14 deg alone;
    beside the data-based start the batch keeps the right minimum."""
    flights = result.flights
    guess = {"alpha0[run585]": 8.47, "dalpha0[run585]": -0.598, "C3[run585]": 0.0421, "C1[run585]": -0.0036,
             "C2[run585]": 0.0, "C4[run585]": 0.0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = ff.fit("pitch-cubic", flights["run585"], guess=dict(C1=-0.0036, C2=0.0, C3=0.0421, C4=0.0,
                                                                     alpha0=8.47, dalpha0=-0.598), restart=False)
        batch = ff.fit_batch("pitch-cubic", flights, guess=guess, shared_steps=False)
        unguessed = ff.fit_batch("pitch-cubic", flights, shared_steps=False)
    assert alone.converged and alone.sd > 5
    assert batch["run585"].converged and batch["run585"].sd == pytest.approx(unguessed["run585"].sd, rel=1e-4)
    assert batch.info["rescued"] >= 1
