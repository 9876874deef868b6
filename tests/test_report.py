"""Reports: the files a report folder holds, figures that are not blank, and the
folder's safety rules (atomic, --force, never over the input)."""

import dataclasses
import re
import types
import warnings

import numpy as np
import pytest
from matplotlib.image import imread

import freeflight as ff
from freeflight._report import MARKER, figure_crossplot, figure_finding, figure_profile, write_report
from freeflight.data import bundled
from problems import tricyclic_flight


@pytest.fixture(scope="module")
def gemini_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ff.IdentifiabilityWarning)
        return ff.fit("pitch-cubic", ff.read_flights(bundled("gemini.csv")))


def assert_readable_png(path):
    """A PNG of a reasonable size with something drawn on it."""
    image = imread(path)
    height, width = image.shape[:2]
    assert height >= 300 and width >= 400, (path.name, image.shape)
    ink = (image[..., :3] < 0.9).any(axis=-1).mean()  # share of pixels that are not white
    assert 0.01 < ink < 0.6, (path.name, ink)


def figures_in(text):
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)


def test_fit_report(gemini_fit, tmp_path):
    path = write_report(gemini_fit, tmp_path / "report", command="freeflight fit gemini.csv --model pitch-cubic")
    folder = path.parent
    names = {p.name for p in folder.iterdir()}
    flights = [f"fit_{i:02d}_{name}.png" for i, name in enumerate(gemini_fit.flights.names, start=1)]
    assert names == {"report.md", "fit.json", MARKER, "residuals.png", "moments.png", "convergence.png", *flights}
    text = path.read_text()
    assert text.startswith("# Fit report: `pitch-cubic`")
    assert "| C3 |" in text and "gemini.csv" in text and "--model pitch-cubic" in text
    assert sorted(figures_in(text)) == sorted(n for n in names if n.endswith(".png"))
    for name in names:
        if name.endswith(".png"):
            assert_readable_png(folder / name)
    assert "crossplot" not in text  # one channel: no crossplot


def test_two_channel_report_has_crossplots(tmp_path):
    result = ff.fit("tricyclic", tricyclic_flight())
    folder = write_report(result, tmp_path / "tricyclic").parent
    assert (folder / "crossplot_01_case1.png").is_file()
    assert "alpha against beta" in (folder / "report.md").read_text()
    assert_readable_png(folder / "crossplot_01_case1.png")
    assert_readable_png(folder / "fit_01_case1.png")


def _fake_prediction(model, flight):
    x = np.linspace(0.0, flight.x[-1], 50)
    return {"x": x, **{c: np.sin(x / 7 + i) for i, c in enumerate(model.channel_names)}}


def test_rolling_trim_crossplot_is_theta_against_psi():
    model = ff.models.get("rolling-trim")
    x = np.linspace(1.0, 60.0, 20)
    flight = ff.Flight("apollo", x, {"theta": 30 * np.sin(x / 7), "psi": 30 * np.cos(x / 7)})
    fake = types.SimpleNamespace(model=model, flights=ff.Flights([flight]),
                                 predict=lambda name: _fake_prediction(model, flight))
    ax = figure_crossplot(fake, "apollo").axes[0]
    assert ax.get_xlabel() == "psi (deg)" and ax.get_ylabel() == "theta (deg)"
    assert "theta against psi" in ax.get_title()


def test_density_profile_figure(tmp_path):
    x = np.linspace(0.0, 300.0, 25)
    flights = ff.Flights([ff.Flight(n, x, {"density": np.exp(-x / 270) * s}) for n, s in (("a", 1.0), ("b", 0.9))])
    fake = types.SimpleNamespace(model=ff.models.get("tricyclic-density"), flights=flights)
    figure = figure_profile(fake, "density", length_unit="m")
    ax = figure.axes[0]
    assert ax.get_xlabel() == "distance x (m)" and "density" in ax.get_ylabel()
    assert len(ax.lines) == 2
    figure.savefig(tmp_path / "profile.png")
    assert_readable_png(tmp_path / "profile.png")


def _diagnosis(fit):
    """A diagnosis with one finding whose refit halves run582's residuals (the records
    are real; the 'after' fit is the base fit with other residuals, enough to draw)."""
    halved = {name: {c: r / 2 if name == "run582" else r for c, r in channels.items()}
              for name, channels in fit.residuals.items()}
    after = dataclasses.replace(fit, residuals=halved, sd=0.9 * fit.sd, sd_history=(0.9 * fit.sd,))
    finding = ff.Finding(
        effect="flight-specific", target="run582", parameters={"C3[run582]": {"value": 0.0198, "stderr": 1.6e-4}},
        sd_before=fit.sd, sd_after=after.sd, p_value=2e-7, delta_bic=-26.7, holdout_gain=0.26, accepted=True,
        cause="run582 oscillates at a lower frequency than the other flights", before=fit, after=after,
        converged=True, label="C3[run582]")
    return ff.Diagnosis(base=fit, final=after, findings=(finding,), candidates=((finding,),), checks=(),
                        rule="the rule", alpha=0.01)


def test_diagnosis_report(gemini_fit, tmp_path):
    diagnosis = _diagnosis(gemini_fit)
    path = write_report(diagnosis, tmp_path / "diagnosis")
    text = path.read_text()
    folder = path.parent
    assert text.startswith("# Diagnosis report: `pitch-cubic`")
    assert "### Finding 1: flight-specific (run582)" in text and diagnosis.findings[0].cause in text
    assert "`C3[run582]` = 0.0198 ± 0.00016" in text
    assert "## Diagnosis in detail" in text and (folder / "diagnosis.json").is_file()
    assert "history of this fit was not recorded" in text  # a one-point history draws no figure
    assert not (folder / "convergence.png").exists()
    assert_readable_png(folder / "finding_1.png")
    assert set(figures_in(text)) == {p.name for p in folder.glob("*.png")}


def test_finding_figure_shows_before_and_after_on_one_scale(gemini_fit):
    finding = _diagnosis(gemini_fit).findings[0]
    figure = figure_finding(finding, 1)
    before, after = figure.axes[:2]
    assert before.get_ylim() == after.get_ylim()
    assert before.get_title(loc="left").startswith("before") and after.get_title(loc="left").startswith("after")
    assert after.get_xlabel() == "distance x (ft)" and after.get_ylabel() == "alpha residual (deg)"


def test_existing_report_needs_force_and_only_a_report_is_replaced(gemini_fit, tmp_path):
    folder = tmp_path / "report"
    write_report(gemini_fit, folder)
    (folder / "stale.png").write_bytes(b"old")
    with pytest.raises(ff.DataError, match="exists; pass --force"):
        write_report(gemini_fit, folder)
    assert (folder / "stale.png").exists()
    write_report(gemini_fit, folder, force=True)
    assert not (folder / "stale.png").exists() and (folder / "report.md").exists()

    other = tmp_path / "notes"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ff.DataError, match="not a freeflight report"):
        write_report(gemini_fit, other, force=True)
    assert (other / "notes.txt").read_text() == "keep me"

    empty = tmp_path / "empty"
    empty.mkdir()
    assert write_report(gemini_fit, empty).exists()  # an empty folder holds nothing to lose
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "notes", "report"]  # no temporaries


def test_report_never_replaces_the_folder_holding_the_input(gemini_fit, tmp_path):
    data = ff.write_flights(gemini_fit.flights, tmp_path / "gemini.csv")
    fit = dataclasses.replace(gemini_fit, problem=dataclasses.replace(gemini_fit.problem,
                                                                      flights=ff.read_flights(data)))
    (tmp_path / MARKER).write_text("")
    with pytest.raises(ff.DataError, match="holds the input data"):
        write_report(fit, tmp_path, force=True)
    assert data.exists()


def test_the_current_folder_is_never_the_report_folder(gemini_fit, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for target in (".", tmp_path, tmp_path.parent):
        with pytest.raises(ff.DataError, match="current folder"):
            write_report(gemini_fit, target, force=True)
    assert list(tmp_path.iterdir()) == []


def test_a_failure_while_writing_leaves_the_old_report_intact(gemini_fit, tmp_path, monkeypatch):
    folder = tmp_path / "report"
    write_report(gemini_fit, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr("freeflight._report.figure_residuals", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_report(gemini_fit, folder, force=True)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_a_fitted_motion_that_does_not_integrate_is_drawn_at_the_stations(gemini_fit, tmp_path, monkeypatch):
    """A fit that did not converge may end where the fine-grid motion fails; the report
    still draws what the fit holds (its values at the stations)."""
    def fails(self, flight, x=None, **kwargs):
        raise ff.SimulationError("simulate 'pitch-cubic': integration failed")

    monkeypatch.setattr(ff.FitResult, "predict", fails)
    from freeflight._report import figure_flight

    ax = figure_flight(gemini_fit, "run582").axes[0]
    fitted = ax.lines[0]
    np.testing.assert_array_equal(fitted.get_xdata(), gemini_fit.flights["run582"].x)
    np.testing.assert_array_equal(fitted.get_ydata(), gemini_fit.fitted["run582"]["alpha"])
    assert write_report(gemini_fit, tmp_path / "report").exists()
