"""Reports: ``report.md`` with PNG figures for a fit or a diagnosis.

`write_report(subject, directory)` writes, for a `FitResult` (or a diagnosis, whose
final fit it shows after its findings):

- ``fit_NN_<flight>.png``: each flight's measured angles (points) and fitted motion
  (line, `FitResult.predict`) against distance, one panel per channel (the paper's
  Figs. 1a, 2, 5a);
- ``crossplot_NN_<flight>.png``: for two-channel models, the first channel against the
  second (alpha against beta, Figs. 1b, 5b; theta against psi for ``rolling-trim``,
  Fig. 7), equal scales;
- ``residuals.png``: measured - fitted against distance, all flights, one panel per
  channel, with the ± rms band;
- ``moments.png``: the static moment and the damping against angle, with their bands
  of one standard error (Figs. 2-3), where the model's roles name them and the fit
  shares them between flights;
- ``convergence.png``: the standard deviation at every iteration, log scale;
- ``profile_<name>.png``: a known profile along the path (e.g. ``density``) where the
  model uses one;
- ``finding_N.png``: for each diagnosis finding, the residuals before and after it.

Figures are drawn on `matplotlib.figure.Figure` objects with the Agg canvas, never
through pyplot, so writing a report changes no global matplotlib state (a notebook
keeps its backend) and works on a machine without a display.

The folder is built beside its destination and renamed into place, so a crash never
leaves half a report. An existing report folder is replaced only with
``force=True``, and a folder that is not a freeflight report (no marker file) or that
holds the input data is never replaced.
"""

from __future__ import annotations

import datetime
import errno
import hashlib
import os
import pathlib
import re
import shutil
from collections.abc import Iterable

import numpy as np

from ._model import channel_unit

from ._errors import DataError
from ._io import check_output, clean_stale, dumps, temporary_name, write_text

__all__ = ["write_report", "check_report_folder"]

#: The file that marks a folder as a freeflight report (so ``force`` may replace it).
MARKER = ".freeflight-report"
#: Per-flight figures are drawn for at most this many flights (the residual figure
#: always shows every flight).
MAX_FLIGHT_FIGURES = 12
DPI = 110


# -- units and names ---------------------------------------------------------------------


def _with_unit(label: str, unit: str) -> str:
    return f"{label} ({unit})" if unit else label


def _safe(name: str, limit: int = 64) -> str:
    """A file-name-safe form of a flight or profile name: at most `limit` characters
    (a longer name is cut and keeps a hash of the whole, so names stay distinct)."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "flight"
    if len(safe) > limit:
        safe = f"{safe[:limit - 9]}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"
    return safe


# -- figures -----------------------------------------------------------------------------


def _new_figure(width=7.0, height=4.2):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def _colors(n):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _curve(result, flight: str) -> dict:
    """The fitted motion on a fine grid; where it does not integrate there (a fit that
    did not converge may end anywhere), the fitted values at the stations."""
    from ._errors import SimulationError

    try:
        return result.predict(flight)
    except SimulationError:
        record = result.flights[flight]
        return {"x": record.x, **result.fitted[flight]}


def figure_flight(result, flight: str, *, length_unit: str = "ft"):
    """Measured points and the fitted motion of one flight against distance."""
    model, record = result.model, result.flights[flight]
    curve = _curve(result, flight)
    channels = model.channel_names
    figure = _new_figure(7.0, 2.2 + 1.6 * len(channels))
    axes = figure.subplots(len(channels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, channel in zip(axes, channels):
        measured, fitted, label = record.columns[channel], curve[channel], channel
        if channel in model.periodic:  # a roll many turns on: both less the fitted uniform turning
            measured = np.interp(record.x, curve["x"], fitted) + result.residuals[flight][channel]
            trend = np.polyfit(curve["x"], fitted, 1)
            measured, fitted = measured - np.polyval(trend, record.x), fitted - np.polyval(trend, curve["x"])
            label = f"{channel} - {trend[0]:.4g} {channel_unit(model, channel)}/{length_unit} × x"
        ax.plot(curve["x"], fitted, color="C0", lw=1.4, label="fitted")
        ax.plot(record.x, measured, "o", ms=4, color="C3", mfc="none", mew=1.2, label="measured")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel(_with_unit(label, channel_unit(model, channel)))
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8, frameon=False, ncols=2)
    axes[-1].set_xlabel(_with_unit("distance x", length_unit))
    sd = result.sd_per_flight.get(flight, float("nan"))
    units = {channel_unit(model, c) for c in channels}
    unit = f" {units.pop()}".rstrip() if len(units) == 1 else ""
    what = "rms residual" if result.noise_model == "common" else "rms residual / sigma"
    figure.suptitle(f"{flight}: measured and fitted motion ({model.name}, {what} "
                    f"{sd:.3g}{unit if result.noise_model == 'common' else ''})", fontsize=11)
    return figure


def crossplot_channels(model) -> tuple[str, str] | None:
    """``(vertical, horizontal)`` of the angle crossplot: the two channels of a
    two-channel model (alpha vs beta), or theta against psi where a model measures
    both among others (the range's "yaw card" of `six-dof`); None otherwise."""
    if len(model.channel_names) == 2:
        return model.channel_names[0], model.channel_names[1]
    if {"theta", "psi"} <= set(model.channel_names):
        return "theta", "psi"
    return None


def figure_crossplot(result, flight: str):
    """One angle channel against the other for one flight (alpha vs beta, theta vs
    psi: `crossplot_channels`)."""
    model, record = result.model, result.flights[flight]
    vertical, horizontal = crossplot_channels(model)
    curve = _curve(result, flight)
    figure = _new_figure(5.2, 5.0)
    ax = figure.subplots()
    ax.plot(curve[horizontal], curve[vertical], color="C0", lw=1.2, label="fitted")
    ax.plot(record.columns[horizontal], record.columns[vertical], "o", ms=4, color="C3", mfc="none", mew=1.2,
            label="measured")
    ax.plot(curve[horizontal][:1], curve[vertical][:1], "k>", ms=7, label="x = 0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.axvline(0.0, color="0.6", lw=0.6)
    ax.set_xlabel(_with_unit(horizontal, channel_unit(model, horizontal)))
    ax.set_ylabel(_with_unit(vertical, channel_unit(model, vertical)))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False, loc="best")
    ax.set_title(f"{flight}: {vertical} against {horizontal}", fontsize=11)
    return figure


def _draw_residuals(axes, result, *, length_unit, highlight=None, band=True):
    """Residuals of every flight on `axes` (one per channel)."""
    model = result.model
    colors = _colors(len(result.flights))
    for ax, channel in zip(axes, model.channel_names):
        for color, record in zip(colors, result.flights):
            residual = result.residuals[record.name][channel]
            faded = highlight is not None and record.name != highlight
            ax.plot(record.x, residual, "o-", ms=3.5, lw=0.8, color=color, alpha=0.3 if faded else 1.0,
                    label=record.name)
        if band:
            sd = result.sd_per_channel[channel]
            for level in (sd, -sd):
                ax.axhline(level, color="0.4", lw=0.8, ls="--")
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_ylabel(_with_unit(f"{channel} residual", channel_unit(model, channel)))
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(_with_unit("distance x", length_unit))


def _legend(figure, axes, n):
    """One legend of the flights above the panels, where it hides no data."""
    if n <= 12:
        handles, labels = axes[0].get_legend_handles_labels()
        figure.legend(handles, labels, loc="outside lower center", fontsize=8, frameon=False, ncols=min(n, 6))


def figure_residuals(result, *, length_unit: str = "ft"):
    """Measured - fitted against distance for every flight, with the ± rms band."""
    channels = result.model.channel_names
    figure = _new_figure(7.0, 2.2 + 1.6 * len(channels))
    axes = figure.subplots(len(channels), 1, sharex=True, squeeze=False)[:, 0]
    _draw_residuals(axes, result, length_unit=length_unit)
    _legend(figure, axes, len(result.flights))
    figure.suptitle(f"Residuals (measured - fitted), {result.model.name}; dashed: ± rms of the channel",
                    fontsize=11)
    return figure


def _minor_label(value, _position) -> str:
    """Label the minor log ticks at 2, 3 and 5 times a power of ten only."""
    if value <= 0:
        return ""
    mantissa = round(value / 10 ** np.floor(np.log10(value)), 6)
    return f"{value:g}" if mantissa in (2, 3, 5) else ""


def figure_convergence(result, unit: str = "deg"):
    """The standard deviation of the fit at each iteration, log scale."""
    from matplotlib.ticker import FuncFormatter

    history = np.asarray(result.sd_history, dtype=float)
    figure = _new_figure(6.0, 3.8)
    ax = figure.subplots()
    ax.semilogy(np.arange(history.size), history, "o-", color="C0", lw=1.2, ms=4)
    for i, sd in enumerate(history):
        if i in (0, history.size - 1):
            ax.annotate(f"{sd:.4g}", (i, sd), textcoords="offset points", xytext=(7, -3), fontsize=8)
    for begin, why in result.refits:  # a refit from the solution: new weights or tolerances
        ax.axvline(begin - 0.5, color="0.5", lw=0.8, ls="--")
        ax.annotate("sigmas\nre-estimated" if why == "noise" else "integration\ntightened", (begin - 0.5, 0.0),
                    xycoords=("data", "axes fraction"), xytext=(3, 4), textcoords="offset points", fontsize=7,
                    color="0.35", va="bottom")
    ax.set_xlabel("iteration")
    ax.set_ylabel(_with_unit("standard deviation of the fit", unit) if result.noise_model == "common"
                  else "standard deviation of residual / sigma")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(_minor_label))
    ax.grid(alpha=0.3, which="both")
    state = "converged" if result.converged else f"NOT converged ({result.status})"
    ax.set_title(f"Convergence: {result.iterations} iteration(s), {state}", fontsize=11)
    return figure


def figure_moments(result, curves, *, length_unit: str = "ft"):
    """The static moment and the damping against angle (the paper's Figs. 2-3), each
    with its band of one standard error (`freeflight._curves.moment_curves`)."""
    figure = _new_figure(5.2 * len(curves), 3.9)
    axes = np.atleast_1d(figure.subplots(1, len(curves)))
    titles = {"static": "Static moment", "damping": "Damping"}
    for ax, (name, curve) in zip(axes, curves.items()):
        finite = np.isfinite(curve.stderr)
        ax.fill_between(curve.alpha[finite], (curve.value - curve.stderr)[finite], (curve.value + curve.stderr)[finite],
                        color="C0", alpha=0.25, lw=0, label="± 1 standard error")
        ax.plot(curve.alpha, curve.value, color="C0", lw=1.4, label="fit")
        ax.axhline(0.0, color="0.5", lw=0.8)
        unit = "deg/" + length_unit + "^2" if name == "static" else "1/" + length_unit
        ax.set_xlabel("angle (deg)")
        ax.set_ylabel(_with_unit(curve.label, unit))
        ax.set_title(f"{titles[name]}, {result.model.name}", fontsize=11)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return figure


def figure_mach(result, curves):
    """Range models: the drag and each coefficient with a Mach law against Mach
    number over the Mach numbers flown, with the band of one standard error
    (`freeflight._curves.mach_curves`)."""
    figure = _new_figure(5.2 * len(curves), 3.9)
    axes = np.atleast_1d(figure.subplots(1, len(curves)))
    for ax, (name, curve) in zip(axes, curves.items()):
        ax.fill_between(curve.mach, curve.value - curve.stderr, curve.value + curve.stderr, color="C0", alpha=0.25,
                        lw=0, label="± 1 standard error")
        ax.plot(curve.mach, curve.value, color="C0", lw=1.4, label="fit")
        ax.set_xlabel("Mach number")
        unit = result.model.units.get(name, "") or result.model.units.get(f"{name}_1", "")
        ax.set_ylabel(_with_unit(name, "" if unit == "1" else unit))
        ax.set_title(f"{curve.label}\n{result.model.name}, over the Mach numbers flown", fontsize=9)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return figure


def figure_profile(result, name: str, *, length_unit: str = "ft"):
    """A known profile (e.g. density) along the path, every flight."""
    figure = _new_figure(6.5, 3.8)
    ax = figure.subplots()
    for color, record in zip(_colors(len(result.flights)), result.flights):
        x, values = record.profile(name)
        ax.plot(x, values, "o-", ms=3, lw=1.0, color=color, label=record.name)
    unit = result.model.units.get(name, "")
    ax.set_ylabel(_with_unit(name, unit or ("ratio to the reference density" if name == "density" else "")))
    ax.set_xlabel(_with_unit("distance x", length_unit))
    ax.grid(alpha=0.3)
    if len(result.flights) <= 12:
        ax.legend(fontsize=8, frameon=False)
    ax.set_title(f"Known profile '{name}' along the path (as given in the data)", fontsize=11)
    return figure


def figure_finding(finding, index: int, *, length_unit: str = "ft"):
    """The residuals before and after a diagnosis finding, on the same scale."""
    before, after = finding.before, finding.after
    channels = before.model.channel_names
    rows = [("before", before)] + ([("after", after)] if after is not None else [])
    figure = _new_figure(7.0 + 2.5 * (len(channels) - 1), 1.2 + 2.3 * len(rows))
    axes = figure.subplots(len(rows), len(channels), sharex=True, sharey=True, squeeze=False)
    target = finding.target if finding.target in before.flights else None
    for (label, fit), row in zip(rows, axes):
        _draw_residuals(list(row), fit, length_unit=length_unit, highlight=target, band=False)
        for ax, channel in zip(row, channels):
            ax.set_title(f"{label}: {fit.model.name}, sd {fit.sd:.4g}", fontsize=9, loc="left")
            ax.set_ylabel(_with_unit(f"{channel} residual", channel_unit(fit.model, channel)))
    for ax in axes[:-1].ravel():
        ax.set_xlabel("")
    _legend(figure, axes[0], len(before.flights))
    what = finding.effect + (f" ({finding.target})" if finding.target else "")
    figure.suptitle(f"Finding {index}: {what}, residuals before and after", fontsize=11)
    return figure


def _save(figure, path: pathlib.Path) -> pathlib.Path:
    figure.savefig(path, format="png", dpi=DPI)
    return path


# -- the folder --------------------------------------------------------------------------


def _inside(path: pathlib.Path, folder: pathlib.Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def check_report_folder(directory, *, force: bool = False, inputs: Iterable = (),
                        label: str = "report folder") -> pathlib.Path:
    """Check that a report can be written to `directory` (before any long work, and
    again when it is written).

    **Arguments:** `directory`: the report folder; `force`: allow replacing an existing
    freeflight report there; `inputs`: input data files that must survive; `label`:
    how messages name the folder (the CLI says ``--report``).

    **Returns:** the folder as a `pathlib.Path`. Raises `DataError` when the folder
    exists and is not empty and `force` is not given, when it is not a freeflight
    report folder, when it holds (or is) an input file or the current folder, or when
    its parent folder does not exist or does not accept new files (`check_output`).
    """
    if directory is not None and str(os.fspath(directory)).strip():
        for source in inputs:
            if source is not None and _inside(pathlib.Path(source), pathlib.Path(directory)):
                raise DataError(f"{label} {directory} holds the input data {source}; choose another folder")
    folder = check_output(directory, label=label, folder=True, how="--force (force=True)")
    if _inside(pathlib.Path.cwd(), folder):  # the folder is replaced as a whole: not under our feet
        raise DataError(f"{label} {folder} is (or holds) the current folder; choose a folder of its own")
    if folder.is_dir() and any(folder.iterdir()):
        if not (folder / MARKER).exists():
            raise DataError(f"{label} {folder} exists and is not a freeflight report; refusing to replace it")
        if not force:
            raise DataError(f"{label} {folder} exists; pass --force (force=True) to replace it")
    return folder


def _fits_of(subject):
    """``(fit to draw, diagnosis or None)``."""
    if hasattr(subject, "findings") and hasattr(subject, "final"):
        return subject.final, subject
    return subject, None


def _source_of(fit):
    return getattr(fit.flights, "source", None)


def write_report(subject, directory, *, force: bool = False, source=None, length_unit: str = "ft",
                 command: str | None = None, coefficients=None, intervals=None) -> pathlib.Path:
    """Write ``report.md`` and its PNG figures for a fit or a diagnosis.

    **Arguments:**

    - `subject`: a `FitResult`, or a diagnosis (an object with ``base``, ``final``,
      ``findings`` and ``summary()``, as `freeflight.diagnose` returns).
    - `directory`: the report folder (created; see `check_report_folder`).
    - `force`: replace an existing freeflight report folder.
    - `source`: the data file to name in the report (default: where the flights were
      read from).
    - `length_unit`: the unit of the stations x, for axis labels (default ``"ft"``).
    - `command`: the command line that produced the report, quoted in it.
    - `coefficients`: a `CoefficientTable` of the (final) fit to add (``--reference``).
    - `intervals`: profile `Intervals` of the (final) fit to add, with their figure
      ``profiles.png`` (``--intervals profile``).

    **Returns:** the (absolute) path of ``report.md``.
    """
    fit, diagnosis = _fits_of(subject)
    source = source if source is not None else _source_of(fit)
    folder = check_report_folder(directory, force=force, inputs=[source, _source_of(fit)]).resolve()
    clean_stale(folder.parent)
    staging = folder.parent / temporary_name()
    staging.mkdir(mode=0o700)
    try:
        text = _compose(staging, fit, diagnosis, source=source, length_unit=length_unit, command=command)
        if coefficients is not None:
            text += "\n" + _demote(coefficients.summary()) + "\n"
        if intervals is not None:
            _save(intervals.figure(), staging / "profiles.png")
            text += ("\n" + _demote(intervals.summary()) + "\n\n![Likelihood profiles: profile t of each coefficient, "
                     "the linear approximation dashed](profiles.png)\n")
        write_text(staging / "report.md", text, label="report")
        payload = subject.to_dict()
        if coefficients is not None:
            payload["coefficients"] = coefficients.to_dict()
        if intervals is not None:
            payload["intervals"] = intervals.to_dict()
        write_text(staging / ("diagnosis.json" if diagnosis else "fit.json"), dumps(payload) + "\n", label="report")
        write_text(staging / MARKER, "written by freeflight; `--force` may replace this folder\n", label="report")
        _share(staging)
        check_report_folder(folder, force=force, inputs=[source, _source_of(fit)])  # again, now
        _publish(staging, folder, force)
    except OSError as exc:
        raise DataError(f"report folder {folder}: cannot write ({exc.strerror or exc})") from None
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return folder / "report.md"


def _share(folder: pathlib.Path) -> None:
    """Give the folder and its files the permissions a plain ``mkdir``/``open`` would
    (temporary files and folders are created private, 0o600/0o700)."""
    umask = os.umask(0)
    os.umask(umask)
    folder.chmod(0o777 & ~umask)
    for path in folder.iterdir():
        path.chmod(0o666 & ~umask)


def _publish(staging: pathlib.Path, folder: pathlib.Path, force: bool) -> None:
    """Move the finished `staging` folder to `folder`. A rename onto a missing or empty
    folder is atomic, and fails if the folder filled meanwhile (another run): that
    report is left alone unless `force`, which retires it first."""
    try:
        os.rename(staging, folder)
        return
    except OSError as exc:
        if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
            raise
        if not force:
            raise DataError(f"report folder {folder} was written by someone else while freeflight worked; "
                            "left alone (pass --force to replace it)") from None
    retired = folder.parent / temporary_name("old")
    os.rename(folder, retired)
    try:
        os.rename(staging, folder)
    except BaseException:
        os.rename(retired, folder)  # put the old report back
        raise
    shutil.rmtree(retired, ignore_errors=True)


def _compose(folder, fit, diagnosis, *, source, length_unit, command) -> str:
    """Draw every figure into `folder` and return the Markdown text."""
    subject_model = (diagnosis.base if diagnosis is not None else fit).model
    stamp = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    kind = "Diagnosis" if diagnosis is not None else "Fit"
    lines = [
        f"# {kind} report: `{subject_model.name}`",
        "",
        f"- data: `{source}`" if source else "- data: (not from a file)",
        f"- flights: {len(fit.flights)} ({', '.join(fit.flights.names)})",
        f"- written {stamp} by freeflight" + (f"; command: `{command}`" if command else ""),
        f"- distances in {length_unit}; residual = measured - fitted",
        "",
    ]
    if diagnosis is not None:
        lines += _findings_section(folder, diagnosis, length_unit)
        lines += ["## The final fit", ""]
    lines += [_demote(fit.summary(length_unit=length_unit)), ""]
    lines += _fit_figures(folder, fit, length_unit)
    if diagnosis is not None:
        lines += ["## Diagnosis in detail", "", _demote(diagnosis.summary()), ""]
    return "\n".join(lines) + "\n"


def _demote(markdown: str, levels: int = 1) -> str:
    """Markdown with every heading moved `levels` deeper (to nest it in the report)."""
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + levels) + " ", markdown, flags=re.MULTILINE)


def _findings_section(folder, diagnosis, length_unit) -> list[str]:
    base, final = diagnosis.base, diagnosis.final
    lines = ["## Findings", "",
             f"The fit of `{base.model.name}` left a standard deviation of {base.sd:.4g}; "
             f"after {len(diagnosis.findings)} finding(s) it is {final.sd:.4g}. "
             "The rule and every candidate tried are listed at the end.", ""]
    if not diagnosis.findings:
        lines += ["No extension of the model improved the fit significantly.", ""]
    for index, finding in enumerate(diagnosis.findings, start=1):
        what = finding.effect + (f" ({finding.target})" if finding.target else "")
        lines += [f"### Finding {index}: {what}", "", finding.cause, ""]
        for name, entry in finding.parameters.items():
            value, stderr = entry.get("value"), entry.get("stderr")
            shown = "?" if value is None else f"{value:.6g}"
            spread = "" if stderr is None else f" ± {stderr:.3g}"
            lines.append(f"- added `{name}` = {shown}{spread}")
        lines.append(f"- sd {finding.sd_before:.4g} before, {finding.sd_after:.4g} after")
        name = f"finding_{index}.png"
        _save(figure_finding(finding, index, length_unit=length_unit), folder / name)
        lines += ["", f"![Finding {index}: residuals before and after]({name})", ""]
    return lines


def _fit_figures(folder, fit, length_unit) -> list[str]:
    model = fit.model
    lines = ["### Measured and fitted motion", ""]
    shown = list(fit.flights)[:MAX_FLIGHT_FIGURES]
    if len(fit.flights) > len(shown):
        lines += [f"Showing the first {len(shown)} of {len(fit.flights)} flights.", ""]
    for i, record in enumerate(shown, start=1):
        name = f"fit_{i:02d}_{_safe(record.name)}.png"
        _save(figure_flight(fit, record.name, length_unit=length_unit), folder / name)
        lines += [f"![{record.name}: measured and fitted]({name})", ""]
    if crossplot_channels(model) is not None:
        vertical, horizontal = crossplot_channels(model)
        card = " (the yaw card)" if len(model.channel_names) > 2 else ""
        lines += [f"### Crossplot: {vertical} against {horizontal}{card}", ""]
        for i, record in enumerate(shown, start=1):
            name = f"crossplot_{i:02d}_{_safe(record.name)}.png"
            _save(figure_crossplot(fit, record.name), folder / name)
            lines += [f"![{record.name}: {vertical} against {horizontal}]({name})", ""]
    lines += ["### Residuals", ""]
    _save(figure_residuals(fit, length_unit=length_unit), folder / "residuals.png")
    lines += ["![Residuals against distance](residuals.png)", ""]
    from ._curves import mach_curves, moment_curves

    sections = (  # (title, what the band is, curves, their figure, its file)
        ("Static moment and damping against angle", "Over the range of measured angles, with a band of one "
         "standard error propagated from the covariance of the coefficients", moment_curves(fit),
         lambda curves: figure_moments(fit, curves, length_unit=length_unit), "moments.png"),
        ("Coefficients against Mach number", "Over the Mach numbers the shots flew (from the fitted motion), with "
         "a band of one standard error", mach_curves(fit), lambda curves: figure_mach(fit, curves), "mach.png"),
    )
    for title, band, curves, figure, file in sections:
        if curves:
            lines += [f"### {title}", "", f"{band}: " + "; ".join(c.label for c in curves.values()) + ".", ""]
            _save(figure(curves), folder / file)
            lines += [f"![{title}]({file})", ""]
    lines += ["### Convergence", ""]
    if len(fit.sd_history) > 1:
        units = {channel_unit(model, c) for c in model.channel_names}
        _save(figure_convergence(fit, units.pop() if len(units) == 1 else ""), folder / "convergence.png")
        lines += ["![Standard deviation per iteration](convergence.png)", ""]
    else:
        lines += [f"{fit.iterations} iteration(s) to sd {fit.sd:.4g} ({fit.status}); the history of "
                  "this fit was not recorded.", ""]
    for profile in model.profiles:
        name = f"profile_{_safe(profile)}.png"
        lines += [f"### Known profile: {profile}", ""]
        _save(figure_profile(fit, profile, length_unit=length_unit), folder / name)
        lines += [f"![{profile} along the path]({name})", ""]
    return lines
