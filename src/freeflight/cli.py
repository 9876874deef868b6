"""The ``freeflight`` command line: demo, fit, diagnose, simulate, models.

Usage (see ``docs/cli.md``)::

    freeflight demo [--out DIR] [--data DIR] [--force]
    freeflight fit DATA.csv [DATA.csv ...] --model NAME [--fix NAME=VALUE ...] [--per-flight NAME ...]
                   [--free NAME ...] [--guess NAME=VALUE ...] [--json OUT] [--report DIR]
                   [--force] [--quiet]
    freeflight diagnose DATA.csv [DATA.csv ...] --model NAME [same options]
    freeflight batch DATA.csv [DATA.csv ...] --model NAME [--fix NAME=VALUE ...] [--free NAME ...]
                     [--guess NAME=VALUE ...] [--json OUT] [--table OUT.csv] [--force] [--quiet]
    freeflight simulate --model NAME --set NAME=VALUE ... --stations N --length L
                        [--noise SD --seed S] [--flights K] --out data.csv
    freeflight models

Exit status: 0 success, 1 the fit did not converge (results are still written, with
``converged: false``), 2 bad input. Bad input (any `FreeflightError`: a file that
cannot be read, an unknown model or parameter, ...) prints one line
``freeflight: error: <message>`` to stderr and no traceback.

The iteration log and progress bar go to stderr (``--quiet`` silences them); results
(the summary tables) go to stdout, so ``freeflight fit ... > fit.md`` keeps a clean
Markdown file.

Data safety: outputs are written atomically; an output that would replace the input
data is refused; an existing output (``--json``, ``--out``, ``--report``) is replaced
only with ``--force``. Values given as ``NAME=VALUE`` are parsed with ``float()``,
never evaluated. ``--model path/to/file.py:Name`` imports that Python file, which
runs its code: load only files you trust.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import importlib.util
import math
import os
import pathlib
import re
import shlex
import sys
import time
import warnings
from collections.abc import Callable
from typing import NoReturn

from ._errors import FreeflightError, IdentifiabilityWarning, ModelError, ParameterError
from ._text import number

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT = 0, 1, 2
PROG = "freeflight"


# -- one-line errors -----------------------------------------------------------------------


class UsageError(FreeflightError):
    """A command line that cannot be parsed."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (raised, not printed and exited)."""

    def error(self, message):
        raise UsageError(f"{message} (see '{self.prog} --help')")


# -- parsing NAME=VALUE --------------------------------------------------------------------


#: A number as the command line accepts it: ASCII digits, optional sign, decimal point
#: and exponent; no ``_`` separators, no other scripts' digits, no inf or nan.
NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
INTEGER = re.compile(r"[+-]?[0-9]+")


def _number(text: str) -> float | None:
    """The finite number `text` spells (strictly, `NUMBER`), else None."""
    text = text.strip()
    if not NUMBER.fullmatch(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def _assignments(pairs, option: str) -> dict[str, float]:
    """``["C2=0", "alpha0[run575]=12.5"]`` -> ``{"C2": 0.0, ...}``: the value after the
    last ``=`` (so a flight named ``run=1`` is addressed as ``C3[run=1]=0.02``), parsed
    strictly (`NUMBER`), never evaluated."""
    values: dict[str, float] = {}
    for pair in pairs or ():
        name, equals, text = pair.rpartition("=")
        name = name.strip()
        if not equals or not name:
            raise ParameterError(f"{option} {pair!r}: expected NAME=VALUE")
        value = _number(text)
        if value is None:
            raise ParameterError(f"{option} {pair!r}: {text.strip()!r} is not a number "
                                 "(a finite one, ASCII digits, e.g. 0.0195 or -2e-5)")
        if name in values:
            raise ParameterError(f"{option}: {name!r} is given twice")
        values[name] = value
    return values


# -- models --------------------------------------------------------------------------------


def load_model(spec: str):
    """The model named `spec`: a catalog name, or ``path/to/file.py:Name`` (the `Model`
    called ``Name`` in that file; ``path/to/file.py`` alone when it defines exactly one).

    Loading a file runs its code (by design: that is how a user's model is defined).
    """
    from . import models
    from ._model import Model

    if spec in models.names():
        return models.get(spec)
    path, colon, name = spec.rpartition(":")
    if not (colon and path.endswith(".py")):
        path, name = (spec, "") if spec.endswith(".py") else ("", "")
    if not path:
        return models.get(spec)  # ModelError: unknown model, naming the catalog
    module = _import_file(pathlib.Path(path))
    found = {k: v for k, v in vars(module).items() if isinstance(v, Model)}
    if name:
        if name not in vars(module):
            raise ModelError(f"model file {path}: defines no {name!r}; models there: {', '.join(found) or 'none'}")
        if not isinstance(vars(module)[name], Model):
            raise ModelError(f"model file {path}: {name!r} is a {type(vars(module)[name]).__name__}, not a freeflight Model")
        return vars(module)[name]
    if len(found) != 1:
        raise ModelError(f"model file {path}: defines {len(found)} models ({', '.join(found) or 'none'}); "
                         f"name one as {path}:NAME")
    return next(iter(found.values()))


def _import_file(path: pathlib.Path):
    if not path.is_file():
        raise ModelError(f"model file {path}: no such file")
    # The same name in every process: the model's compiled programs are kept under it
    # (freeflight._compiled), so not Python's salted hash().
    module_name = f"freeflight_user_model_{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ModelError(f"model file {path}: cannot be imported")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses and pickling-free lookups need it
    try:
        spec.loader.exec_module(module)
    except SystemExit as exit_:  # a model file does not end the program
        del sys.modules[module_name]
        raise ModelError(f"model file {path}: calls sys.exit({exit_.code!r}) while being loaded") from None
    except Exception as error:  # the user's code: report it, in one line
        del sys.modules[module_name]
        if isinstance(error, FreeflightError):
            raise ModelError(f"model file {path}: {_one_line(error)}") from None
        raise ModelError(f"model file {path}: {type(error).__name__}: {_one_line(error)}") from None
    return module


# -- output paths --------------------------------------------------------------------------


def _check_output(path, option: str, args, inputs=()) -> pathlib.Path | None:
    """`freeflight._io.check_output` for ``--json``/``--out`` (None for ``-``, stdout)."""
    from ._io import check_output

    if path == "-":
        return None
    return check_output(path, label=option, inputs=inputs, replace=args.force, how="--force")


def _write_json(subject, args, table=None, intervals=None) -> None:
    from ._io import dumps, write_text

    payload = {**subject.to_dict(), "length_unit": args.length_unit}  # what L stands for in the units
    payload["provenance"] = {**payload["provenance"], "command": args.command_line}  # the options, as typed
    if table is not None:
        payload["coefficients"] = table.to_dict()
    if intervals is not None:
        payload["intervals"] = intervals.to_dict()
    text = dumps(payload) + "\n"
    if args.json == "-":
        _print(text, end="")
        return
    write_text(args.json, text, label="--json", inputs=_inputs(args), replace=args.force, how="--force")
    _announce(args, f"json: {args.json}")


def _print(text: str, **options) -> None:
    """Print results to stdout; a reader that went away (``| head``) ends the printing,
    not the run (the outputs are written before, and the exit status stays the fit's)."""
    try:
        print(text, flush=True, **options)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python flushes stdout again at exit
        os.close(devnull)


# -- progress and the iteration log --------------------------------------------------------


class IterationLog:
    """Prints the paper-style log (iteration, sd, largest relative correction)."""

    def __init__(self, stream, unit: str = "deg"):
        self.stream, self.unit, self.lines = stream, unit, 0

    def __call__(self, record) -> None:
        if self.lines == 0:
            print(f"{'iteration':>9}  {'sd (' + self.unit + ')' if self.unit else 'sd':>12}  "
                  "largest relative correction", file=self.stream)
        elif record.iteration == 0:
            print("  (restarted with another solver)", file=self.stream)
        correction = "" if record.iteration == 0 else number(record.max_relative_correction, 3)
        print(f"{record.iteration:>9}  {number(record.sd, 6):>12}  {correction}", file=self.stream, flush=True)
        self.lines += 1

    def replay(self, result, title: str) -> None:
        """Print a finished fit's log (diagnose gives its fits no live callback)."""
        print(title, file=self.stream)
        self.lines = 0
        for record in result.log:
            self(record)
        if not result.log:
            print(f"  sd {number(result.sd, 6)} after {result.iterations} iteration(s), {result.status} "
                  "(per-iteration log not recorded)", file=self.stream)


class ProgressBar:
    """A stderr progress bar (tqdm) for ``progress(done, total, label)`` callbacks.

    On a terminal tqdm redraws the bar in place; elsewhere (logs, pipes) each call
    writes one plain line with the same text (tqdm's carriage returns would pile up
    there). A call with a new `total` (the next round of the diagnosis), or a `done`
    below the last one, ends the bar and starts another; `label` is shown after it.
    """

    def __init__(self, stream):
        from tqdm import tqdm  # deferred: only a diagnosis with its bar shown needs it

        self.stream, self._tqdm = stream, tqdm
        self.terminal = bool(getattr(stream, "isatty", lambda: False)())
        self._bar = None  # the live tqdm bar (terminal only)
        self._total, self._done, self._started = 0, 0, 0.0

    def __call__(self, done: int, total: int, label: str = "") -> None:
        total = max(int(total), 1)
        done = min(max(int(done), 0), total)
        if total != self._total or done < self._done:
            self.close()
            self._total, self._started = total, time.monotonic()
            if self.terminal:
                self._bar = self._tqdm(total=total, file=self.stream, unit="fit", dynamic_ncols=True, leave=True)
        self._done = done
        if self._bar is None:
            elapsed = time.monotonic() - self._started
            line = self._tqdm.format_meter(done, total, elapsed, ascii=True, unit="fit", postfix=label or None)
            self.stream.write(line + "\n")
            self.stream.flush()
        else:
            self._bar.set_postfix_str(label, refresh=False)
            self._bar.update(done - self._bar.n)

    def close(self) -> None:
        """End the bar (on a terminal its last state stays on screen)."""
        if self._bar is not None:
            self._bar.close()
        self._bar, self._total, self._done = None, 0, 0


def _channel_unit(model) -> str:
    from ._report import channel_unit

    units = {channel_unit(model, c) for c in model.channel_names}
    return units.pop() if len(units) == 1 else ""


# -- commands ------------------------------------------------------------------------------


def _fit_options(args) -> dict:
    return {
        "fix": _assignments(args.fix, "--fix"),
        "per_flight": tuple(args.per_flight or ()),
        "free": tuple(args.free or ()),
        "guess": _assignments(args.guess, "--guess"),
        **_noise_options(args),
    }


def _noise_options(args) -> dict:
    """``noise`` and ``interpolation`` of ``--noise`` and ``--interpolation``."""
    from ._noise import KINDS

    given = list(args.noise or ())
    if len(given) == 1 and given[0] in KINDS:
        noise = given[0]
    elif any(g in KINDS for g in given):
        raise ParameterError(f"--noise {' '.join(given)}: give one noise model ({', '.join(KINDS)}) or sigmas "
                             "CHANNEL=SIGMA, not both")
    else:
        noise = _assignments(given, "--noise") or None
    interpolation = {}
    for pair in args.interpolation or ():
        name, equals, kind = pair.partition("=")
        if not equals or not name.strip():
            raise ParameterError(f"--interpolation {pair!r}: expected PROFILE=KIND")
        interpolation[name.strip()] = kind.strip()
    return {"noise": noise, "interpolation": interpolation or None}


def _inputs(args) -> list:
    """The data files no output may replace: every file of a fit of several, else ``args.data``."""
    return list(getattr(args, "inputs", None) or [args.data])


def _load_inputs(args, model=None):
    """The flights of ``args.data`` and the model of ``--model`` (`model`: loaded
    already), after every output has been checked."""
    from ._data import read_flights

    inputs = _inputs(args)
    if args.json is not None:  # every output is checked before any work
        _check_output(args.json, "--json", args, inputs)
    if args.report is not None:
        from ._io import same_file
        from ._report import check_report_folder

        check_report_folder(args.report, force=args.force, inputs=inputs, label="--report")
        if args.json not in (None, "-") and same_file(pathlib.Path(args.json).parent, args.report):
            from ._errors import DataError

            raise DataError(f"--json {args.json}: inside the --report folder, which is replaced as a whole")
    flights = read_flights(args.data, columns=_renames(args.columns))
    model = load_model(args.model) if model is None else model
    if getattr(args, "length_unit", "") is None:  # the model's own unit (SI range models: m), else ft
        args.length_unit = model.length_unit or "ft"
    return flights, model


def _renames(pairs) -> dict[str, str] | None:
    """``--columns AoA=alpha rho=density`` -> ``{"AoA": "alpha", ...}`` (None if not given)."""
    if not pairs:
        return None
    renames = {}
    for pair in pairs:
        old, equals, new = pair.partition("=")
        if not equals or not old.strip() or not new.strip():
            raise ParameterError(f"--columns {pair!r}: expected COLUMN=NAME")
        renames[old.strip()] = new.strip()
    return renames


def _reference(args):
    """The `Reference` of ``--reference NAME=VALUE ...``, or None (checked before the fit)."""
    if not args.reference:
        return None
    import dataclasses

    from ._coefficients import Reference

    values = _assignments(args.reference, "--reference")
    known = [f.name for f in dataclasses.fields(Reference)]
    unknown = [n for n in values if n not in known]
    missing = [n for n in ("rho", "S", "d", "Iy") if n not in values]
    if unknown or missing:
        raise ParameterError(f"--reference: {'unknown ' + ', '.join(unknown) if unknown else ''}"
                             f"{'; ' if unknown and missing else ''}{'missing ' + ', '.join(missing) if missing else ''}"
                             f"; give {', '.join(known)} (the first four required)")
    return Reference(**values)


def _coefficient_table(args, result):
    """The coefficient table of `result` for ``--reference``, or None."""
    if args.reference_quantities is None:
        return None
    from ._coefficients import coefficients

    try:
        return coefficients(result, args.reference_quantities, convention=args.convention)
    except FreeflightError as error:  # after the fit: its outputs are still written, without the table
        warnings.warn(f"no coefficient table: {_one_line(error)}", stacklevel=2)
        return None


def _write_outputs(args, subject, summary: str, table=None, intervals=None) -> None:
    """The outputs, then the summary on stdout (unless the JSON goes there); `table`:
    the coefficient table of ``--reference``, `intervals` the profile intervals of
    ``--intervals profile``, added to each."""
    for extra in (table, intervals):
        if extra is not None:
            summary = f"{summary}\n\n{extra.summary()}"
    if args.json is not None:  # first: the cheapest and the one scripts wait for
        _write_json(subject, args, table, intervals)
    if args.report is not None:
        from ._report import write_report

        path = write_report(subject, args.report, force=args.force, source=args.data,
                            length_unit=args.length_unit, command=args.command_line, coefficients=table,
                            intervals=intervals)
        _announce(args, f"report: {path}")
    if args.json != "-":
        _print(summary)


def _announce(args, text: str) -> None:
    if not args.quiet:
        print(text, file=sys.stderr, flush=True)


def _validate(model, flights, options) -> None:
    """Raise the input errors a fit would raise, before the (long) fit starts: data the
    model cannot use, unknown parameters or flights in --fix/--per-flight/--free/--guess."""
    from ._errors import DataError
    from ._problem import Problem

    try:
        problem = Problem.build(model, flights, fix=options["fix"], per_flight=options["per_flight"],
                                free=options["free"], noise=options["noise"],
                                interpolation=options["interpolation"])
    except DataError as error:  # name the file, as the loader's own messages do
        source = flights.source
        raise DataError(f"{source}: {error}" if source and source not in str(error) else str(error)) from None
    for name in options["guess"]:
        for resolved in problem.layout.resolve(name):
            if resolved in problem.layout.fixed:
                raise ParameterError(f"--guess {name!r}: {resolved} is fixed")


#: Where the outputs (``--json``, ``--report``, ``--table``) of a command on several
#: data files put each file's.
NAME_FIELD = "{name}"

#: The output options a command of several files writes per file.
OUTPUTS = ("json", "report", "table")


def _per_file(args) -> list[argparse.Namespace]:
    """The command of each data file of ``freeflight fit A.csv B.csv ...`` (or
    ``diagnose``, ``batch``): its own outputs (`OUTPUTS`; `NAME_FIELD` replaced by the
    file's name without its suffix: required with several files, as is a distinct name
    for each file)."""
    import copy

    paths = list(args.data)
    several = len(paths) > 1
    names = [pathlib.Path(path).stem for path in paths]
    given = {option: getattr(args, option) for option in OUTPUTS if getattr(args, option, None) is not None}
    if several:
        for option, value in given.items():
            if value == "-":
                raise ParameterError(f"--{option} -: one data file only; give a path with {NAME_FIELD} "
                                     f"(e.g. fits/{NAME_FIELD}.json) for {len(paths)} files")
            if NAME_FIELD not in value:
                example = {"json": f"fits/{NAME_FIELD}.json", "table": f"fits/{NAME_FIELD}.csv"}.get(
                    option, f"fits/{NAME_FIELD}")
                raise ParameterError(f"--{option} {value}: {len(paths)} data files need {NAME_FIELD} in the path, "
                                     f"replaced by each file's name (e.g. {example})")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice and given:
            raise ParameterError(f"data files of the same name ({', '.join(twice)}): their outputs would collide")
    jobs = []
    for i, (path, name) in enumerate(zip(paths, names)):
        job = copy.copy(args)
        job.data, job.inputs = path, paths
        job.label, job.first = (path if several else ""), i == 0  # for --timings
        for option, value in given.items():
            if value != "-":
                setattr(job, option, value.replace(NAME_FIELD, name))
        jobs.append(job)
    return jobs


def _each_file(args, prepare: Callable, one: Callable) -> int:
    """Run a command on each data file of `args` (`_per_file`), one after another in
    this process (the import and the compiled programs are paid once):
    ``prepare(job, model) -> (flights, options)`` reads and checks a file and its
    outputs, for every file before the first ``one(job, model, flights, options, read
    seconds) -> status`` runs. A file whose work fails is named and the next files go
    on; the status is the worst of the files'."""
    model = load_model(args.model)
    ready = []
    for job in _per_file(args):
        began = time.perf_counter()
        flights, options = prepare(job, model)
        ready.append((job, flights, options, time.perf_counter() - began))
    status = EXIT_OK
    for job, flights, options, read in ready:
        if job.label:
            _print(f"# {job.data}\n")
        try:
            status = max(status, one(job, model, flights, options, read))
        except FreeflightError as error:  # a failure of this file's work: the next files go on
            print(f"{PROG}: error: {job.data}: {_one_line(error)}", file=sys.stderr)
            status = EXIT_BAD_INPUT
    return status


def _fit_inputs(job, model):
    """The flights and fit options of one file of ``fit`` or ``diagnose``, checked as
    the fit would check them (`_validate`)."""
    flights, model = _load_inputs(job, model)
    options = _fit_options(job)
    _validate(model, flights, options)
    return flights, options


def command_fit(args) -> int:
    """``freeflight fit``: each data file fitted alone (`_each_file`)."""
    from ._fit import check_options

    check_options(args.solver, args.max_iterations)
    args.reference_quantities = _reference(args)
    return _each_file(args, _fit_inputs, _fit_file)


def _fit_file(args, model, flights, options, read: float) -> int:
    from ._fit import fit

    _announce(args, f"fitting {model.name} to {len(flights)} flight(s) from {args.data}")
    log = None if args.quiet else IterationLog(sys.stderr, _channel_unit(model))
    result = fit(model, flights, **options, solver=args.solver, max_iterations=args.max_iterations,
                 on_iteration=log)
    intervals = None
    if args.intervals == "profile" and result.converged:
        _announce(args, "profiles of the shared coefficients")
        intervals = result.intervals()
    began = time.perf_counter()
    _write_outputs(args, result, result.summary(length_unit=args.length_unit), _coefficient_table(args, result),
                   intervals)
    if args.timings:
        _print_timings(result.timings, read, time.perf_counter() - began, args.label, args.first)
    return EXIT_OK if result.converged else EXIT_NOT_CONVERGED


def _print_timings(timings, read: float, outputs: float, label: str = "", imported: bool = True) -> None:
    """``--timings``: where the command's time went, on stderr (seconds; ``read``:
    the file read and checked by the command and by the fit; `label`: which file of
    several; `imported`: the import counts here, at the first of them)."""
    import freeflight

    spent = {"import": freeflight._IMPORT_SECONDS} if imported else {}
    spent.update({**timings, "outputs": outputs})
    spent["read"] = read + timings.get("read", 0.0)
    total = time.perf_counter() - freeflight._IMPORT_BEGAN
    parts = ", ".join(f"{phase} {seconds:.3g}" for phase, seconds in spent.items())
    print(f"{PROG}: timings (s){' of ' + label if label else ''}: {parts}; total {total:.3g} from the start of the "
          "import", file=sys.stderr)


def _diagnose(args, model, flights, options):
    import freeflight

    if not hasattr(freeflight, "diagnose"):
        raise ModelError("diagnosis is not available in this installation (freeflight.diagnose is missing)")
    bar = None if args.quiet else ProgressBar(sys.stderr)
    try:
        diagnosis = freeflight.diagnose(model, flights, **options, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        log = IterationLog(sys.stderr, _channel_unit(model))
        log.replay(diagnosis.base, f"fit of {diagnosis.base.model.name} (before diagnosis):")
        if diagnosis.final is not diagnosis.base:
            log.replay(diagnosis.final, f"final fit of {diagnosis.final.model.name}:")
    return diagnosis


def _diagnosis_status(diagnosis) -> int:
    converged = diagnosis.base.converged and diagnosis.final.converged
    return EXIT_OK if converged else EXIT_NOT_CONVERGED


def command_diagnose(args) -> int:
    """``freeflight diagnose``: each data file diagnosed alone (`_each_file`)."""
    from ._fit import check_options

    check_options("auto", args.max_iterations)
    args.reference_quantities = _reference(args)
    return _each_file(args, _fit_inputs, _diagnose_file)


def _diagnose_file(args, model, flights, options, read: float) -> int:
    _announce(args, f"diagnosing {model.name} on {len(flights)} flight(s) from {args.data}")
    diagnosis = _diagnose(args, model, flights, {**options, "max_iterations": args.max_iterations})
    _write_outputs(args, diagnosis, diagnosis.summary(), _coefficient_table(args, diagnosis.final))
    return _diagnosis_status(diagnosis)


def command_batch(args) -> int:
    """``freeflight batch``: every flight of each data file fitted alone (`fit_batch`),
    with a progress bar; several files as `_each_file` takes them."""
    return _each_file(args, _batch_inputs, _batch_file)


def _batch_inputs(job, model):
    """The flights and `fit_batch` options of one file of ``batch``, after its outputs
    are checked."""
    from ._data import read_flights
    from ._io import check_output

    inputs = _inputs(job)
    if job.json is not None:
        _check_output(job.json, "--json", job, inputs)
    if job.table is not None:
        check_output(job.table, label="--table", inputs=inputs, replace=job.force, how="--force")
    options = {"fix": _assignments(job.fix, "--fix"), "free": tuple(job.free or ()),
               "guess": _assignments(job.guess, "--guess") or None, **_noise_options(job)}
    return read_flights(job.data, columns=_renames(job.columns)), options


def _batch_file(args, model, flights, options, read: float) -> int:
    from ._batch import fit_batch
    from ._io import write_text

    inputs = _inputs(args)
    _announce(args, f"fitting {model.name} to each of {len(flights)} flight(s) from {args.data}")
    bar = None if args.quiet else ProgressBar(sys.stderr)
    try:
        result = fit_batch(model, flights, **options, max_iterations=args.max_iterations,
                           progress=None if bar is None else (lambda done, total: bar(done, total, "flights")))
    finally:
        if bar is not None:
            bar.close()
    if args.json is not None:
        _write_json(result, args)
    if args.table is not None:
        write_text(args.table, result.to_dataframe().to_csv(), label="--table", inputs=inputs, replace=args.force,
                   how="--force")
        _announce(args, f"table: {args.table}")
    if args.json != "-":
        _print(result.summary())
    return EXIT_OK if result.n_converged == len(result) else EXIT_NOT_CONVERGED


def command_demo(args) -> int:
    from ._data import read_flights
    from ._report import check_report_folder, write_report
    from .data import bundled

    source = bundled("gemini.csv")
    if args.data is not None:  # only write the bundled data, for the shell examples
        from ._io import check_output, write_text

        target = pathlib.Path(args.data) / "gemini.csv"
        check_output(target, label="--data", replace=args.force, how="--force")
        write_text(target, source.read_text(), label="--data", replace=args.force, how="--force")
        _announce(args, f"wrote the bundled data (four Gemini-like flights) to {target}")
        return EXIT_OK
    check_report_folder(args.out, force=args.force, inputs=[source], label="--out")
    flights = read_flights(source)
    _announce(args, f"freeflight demo: four Gemini-like flights ({source})\n"
                    "fitting pitch-cubic (Chapman & Kirk Eq. 2) and looking for what it gets wrong ...")
    model = load_model("pitch-cubic")
    diagnosis = _diagnose(args, model, flights, {})
    path = write_report(diagnosis, args.out, force=args.force, source=source, length_unit="ft",
                        command=args.command_line)
    _print(diagnosis.summary())
    _print(f"\nreport written to {path.resolve()}")
    return _diagnosis_status(diagnosis)


def command_simulate(args) -> int:
    from ._data import write_flights
    from ._parameters import split_name
    from ._synthesize import synthesize

    model = load_model(args.model)
    values, per_flight = {}, {}
    for name, value in _assignments(args.set, "--set").items():
        base, flight = split_name(name)  # C3[sim2]=0.019 sets one flight's value
        (per_flight.setdefault(flight, {}) if flight else values)[base] = value
    from ._io import check_output

    check_output(args.out, label="--out", replace=args.force, how="--force")
    flights = synthesize(model, values, stations=args.stations, length=args.length, flights=args.flights,
                         noise=args.noise, seed=args.seed, first=args.first, per_flight=per_flight or None)
    path = write_flights(flights, args.out, overwrite=args.force)
    _announce(args, f"wrote {len(flights)} flight(s) of {model.name} ({', '.join(flights.names)}), "
                    f"{args.stations} stations each, to {path}")
    return EXIT_OK


def command_models(args) -> int:
    from ._synthesize import describe_models

    print(describe_models())
    return EXIT_OK


# -- the parser ----------------------------------------------------------------------------


def _integer(text: str, least: int) -> int:
    if not INTEGER.fullmatch(text.strip()):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (ASCII digits)")
    value = int(text.strip())
    if value < least:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least {least}")
    return value


def _positive_int(text: str) -> int:
    return _integer(text, 1)


def _seed(text: str) -> int:
    return _integer(text, 0)


def _finite_float(text: str) -> float:
    value = _number(text)
    if value is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (a finite one, ASCII digits, e.g. 0.3 or 1e-3)")
    return value


def _add_inputs(parser, several: bool = False) -> None:
    """The data (`several`: one or more files), the model and the choices of
    unknowns: fit, diagnose and batch."""
    if several:
        parser.add_argument("data", metavar="DATA.csv", nargs="+",
                            help="long-format CSV data file(s) (see docs/cli.md); several are taken one after "
                            f"another, each alone, in this one process: put {NAME_FIELD} in the output paths")
    else:
        parser.add_argument("data", metavar="DATA.csv", help="long-format CSV data file (see docs/cli.md)")
    parser.add_argument("--model", required=True, metavar="NAME",
                        help="catalog model (see 'freeflight models') or path/to/file.py:Name (runs that file)")
    parser.add_argument("--fix", nargs="+", action="extend", metavar="NAME=VALUE",
                        help="hold a parameter fixed: C2=0 (every flight) or alpha0[run575]=12 (one flight)")
    parser.add_argument("--columns", nargs="+", action="extend", metavar="COLUMN=NAME",
                        help="rename data columns to the model's names: AoA=alpha rho=density")
    parser.add_argument("--free", nargs="+", action="extend", metavar="NAME",
                        help="fit a coefficient the model holds fixed by default (e.g. M of tricyclic)")
    parser.add_argument("--guess", nargs="+", action="extend", metavar="NAME=VALUE",
                        help="starting values: fitted beside the data-based start, the better fit kept")
    parser.add_argument("--noise", nargs="+", action="extend", metavar="MODEL|CHANNEL=SIGMA",
                        help="noise model: common (one sigma, estimated), per-channel (one per channel, maximum "
                        "likelihood), or known sigmas alpha=0.1 beta=0.2 (default: sigma_<channel> columns where "
                        "every channel has one, else common when the channels share one unit, per-channel when "
                        "their units differ; docs/noise.md)")
    parser.add_argument("--interpolation", nargs="+", action="extend", metavar="PROFILE=KIND",
                        help="interpolation of a known profile: cubic (default), linear or previous (held), "
                        "e.g. de=linear")


def _add_fit_arguments(parser, several: bool = False) -> None:
    _add_inputs(parser, several)
    parser.add_argument("--per-flight", nargs="+", action="extend", metavar="NAME",
                        help="coefficients each flight fits its own value of (C3), or one flight (C3[run582])")
    parser.add_argument("--reference", nargs="+", action="extend", metavar="NAME=VALUE",
                        help="reference quantities for the aerodynamic coefficient table (Cm_alpha, Cmq + "
                        "Cm_alpha-dot, trim, Magnus): rho= S= d= Iy= [m= Ix= V= lift_slope= drag_coefficient=], "
                        "in consistent units (see freeflight.Reference)")
    parser.add_argument("--convention", default="qd/2V", choices=("qd/2V", "qd/V"),
                        help="rate that non-dimensionalises damping and Magnus in the table (default qd/2V)")
    parser.add_argument("--length-unit", default=None, metavar="UNIT",
                        help="unit of the stations x, for report labels (default: the model's, m for the SI range "
                        "models six-dof and point-mass; else ft)")
    named = f"; {NAME_FIELD} in it: the data file's name" if several else ""
    parser.add_argument("--json", metavar="OUT", help="write the result as JSON (docs/json.md); - for stdout, instead "
                        f"of the summary{named}{f' (fits/{NAME_FIELD}.json)' if several else ''}")
    parser.add_argument("--report", metavar="DIR", help=f"write report.md with PNG figures to DIR{named}")
    parser.add_argument("--intervals", choices=("linear", "profile"), default="linear",
                        help="confidence intervals of the shared coefficients: linear (value +- t stderr, in the "
                        "table; default) or profile (likelihood profiles: a table, JSON 'intervals', and their "
                        "figure in the report)")
    _add_common(parser)


def _add_common(parser) -> None:
    parser.add_argument("--force", action="store_true", help="replace existing outputs")
    parser.add_argument("--quiet", action="store_true", help="no iteration log or progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Fit equations of motion to free-flight (ballistic-range) data "
                     "by differential corrections (Chapman & Kirk 1970), with JAX.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"freeflight {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    commands.required = True

    demo = commands.add_parser("demo", help="fit and diagnose bundled Gemini-like data, write a report")
    demo.add_argument("--out", default="freeflight-demo", metavar="DIR",
                      help="report folder (default ./freeflight-demo/)")
    demo.add_argument("--data", metavar="DIR", help="only write the bundled data, DIR/gemini.csv, and stop "
                      "(the file the shell examples of the README read)")
    _add_common(demo)
    demo.set_defaults(run=command_demo)

    fit = commands.add_parser("fit", help="fit a model to a data file (or to each of several)")
    _add_fit_arguments(fit, several=True)
    fit.add_argument("--max-iterations", type=_positive_int, default=100, metavar="N",
                     help="budget of differential corrections (default 100)")
    fit.add_argument("--solver", default="auto", choices=("auto", "levenberg-marquardt", "damped-gauss-newton", "gauss-newton"),
                     help="differential corrections: auto (Levenberg-Marquardt, then damped Gauss-Newton if "
                     "that fails; default), levenberg-marquardt, damped-gauss-newton or gauss-newton "
                     "(the paper's, undamped)")
    fit.add_argument("--timings", action="store_true",
                     help="print where the time went (import, reading, starting values, loading or tracing and "
                     "compiling the solve, solving, outputs) on stderr")
    fit.set_defaults(run=command_fit)

    diagnose = commands.add_parser("diagnose", help="fit, find what the model gets wrong, extend it (each of "
                                   "several files)")
    _add_fit_arguments(diagnose, several=True)
    diagnose.add_argument("--max-iterations", type=_positive_int, default=100, metavar="N",
                          help="budget of differential corrections of the base fit (default 100)")
    diagnose.set_defaults(run=command_diagnose)

    batch = commands.add_parser("batch", help="fit every flight of a file alone (fit_batch), many at once (each of "
                                "several files)")
    _add_inputs(batch, several=True)
    batch.add_argument("--max-iterations", type=_positive_int, default=100, metavar="N",
                       help="budget of differential corrections per flight (default 100)")
    batch.add_argument("--json", metavar="OUT", help="write the result as JSON (docs/json.md, batch); - for stdout")
    batch.add_argument("--table", metavar="OUT.csv", help="write one row per flight (status, values, stderr) as CSV")
    _add_common(batch)
    batch.set_defaults(run=command_batch, length_unit="ft")

    simulate = commands.add_parser("simulate", help="write synthetic flights in the data format")
    simulate.add_argument("--model", required=True, metavar="NAME", help="catalog model or path/to/file.py:Name")
    simulate.add_argument("--set", nargs="+", action="extend", metavar="NAME=VALUE", default=[],
                          help="coefficients, initial conditions, known constants (Ix_Iy=0.6) or a uniform "
                          "profile (density=1); NAME[simK]=VALUE for flight simK only")
    simulate.add_argument("--stations", type=_positive_int, required=True, metavar="N", help="stations per flight")
    simulate.add_argument("--length", type=_finite_float, required=True, metavar="L",
                          help="distance of the last station")
    simulate.add_argument("--first", type=_finite_float, default=0.0, metavar="X0",
                          help="distance of the first station (default 0)")
    simulate.add_argument("--noise", type=_finite_float, default=0.0, metavar="SD",
                          help="Gaussian noise added to every channel (default 0)")
    simulate.add_argument("--seed", type=_seed, default=0, metavar="S", help="noise seed (default 0)")
    simulate.add_argument("--flights", type=_positive_int, default=1, metavar="K", help="number of flights")
    simulate.add_argument("--out", required=True, metavar="data.csv", help="the CSV file to write")
    _add_common(simulate)
    simulate.set_defaults(run=command_simulate)

    listing = commands.add_parser("models", help="list the catalog models")
    listing.set_defaults(run=command_models, quiet=False)
    return parser


# -- entry point ---------------------------------------------------------------------------


def _show_warning_once(seen: set, stream) -> Callable:
    """A `warnings.showwarning` that prints each message once, on one line. Identifiability
    warnings are left to the result's summary (printed with it), where they belong to
    the fit they describe rather than to some intermediate refit."""

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, IdentifiabilityWarning):
            return
        text = _one_line(message)
        if text not in seen:
            seen.add(text)
            print(f"{PROG}: warning: {text}", file=stream, flush=True)

    return show


def main(argv: list[str] | None = None) -> int:
    """Run the command line `argv` (default ``sys.argv[1:]``) and return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except UsageError as error:
        print(f"{PROG}: error: {_one_line(error)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SystemExit as exit_:  # --help, --version
        return exit_.code if isinstance(exit_.code, int) else EXIT_OK
    args.command_line = shlex.join([PROG, *argv])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # library chatter (deprecations) is not the user's business
        warnings.simplefilter("always", UserWarning)  # freeflight's warnings, once each (below)
        warnings.showwarning = _show_warning_once(set(), sys.stderr)
        try:
            return args.run(args)
        except FreeflightError as error:
            print(f"{PROG}: error: {_one_line(error)}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted", file=sys.stderr)
            return 130


def entry() -> NoReturn:
    """The ``freeflight`` console script: `main`, then the process ends with its exit
    status. JAX's persistent compilation cache is on from ``import freeflight``
    (``$FREEFLIGHT_CACHE`` or ``~/.cache/freeflight/jax``; ``FREEFLIGHT_CACHE=off``
    disables it), so every run after the first skips most of the compilation of its
    fits.

    Two things a one-off process can skip, which a library imported into a user's
    session cannot (measured on a warm ``freeflight fit`` of the bundled data, 1.9 s
    without either):

    - the objects made by the import are frozen (``gc.freeze``): the garbage
      collector stops walking the ~140,000 objects of JAX and the libraries at each
      of its full collections during the fit (~0.15 s);
    - the process ends without the interpreter's teardown (``os._exit``, once JAX's
      pending effects are done and stdout and stderr are flushed): every output is
      written and closed by then, and the teardown (a last collection over the
      same objects, the backends' destructors) took ~0.15-0.25 s."""
    import jax  # imported already, with freeflight

    gc.freeze()
    status = main()
    jax.effects_barrier()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``freeflight fit ... | head``)
            pass
    os._exit(status)


if __name__ == "__main__":
    entry()
