"""The command line: every command, exit status 0/1/2, one-line errors for bad input
(issue 7), data safety (--force, never over the input), --quiet, the JSON structure.

Commands run in-process through `freeflight.cli.main(argv)` (one compile per problem
shape for the whole file); one test runs the installed console script.
"""

import io
import json
import os
import pathlib
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest

import freeflight as ff
from freeflight.cli import ProgressBar, load_model, main
from freeflight.data import bundled

FIT_KEYS = {"model", "converged", "status", "message", "solver", "start", "iterations", "sd", "sd_per_flight",
            "sd_per_channel", "history", "n_observations", "n_free", "ssr", "aic", "bic", "parameters",
            "start_values", "correlation", "warnings", "provenance", "non_finite", "length_unit", "noise_model",
            "noise", "relaxations", "residual_model", "chi_square", "reduced_chi_square"}
PARAMETER_KEYS = {"value", "stderr", "stderr_white", "stderr_dof", "fixed", "determined", "unit"}


@pytest.fixture
def gemini(tmp_path):
    """A copy of the bundled four-flight data in a fresh folder."""
    path = tmp_path / "gemini.csv"
    shutil.copy(bundled("gemini.csv"), path)
    return path


def run(argv, capsys):
    """``(exit status, stdout, stderr)`` of one in-process command."""
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_line_error(status, err, *fragments):
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("freeflight: error: "), err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


# -- fit -------------------------------------------------------------------------------------


def test_fit_prints_log_and_summary_and_writes_documented_json_and_report(gemini, capsys):
    out_json, report = gemini.parent / "fit.json", gemini.parent / "report"
    status, out, err = run(["fit", gemini, "--model", "pitch-cubic", "--json", out_json, "--report", report],
                           capsys)
    assert status == 0, err
    assert out.startswith("## Fit of `pitch-cubic` to 4 flight(s)")
    assert "| C3 |" in out
    data = json.loads(out_json.read_text())
    assert set(data) == FIT_KEYS
    assert data["model"] == "pitch-cubic" and data["converged"] is True and data["status"] == "converged"
    assert set(data["sd_per_flight"]) == {"run575", "run582", "run584", "run585"}
    assert set(data["parameters"]) >= {"C1", "C2", "C3", "C4", "alpha0[run582]", "dalpha0[run585]"}
    assert all(set(p) == PARAMETER_KEYS for p in data["parameters"].values())
    assert set(data["correlation"]) == {n for n, p in data["parameters"].items() if not p["fixed"]}
    assert data["correlation"]["C3"]["C3"] == pytest.approx(1.0)
    assert data["history"][-1] == pytest.approx(data["sd"])
    assert data["provenance"]["command"] == shlex.join(["freeflight", "fit", str(gemini), "--model", "pitch-cubic",
                                                        "--json", str(out_json), "--report", str(report)])
    # The paper-style log on stderr: a header, then iteration 0..n with sd and corrections.
    log = [line.split() for line in err.splitlines() if line.strip()[:1].isdigit()]
    assert [int(row[0]) for row in log] == list(range(data["iterations"] + 1))
    np.testing.assert_allclose([float(row[1]) for row in log], data["history"], rtol=1e-5)
    assert "largest relative correction" in err
    assert (report / "report.md").is_file() and (report / "residuals.png").is_file()
    assert gemini.read_bytes() == bundled("gemini.csv").read_bytes()  # the input is untouched


def test_quiet_silences_log_and_messages(gemini, capsys):
    status, out, err = run(["fit", gemini, "--model", "pitch-cubic", "--quiet"], capsys)
    assert status == 0
    assert err == ""
    assert out.startswith("## Fit of `pitch-cubic`")


def test_radian_looking_data_warns_in_one_line(gemini, tmp_path, capsys):
    flights = ff.read_flights(gemini).map(lambda f: f.with_columns(alpha=np.deg2rad(f.columns["alpha"])))
    radians = ff.write_flights(flights, tmp_path / "radians.csv")
    status, out, err = run(["fit", radians, "--model", "pitch-cubic", "--quiet"], capsys)
    assert status in (0, 1)
    warning = [line for line in err.splitlines() if line.startswith("freeflight: warning: ")]
    assert len(warning) == 1 and "radians?" in warning[0], err


# -- bad input: one line, exit 2, no traceback (issue 7) ---------------------------------------

GOOD_ROWS = "\n".join(f"a,{x:g},{np.cos(0.3 * x) * 10:.4f}" for x in range(1, 25))

BAD_FILES = {
    # name: (file text or bytes, fragments the message must contain)
    "missing-column": ("flight,alpha\na,1.0\n", ["missing required column 'x'"]),
    "non-numeric": (f"flight,x,alpha\n{GOOD_ROWS}\na,30,abc\n", ["row 26", "'alpha'", "not a number"]),
    "duplicated-x": (f"flight,x,alpha\n{GOOD_ROWS}\na,3,1.0\n", ["x = 3.0", "appears twice"]),
    "inf-value": (f"flight,x,alpha\n{GOOD_ROWS}\na,30,inf\n", ["infinite"]),
    "too-few-stations": ("flight,x,alpha\na,1,2.0\na,2,1.0\na,3,0.5\n", ["need more stations than unknowns"]),
    "channel-all-nan": (f"flight,x,alpha\n{GOOD_ROWS}\nb,1,\nb,2,\nb,3,nan\n", ["flight 'b'", "0 measured values"]),
    "empty": ("", ["empty"]),
    "not-csv": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", ["not a text CSV file"]),
    "header-only": ("flight,x,alpha\n", ["no data rows"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_data_file(case, tmp_path, capsys):
    content, fragments = BAD_FILES[case]
    path = tmp_path / f"{case}.csv"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    status, out, err = run(["fit", path, "--model", "pitch-cubic", "--json", tmp_path / "out.json"], capsys)
    assert_one_line_error(status, err, str(path), *fragments)
    assert out == ""
    assert not (tmp_path / "out.json").exists()


def test_repeated_station_is_refused(tmp_path, capsys):
    """Rows may come in any order (the loader sorts each flight by x), so x that is not
    strictly increasing within a flight shows as a repeated station."""
    path = tmp_path / "repeated.csv"
    path.write_text("flight,x,alpha\na,2,1.0\na,1,2.0\na,2,3.0\n")
    status, _, err = run(["fit", path, "--model", "pitch-cubic"], capsys)
    assert_one_line_error(status, err, "'a'", "appears twice")


BAD_OPTIONS = {
    "unknown-model": (["--model", "pitch-quintic"], ["unknown model 'pitch-quintic'", "pitch-cubic"]),
    "unknown-fix": (["--model", "pitch-cubic", "--fix", "C9=0"], ["unknown parameter 'C9'"]),
    "unknown-guess": (["--model", "pitch-cubic", "--guess", "K=0.1"], ["unknown parameter 'K'"]),
    "unknown-per-flight": (["--model", "pitch-cubic", "--per-flight", "C7"], ["unknown parameter 'C7'"]),
    "unknown-free": (["--model", "pitch-cubic", "--free", "M"], ["unknown parameter 'M'"]),
    "unknown-flight-fix": (["--model", "pitch-cubic", "--fix", "alpha0[run999]=3"], ["no flight 'run999'"]),
    "unknown-flight-per-flight": (["--model", "pitch-cubic", "--per-flight", "C3[run1]"], ["no flight 'run1'"]),
    "unknown-flight-guess": (["--model", "pitch-cubic", "--guess", "C3[x]=0.02"], ["no flight 'x'"]),
    "guess-of-fixed": (["--model", "pitch-cubic", "--fix", "C2=0", "--guess", "C2=1e-4"], ["C2", "fixed"]),
    "not-a-number": (["--model", "pitch-cubic", "--fix", "C2=zero"], ["--fix 'C2=zero'", "not a number"]),
    "no-equals": (["--model", "pitch-cubic", "--guess", "C3"], ["expected NAME=VALUE"]),
    "not-finite": (["--model", "pitch-cubic", "--fix", "C2=nan"], ["finite"]),
    "code-is-not-run": (["--model", "pitch-cubic", "--fix", "C2=__import__('os').getpid()"], ["not a number"]),
    "missing-channel": (["--model", "tricyclic"], ["needs the measured channel 'beta'", "lacks"]),
    "missing-model-option": ([], ["--model"]),
    "unknown-option": (["--model", "pitch-cubic", "--bogus"], ["unrecognized arguments: --bogus"]),
}
FIT_ONLY_BAD_OPTIONS = {
    "bad-iterations": (["--model", "pitch-cubic", "--max-iterations", "many"], ["not an integer"]),
    "zero-iterations": (["--model", "pitch-cubic", "--max-iterations", "0"], ["must be at least 1"]),
    "unknown-solver": (["--model", "pitch-cubic", "--solver", "newton"], ["invalid choice: 'newton'"]),
}


@pytest.mark.parametrize("command, case", [(c, case) for c in ("fit", "diagnose") for case in sorted(BAD_OPTIONS)]
                         + [("fit", case) for case in sorted(FIT_ONLY_BAD_OPTIONS)])
def test_bad_options(case, command, gemini, capsys):
    options, fragments = {**BAD_OPTIONS, **FIT_ONLY_BAD_OPTIONS}[case]
    status, out, err = run([command, gemini, *options], capsys)
    assert_one_line_error(status, err, *fragments)


def test_missing_known_input(tmp_path, capsys):
    x = np.linspace(0.0, 200.0, 30)
    path = ff.write_flights(ff.Flight("shot1", x, {"alpha": np.sin(x / 9), "beta": np.cos(x / 9)}),
                            tmp_path / "no_ratio.csv")
    status, _, err = run(["fit", path, "--model", "tricyclic"], capsys)
    assert_one_line_error(status, err, "flight 'shot1'", "needs the known constant 'Ix_Iy'", "lacks")


def test_missing_data_file(tmp_path, capsys):
    status, _, err = run(["fit", tmp_path / "nowhere.csv", "--model", "pitch-cubic"], capsys)
    assert_one_line_error(status, err, "nowhere.csv", "no such file")


def test_no_command_and_unknown_command(capsys):
    assert_one_line_error(*run([], capsys)[::2])
    assert_one_line_error(*run(["fly"], capsys)[::2], "invalid choice")


def test_help_and_version_exit_0(capsys):
    status, out, _ = run(["fit", "--help"], capsys)
    assert status == 0 and "--per-flight" in out and "runs that file" in out
    status, out, _ = run(["--version"], capsys)
    assert status == 0 and out.strip() == f"freeflight {ff.__version__}"


# -- data safety --------------------------------------------------------------------------------


def test_refuses_to_write_over_the_input(gemini, capsys):
    original = gemini.read_bytes()
    for option, target in (("--json", gemini), ("--json", gemini.parent / "." / gemini.name),
                           ("--report", gemini.parent), ("--report", gemini)):
        status, _, err = run(["fit", gemini, "--model", "pitch-cubic", option, target, "--force"], capsys)
        assert_one_line_error(status, err, "input data")
    assert gemini.read_bytes() == original
    link = gemini.parent / "link.json"
    link.symlink_to(gemini)
    status, _, err = run(["fit", gemini, "--model", "pitch-cubic", "--json", link, "--force"], capsys)
    assert_one_line_error(status, err, "refusing to write over the input")
    assert gemini.read_bytes() == original


def test_existing_outputs_need_force(gemini, tmp_path, capsys):
    out_json, report = tmp_path / "out.json", tmp_path / "report"
    out_json.write_text("precious\n")
    report.mkdir()
    (report / ".freeflight-report").write_text("")
    (report / "old.png").write_text("old")
    for option, target in (("--json", out_json), ("--report", report)):
        status, _, err = run(["fit", gemini, "--model", "pitch-cubic", option, target], capsys)
        assert_one_line_error(status, err, "exists", "--force")
    assert out_json.read_text() == "precious\n" and (report / "old.png").exists()

    status, _, err = run(["fit", gemini, "--model", "pitch-cubic", "--quiet", "--force", "--json", out_json,
                          "--report", report], capsys)
    assert status == 0, err
    assert json.loads(out_json.read_text())["model"] == "pitch-cubic"
    assert not (report / "old.png").exists() and (report / "report.md").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_a_folder_that_is_not_a_report_is_never_replaced(gemini, tmp_path, capsys):
    folder = tmp_path / "thesis"
    folder.mkdir()
    (folder / "chapter1.tex").write_text("years of work")
    status, _, err = run(["fit", gemini, "--model", "pitch-cubic", "--report", folder, "--force"], capsys)
    assert_one_line_error(status, err, "not a freeflight report")
    assert (folder / "chapter1.tex").read_text() == "years of work"


def test_outputs_into_missing_folder_are_refused_before_fitting(gemini, tmp_path, capsys):
    status, out, err = run(["fit", gemini, "--model", "pitch-cubic", "--json", tmp_path / "no" / "r.json"], capsys)
    assert_one_line_error(status, err, "does not exist")
    assert out == ""


def _shortened(source, path, drop=2):
    """`source` (a data file) without the last `drop` stations of each flight."""
    import csv

    with open(source, newline="") as f:
        rows = list(csv.DictReader(f))
    counts = {}
    for row in rows:
        counts[row["flight"]] = counts.get(row["flight"], 0) + 1
    seen, kept = {}, []
    for row in rows:
        seen[row["flight"]] = seen.get(row["flight"], 0) + 1
        if seen[row["flight"]] <= counts[row["flight"]] - drop:
            kept.append(row)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(kept)
    return path


def test_several_files_are_fitted_each_alone_as_its_own_call_would(gemini, tmp_path, capsys):
    """A loop over files in one process (issue 21): the import and the compiled solve
    are paid once; each file's result is the one its own call gives."""
    short = _shortened(gemini, tmp_path / "short.csv")
    (tmp_path / "fits").mkdir()
    status, out, err = run(["fit", gemini, short, "--model", "pitch-cubic", "--quiet",
                            "--json", tmp_path / "fits" / "{name}.json"], capsys)
    assert status == 0, err
    assert out.index(f"# {gemini}\n") < out.index(f"# {short}\n")
    assert out.count("## Fit of `pitch-cubic` to 4 flight(s)") == 2
    status, _, err = run(["fit", short, "--model", "pitch-cubic", "--quiet", "--json", tmp_path / "alone.json"], capsys)
    assert status == 0, err
    alone = json.loads((tmp_path / "alone.json").read_text())
    together = json.loads((tmp_path / "fits" / "short.json").read_text())
    assert together["iterations"] == alone["iterations"]
    for name, parameter in alone["parameters"].items():
        assert together["parameters"][name]["value"] == pytest.approx(parameter["value"], rel=1e-12, abs=1e-15)
    assert json.loads((tmp_path / "fits" / "gemini.json").read_text())["n_observations"] == 96


def test_several_files_are_diagnosed_each_alone(gemini, tmp_path, capsys):
    """``freeflight diagnose A.csv B.csv``: each file diagnosed as its own call would,
    outputs by `{name}`; a missing output field is refused before any work."""
    second = tmp_path / "second.csv"
    shutil.copy(gemini, second)
    status, _, err = run(["diagnose", gemini, second, "--model", "pitch-cubic", "--json", tmp_path / "d.json"], capsys)
    assert_one_line_error(status, err, "{name}")
    status, out, err = run(["diagnose", gemini, second, "--model", "pitch-cubic", "--quiet",
                            "--json", tmp_path / "{name}.json"], capsys)
    assert status == 0, err
    assert out.index(f"# {gemini}\n") < out.index(f"# {second}\n") and out.count("run582") >= 2
    status, _, err = run(["diagnose", second, "--model", "pitch-cubic", "--quiet", "--json", tmp_path / "alone.json"],
                         capsys)
    assert status == 0, err
    alone, together = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("alone", "second"))
    assert [f["label"] for f in together["findings"]] == [f["label"] for f in alone["findings"]] == ["C3[run582]"]
    for name, parameter in alone["final"]["parameters"].items():
        assert together["final"]["parameters"][name]["value"] == pytest.approx(parameter["value"], rel=1e-12)
    assert json.loads((tmp_path / "gemini.json").read_text())["findings"][0]["label"] == "C3[run582]"


def test_several_files_are_batched_each_alone(gemini, tmp_path, capsys):
    """``freeflight batch A.csv B.csv``: each file's flights fitted, one JSON and one
    table per file by `{name}`; a table path without it is refused before any work."""
    second = tmp_path / "second.csv"
    shutil.copy(gemini, second)
    status, _, err = run(["batch", gemini, second, "--model", "pitch-cubic", "--table", tmp_path / "t.csv"], capsys)
    assert_one_line_error(status, err, "--table", "{name}")
    assert not list(tmp_path.glob("*.json")) and not (tmp_path / "t.csv").exists()
    status, _, err = run(["batch", gemini, second, "--model", "pitch-cubic", "--table", tmp_path / "{name}.csv"],
                         capsys)
    assert_one_line_error(status, err, "input data")  # gemini.csv's table would replace gemini.csv
    out_folder = tmp_path / "out"
    out_folder.mkdir()
    status, out, err = run(["batch", gemini, second, "--model", "pitch-cubic", "--quiet", "--json",
                            out_folder / "{name}.json", "--table", out_folder / "{name}.csv"], capsys)
    assert status == 0, err
    assert out.index(f"# {gemini}\n") < out.index(f"# {second}\n") and out.count("converged: 4 of 4") == 2
    for name in ("gemini", "second"):
        assert json.loads((out_folder / f"{name}.json").read_text())["n_converged"] == 4
        assert len((out_folder / f"{name}.csv").read_text().splitlines()) == 5


@pytest.mark.parametrize("case", ["no {name}", "stdout", "same name", "second missing"])
def test_several_files_are_all_checked_before_the_first_fit(case, gemini, tmp_path, capsys):
    other = tmp_path / "other"
    other.mkdir()
    second = other / ("gemini.csv" if case == "same name" else "second.csv")
    shutil.copy(gemini, second)
    json_option = {"no {name}": tmp_path / "fit.json", "stdout": "-"}.get(case, tmp_path / "{name}.json")
    if case == "second missing":
        second.unlink()
    status, out, err = run(["fit", gemini, second, "--model", "pitch-cubic", "--json", json_option], capsys)
    fragment = {"no {name}": "{name}", "stdout": "one data file only", "same name": "same name",
                "second missing": "second.csv"}[case]
    assert_one_line_error(status, err, fragment)
    assert out == "" and not list(tmp_path.glob("*.json"))


# -- a user's model from a file ------------------------------------------------------------------

DECAY_FILE = '''
import freeflight as ff

def decay(x, state, coef, inputs):
    return {"a": -coef["k"] * state["a"], "b": coef["k"] * state["a"]}

DECAY = ff.Model(name="decay", states=("a", "b"), coefficients=("k",), vector_field=decay,
                 channels={"a": "a", "b": "b"}, units={"a0": "g", "b0": "g"})
'''


@pytest.fixture
def decay(tmp_path):
    """``(model file, data file)``: a user's two-state decay model and exact data."""
    model_file = tmp_path / "mymodels.py"
    model_file.write_text(DECAY_FILE)
    x = np.linspace(0.0, 500.0, 12)
    a = 100.0 * np.exp(-2e-3 * x)
    data = ff.write_flights(ff.Flight("bottle", x, {"a": a, "b": 100.0 - a}), tmp_path / "decay.csv")
    return model_file, data


def test_user_model_from_a_python_file(decay, capsys):
    model_file, data = decay
    status, out, err = run(["fit", data, "--model", f"{model_file}:DECAY", "--fix", "a0=100", "b0=0",
                            "--guess", "k=1e-3"], capsys)
    assert status == 0, err
    assert "## Fit of `decay`" in out and "sd (g)" in err
    assert "| a0[bottle] | 100 | | | g | fixed |" in out
    result_line = next(line for line in out.splitlines() if line.startswith("| k |"))
    assert float(result_line.split("|")[2]) == pytest.approx(2e-3, rel=1e-6)
    assert load_model(str(model_file)).name == "decay"  # a file with one model needs no :NAME


def test_not_converged_exits_1_and_still_writes_the_best_iterate(decay, tmp_path, capsys):
    model_file, data = decay
    out_json = tmp_path / "fit.json"
    status, out, err = run(["fit", data, "--model", f"{model_file}:DECAY", "--fix", "a0=100", "b0=0",
                            "--guess", "k=0.05", "--solver", "gauss-newton", "--max-iterations", "1",
                            "--json", out_json], capsys)
    assert status == 1, err
    result = json.loads(out_json.read_text())
    assert result["converged"] is False and result["status"] != "converged"
    assert all(np.isfinite(p["value"]) for p in result["parameters"].values())
    assert "NOT converged" in out


@pytest.mark.parametrize("content, spec_suffix, fragment", [
    (None, ":DECAY", "no such file"),
    ("def broken(:\n", ":DECAY", "SyntaxError"),
    ("raise RuntimeError('boom')\n", "", "RuntimeError: boom"),
    (DECAY_FILE, ":decay", "is a function, not a freeflight Model"),
    (DECAY_FILE, ":NOPE", "defines no 'NOPE'"),
    ("x = 1\n", "", "defines 0 models"),
])
def test_user_model_file_errors(content, spec_suffix, fragment, gemini, tmp_path, capsys):
    model_file = tmp_path / "user_model.py"
    if content is not None:
        model_file.write_text(content)
    status, _, err = run(["fit", gemini, "--model", f"{model_file}{spec_suffix}"], capsys)
    assert_one_line_error(status, err, "model file", fragment)


# -- diagnose and demo (the diagnosis is being integrated; skipped until it is) --------------------

needs_diagnose = pytest.mark.skipif(not hasattr(ff, "diagnose"), reason="freeflight.diagnose not available yet")


@needs_diagnose
def test_demo_finds_run582_and_writes_the_report(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    status, out, err = run(["demo"], capsys)
    assert status == 0, err
    folder = tmp_path / "freeflight-demo"
    assert f"report written to {folder / 'report.md'}" in out
    text = (folder / "report.md").read_text()
    assert "run582" in text and (folder / "finding_1.png").is_file()
    data = json.loads((folder / "diagnosis.json").read_text())
    assert data["findings"][0]["effect"] == "flight-specific" and data["findings"][0]["target"] == "run582"
    assert "[" in err and "]" in err  # the progress bar
    status, _, err = run(["demo"], capsys)  # a second run needs --force (refused before any work)
    assert_one_line_error(status, err, "--force")


@needs_diagnose
def test_diagnose_json_structure(gemini, capsys):
    out_json = gemini.parent / "diagnosis.json"
    status, out, err = run(["diagnose", gemini, "--model", "pitch-cubic", "--json", out_json, "--quiet"], capsys)
    assert status == 0, err
    data = json.loads(out_json.read_text())
    assert {"base", "findings", "final", "checks", "rule"} <= set(data)
    nested = FIT_KEYS - {"non_finite", "length_unit"}
    assert set(data["base"]) == nested and set(data["final"]) == nested
    finding_keys = {"effect", "target", "parameters", "sd_before", "sd_after", "p_value", "delta_bic",
                    "holdout_gain", "cause", "accepted", "converged"}
    assert data["findings"] and all(finding_keys <= set(f) for f in data["findings"])
    assert data["final"]["sd"] < data["base"]["sd"]
    assert isinstance(data["remaining"], list) and all({"rivals", "moved"} <= set(f) for f in data["findings"])


def test_diagnose_takes_the_base_fits_iteration_budget(gemini, capsys):
    """docs/cli.md: diagnose takes fit's options (but --solver); a budget of 3 stops
    the base fit short, said in the summary and by exit status 1."""
    status, out, err = run(["diagnose", gemini, "--model", "pitch-cubic", "--max-iterations", "3", "--quiet"], capsys)
    assert status == 1, err
    assert "base fit: sd" in out and "(max-iterations)" in out


# -- simulate and models (the catalog's synthesizer) -----------------------------------------------


def _needs_synthesize():
    pytest.importorskip("freeflight._synthesize", reason="freeflight._synthesize not available yet")


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _drive(bar):
    bar(1, 1, "fit of pitch-cubic")
    for done in range(4):
        bar(done, 3, f"round 1: candidate {done}")
    bar(0, 2, "round 2: first")
    bar.close()


def test_progress_bar_writes_plain_lines_where_stderr_is_not_a_terminal():
    stream = io.StringIO()
    _drive(ProgressBar(stream))
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and len(lines) == 6  # one line per call
    assert lines[0].startswith("100%|") and "1/1" in lines[0] and lines[0].endswith("fit of pitch-cubic]")
    assert [line.split("|")[2].split()[0] for line in lines[1:5]] == ["0/3", "1/3", "2/3", "3/3"]
    assert "0/2" in lines[5] and lines[5].endswith("round 2: first]")


def test_progress_bar_redraws_in_place_on_a_terminal():
    stream = _Terminal()
    _drive(ProgressBar(stream))
    text = stream.getvalue()
    assert "\r" in text and "3/3" in text and "round 1: candidate 3" in text
    assert text.count("\n") == 3  # a bar per total, each ended once: the fit, round 1, round 2


class _Stop(Exception):
    """Ends a command where the test has seen what it needs."""


@pytest.mark.parametrize("quiet", [True, False])
def test_diagnose_shows_the_bar_unless_quiet(gemini, capsys, monkeypatch, quiet):
    seen = []

    def diagnose(*args, progress=None, **options):  # stands in for the diagnosis: no fits
        seen.append(progress)
        if progress is not None:
            progress(1, 2, "round 1: a candidate")
        raise _Stop

    monkeypatch.setattr(ff, "diagnose", diagnose)
    with pytest.raises(_Stop):
        main(["diagnose", str(gemini), "--model", "pitch-cubic", *(["--quiet"] if quiet else [])])
    err = capsys.readouterr().err
    if quiet:
        assert seen == [None] and err == ""
    else:
        assert isinstance(seen[0], ProgressBar) and "1/2" in err and "round 1: a candidate" in err


def test_simulate_writes_data_that_fit_reads(tmp_path, capsys):
    _needs_synthesize()
    out = tmp_path / "sim.csv"
    argv = ["simulate", "--model", "pitch-cubic", "--set", "C1=-0.006", "C2=0.0001", "C3=0.0208", "C4=-3.75e-5",
            "alpha0=10", "dalpha0=0.3", "--stations", "24", "--length", "200", "--noise", "0.5", "--seed", "3",
            "--flights", "2", "--out", out]
    status, _, err = run(argv, capsys)
    assert status == 0, err
    flights = ff.read_flights(out)
    assert len(flights) == 2 and all(f.n_stations == 24 for f in flights)
    assert flights[0].x[-1] == pytest.approx(200.0)
    before = out.read_bytes()
    status, _, err = run(argv, capsys)  # exists: needs --force
    assert_one_line_error(status, err, "exists")
    assert out.read_bytes() == before


def test_simulate_bad_input(tmp_path, capsys):
    _needs_synthesize()
    base = ["simulate", "--stations", "10", "--length", "100", "--out", tmp_path / "s.csv"]
    assert_one_line_error(*run([*base, "--model", "nope"], capsys)[::2], "unknown model")
    assert_one_line_error(*run([*base, "--model", "pitch-cubic", "--set", "C3=x"], capsys)[::2], "not a number")
    assert_one_line_error(*run([*base[:-2], "--model", "pitch-cubic", "--set", "C3=0.02"], capsys)[::2], "--out")
    assert not (tmp_path / "s.csv").exists()


def test_models_lists_the_catalog(capsys):
    _needs_synthesize()
    status, out, _ = run(["models"], capsys)
    assert status == 0
    for name in ff.models.names():
        assert name in out


# -- the installed console script ------------------------------------------------------------------


def test_console_script_reports_bad_input_in_one_line(tmp_path):
    script = pathlib.Path(sys.executable).with_name("freeflight")
    if not script.exists():
        pytest.skip("console script not installed next to this Python")
    path = tmp_path / "empty.csv"
    path.write_text("")
    done = subprocess.run([str(script), "fit", str(path), "--model", "pitch-cubic"], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.strip() == f"freeflight: error: {path}: file is empty"


def test_console_script_writes_everything_before_it_ends(gemini, tmp_path, capsys):
    """The console script ends without the interpreter's teardown (`cli.entry`):
    what it printed and wrote must still be whole, with the fit's exit status."""
    script = pathlib.Path(sys.executable).with_name("freeflight")
    if not script.exists():
        pytest.skip("console script not installed next to this Python")
    out = tmp_path / "fit.json"
    done = subprocess.run([str(script), "fit", str(gemini), "--model", "pitch-cubic", "--json", str(out)],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr
    status, text, _ = run(["fit", gemini, "--model", "pitch-cubic"], capsys)
    assert status == 0 and done.stdout == text and text.rstrip().endswith("- C1 / C2: -0.9665")
    assert "iteration" in done.stderr
    assert json.loads(out.read_text())["converged"] is True


def test_columns_renames_the_data_to_the_models_names(gemini, capsys):
    renamed = gemini.parent / "aoa.csv"
    renamed.write_text(gemini.read_text().replace("flight,x,alpha", "flight,x,AoA", 1))
    status, out, _ = run(["fit", renamed, "--model", "pitch-cubic", "--columns", "AoA=alpha", "--quiet"], capsys)
    assert status == 0 and "| C3 |" in out
    status, _, err = run(["fit", renamed, "--model", "pitch-cubic", "--columns", "AoA", "--quiet"], capsys)
    assert_one_line_error(status, err, "expected COLUMN=NAME")


def test_batch_fits_every_flight_alone_and_writes_json_and_table(gemini, capsys):
    out, table = gemini.parent / "batch.json", gemini.parent / "batch.csv"
    status, text, err = run(["batch", gemini, "--model", "pitch-cubic", "--json", out, "--table", table], capsys)
    assert status == 0, err
    assert text.startswith("# Batch fit: pitch-cubic, 4 flights") and "converged: 4 of 4" in text
    assert "4/4" in err  # the progress bar
    assert json.loads(out.read_text())["n_converged"] == 4
    assert table.read_text().splitlines()[0].startswith("flight,converged,status")
    status, _, err = run(["batch", gemini, "--model", "pitch-cubic", "--table", gemini], capsys)
    assert_one_line_error(status, err, "input data")
