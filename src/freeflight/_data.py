"""Flight data: `Flight`, `Flights`, and the tables they are read from and written to.

Data come in the *long layout*: one row per station, in a CSV file (the first line is
the header) or a pandas DataFrame. Two columns are required:

- ``flight``: the name of the flight the row belongs to (non-empty; no ``[``, ``]``,
  ``,``, control characters or surrounding spaces).
- ``x``: the station along the path (distance or time), finite and unique per flight.

`read_flights(source, flight="shot", x="range")` reads them from columns named
otherwise. Every other column is numeric and is kept as it is, uninterpreted: a
measured channel (``alpha``), the optional time ``t``, a per-flight constant
(``Ix_Iy``) or a profile along the path (``density``). A model decides later what each
one means.

Conventions:

- Column names in a file are stripped of surrounding spaces; those of the data columns
  must be Python identifiers other than ``flight`` and ``x``. A UTF-8 byte-order mark
  is accepted.
- A number is what Python's ``float()`` reads, limited to ASCII: digits 0-9, no ``_``
  separators (``5_0``, Arabic-Indic or full-width digits are refused).
- An empty cell, ``nan`` or ``NA`` (any case) means "not given at this station" and
  becomes NaN; ``x`` must always be given; infinite values are refused.
- Rows may come in any order and flights may be interleaved: the stations of each
  flight are sorted by ``x`` (stably), and flights keep the order in which they first
  appear. Reordering the rows of a file therefore never changes what is read.
- Every flight read has every column of the table; a column that a flight never gives
  is all NaN.
- `write_flights` writes each float as ``repr(float(v))`` and NaN as an empty cell,
  so reading a written file gives back every value bit for bit.

The *wide layout* (`read_flights(source, layout="wide")`) has one row per station ``x``
shared by the flights and a column ``NAME[FLIGHT]`` per channel or input of each flight
(``x, alpha[run575], alpha[run582]``); it is read into the long layout's rows (a
flight's stations are the rows where any of its columns is given) and checked alike.

Every problem raises `DataError` with a one-line message naming the file, flight,
row (the 1-based line number, header = line 1; for a DataFrame, the index label)
and/or column. A DataFrame is checked by `freeflight._frame` with the same rules.
"""
from __future__ import annotations

import collections.abc
import csv
import dataclasses
import hashlib
import io
import math
import os
import pathlib
import re
import sys
import types
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from ._errors import DataError
from ._io import check_output, write_text

__all__ = ["Flight", "Flights", "read_flights", "write_flights", "as_flights"]

_RESERVED = ("flight", "x")
_MISSING = ("", "na")  # lower-cased cell texts that mean "not given", besides what float() reads as NaN


def _name_problem(name) -> str | None:
    """Why `name` cannot be a flight name, or None when it can."""
    if not isinstance(name, str):
        return f"flight name must be a str, not {type(name).__name__}"
    if not name:
        return "empty flight name"
    if name != name.strip():
        return f"flight name {name!r} has leading or trailing spaces"
    bad = [c for c in "[]," if c in name] + [c for c in name if not c.isprintable()]
    if bad:
        return f"flight name {name!r} contains {bad[0]!r}"
    return None


def _frozen_array(values, what: str) -> np.ndarray:
    """A read-only 1-D float64 copy of `values`, refusing +/-inf."""
    try:
        arr = np.array(values, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise DataError(f"{what} is not numeric") from None
    if arr.ndim != 1:
        raise DataError(f"{what} must be 1-D, got shape {arr.shape}")
    if np.isinf(arr).any():
        raise DataError(f"{what} has an infinite value")
    arr.flags.writeable = False
    return arr


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Flight:
    """One flight: its stations `x` and the numeric columns measured or known there.

    **Arguments:**

    - `name`: the flight's name (see the module docstring for what is allowed).
    - `x`: stations along the path, finite and strictly increasing, shape ``(n,)``.
    - `columns`: every other column by name, each of shape ``(n,)``; NaN means "not
      given at this station". Names must be identifiers other than ``flight``/``x``.

    Arrays are stored as read-only float64 copies, `columns` as a read-only mapping
    that keeps the given order.
    """

    name: str
    x: np.ndarray
    columns: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        problem = _name_problem(self.name)
        if problem:
            raise DataError(problem)
        who = f"flight {self.name!r}"
        x = _frozen_array(self.x, f"{who}: x")
        if x.size == 0:
            raise DataError(f"{who} has no stations")
        if np.isnan(x).any():
            raise DataError(f"{who}: x has a NaN value")
        if (x[1:] <= x[:-1]).any():  # not np.diff, which can overflow
            i = int(np.argmax(x[1:] <= x[:-1]))
            a, b = x[i : i + 2].tolist()
            raise DataError(f"{who}: x is not strictly increasing ({a!r} then {b!r})")
        if not isinstance(self.columns, Mapping):
            raise DataError(f"{who}: columns must be a mapping, not {type(self.columns).__name__}")
        columns = {}
        for key, values in self.columns.items():
            if not isinstance(key, str) or not key.isidentifier() or key in _RESERVED:
                raise DataError(f"{who}: column name {key!r} is not an identifier other than flight, x")
            columns[key] = _frozen_array(values, f"{who}, column {key!r}")
            if columns[key].shape != x.shape:
                n = columns[key].size
                raise DataError(f"{who}, column {key!r}: {n} values for {x.size} stations")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "columns", types.MappingProxyType(columns))

    def __reduce__(self):  # a mappingproxy does not pickle; rebuild from a dict
        return (Flight, (self.name, self.x, dict(self.columns)))

    @property
    def n_stations(self) -> int:
        """The number of stations."""
        return int(self.x.size)

    @property
    def t(self) -> np.ndarray | None:
        """The time column ``t``, or None when the flight has none."""
        return self.columns.get("t")

    def channel(self, name: str) -> np.ndarray:
        """The column `name` (NaN where not given); DataError when absent."""
        try:
            return self.columns[name]
        except KeyError:
            raise DataError(f"flight {self.name!r} has no column {name!r}") from None

    def _given(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        values = self.channel(name)
        mask = ~np.isnan(values)
        return self.x[mask], values[mask]

    def is_constant(self, name: str) -> bool:
        """Whether column `name` is given at least once and equal wherever given."""
        _, values = self._given(name)
        return values.size > 0 and bool((values == values[0]).all())

    def constant(self, name: str) -> float:
        """The value of the per-flight constant `name`.

        **Returns:** the column's value; DataError when it is absent, never given, or
        not the same at every station where it is given.
        """
        x, values = self._given(name)
        who = f"flight {self.name!r}, column {name!r}"
        if values.size == 0:
            raise DataError(f"{who}: not given at any station")
        differ = np.flatnonzero(values != values[0])
        if differ.size:
            a, b = values[[0, differ[0]]].tolist()
            xa, xb = x[[0, differ[0]]].tolist()
            raise DataError(f"{who}: not constant ({a!r} at x = {xa!r}, {b!r} at x = {xb!r})")
        return float(values[0])

    def profile(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The profile `name` along the path.

        **Returns:** ``(x_knots, values)`` at the stations where the column is given;
        DataError when it is absent or given at fewer than 2 stations.
        """
        x, values = self._given(name)
        if values.size < 2:
            who = f"flight {self.name!r}, column {name!r}"
            raise DataError(f"{who}: profile given at {values.size} station(s), needs 2")
        return x, values

    def select(self, index) -> Flight:
        """The same flight at a subset of stations.

        **Arguments:** `index`: a boolean mask of length `n_stations`, or integer
        indices (any order; the result stays in x order).
        """
        try:
            keep = np.arange(self.n_stations)[index if isinstance(index, slice) else np.asarray(index)]
        except IndexError as exc:
            raise DataError(f"flight {self.name!r}: bad station index ({exc})") from None
        keep = np.sort(np.atleast_1d(keep))
        if (np.diff(keep) == 0).any():
            raise DataError(f"flight {self.name!r}: a station is selected twice")
        return Flight(self.name, self.x[keep], {k: v[keep] for k, v in self.columns.items()})

    def with_columns(self, **columns) -> Flight:
        """A copy with `columns` added or replaced; a scalar becomes a constant column."""
        new = dict(self.columns)
        for key, values in columns.items():
            new[key] = np.broadcast_to(values, self.n_stations) if np.ndim(values) == 0 else values
        return Flight(self.name, self.x, new)

    def replace(self, **changes) -> Flight:
        """A copy with fields (`name`, `x`, `columns`) replaced, validated anew."""
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        cols = " ".join(self.columns) or "none"
        return (f"Flight({self.name!r}, {self.n_stations} stations, "
                f"x {self.x[0]:g}..{self.x[-1]:g}, columns {cols})")


class Flights(collections.abc.Sequence):
    """An immutable, ordered set of flights with unique names.

    **Arguments:**

    - `flights`: the flights, at least one.
    - `source`: the file they were read from, if any; `write_flights` never writes
      over it. Flights derived with `select`, `without`, `map` or slicing keep it.
    - `sha256`: the SHA-256 of that file's bytes as read (`read_flights` sets it), for
      the provenance of results; kept with `source`.
    """

    def __init__(self, flights: Iterable[Flight], source: str | os.PathLike | None = None,
                 sha256: str | None = None):
        self._flights = tuple(flights)
        self._source = None if source is None else os.fspath(source)
        self._sha256 = sha256 if self._source is not None else None
        for i, flight in enumerate(self._flights):
            if not isinstance(flight, Flight):
                raise DataError(f"item {i} is not a Flight but {type(flight).__name__}")
        if not self._flights:
            raise DataError("no flights")
        self._by_name = {f.name: f for f in self._flights}
        if len(self._by_name) < len(self._flights):
            dup = next(n for i, n in enumerate(self.names) if n in self.names[:i])
            raise DataError(f"flight name {dup!r} appears twice")

    @property
    def names(self) -> tuple[str, ...]:
        """The flight names, in order."""
        return tuple(f.name for f in self._flights)

    @property
    def source(self) -> str | None:
        """The path the flights were read from, or None."""
        return self._source

    @property
    def sha256(self) -> str | None:
        """The SHA-256 (hex) of the file the flights were read from, as read, or None."""
        return self._sha256

    def __len__(self) -> int:
        return len(self._flights)

    def __iter__(self):
        return iter(self._flights)

    def __contains__(self, item) -> bool:  # a name or a Flight
        return item in self._by_name if isinstance(item, str) else item in self._flights

    def __getitem__(self, key):
        if isinstance(key, str):
            try:
                return self._by_name[key]
            except KeyError:
                raise DataError(f"no flight {key!r}; flights: {', '.join(self.names)}") from None
        if isinstance(key, slice):
            return Flights(self._flights[key], self._source, self._sha256)
        return self._flights[key]

    def select(self, names: Iterable[str]) -> Flights:
        """The flights called `names`, in that order; DataError on an unknown name."""
        names = [names] if isinstance(names, str) else list(names)
        return Flights([self[n] for n in names], self._source, self._sha256)

    def without(self, name: str) -> Flights:
        """All flights but `name`; DataError when there is no such flight."""
        self[name]
        return Flights([f for f in self._flights if f.name != name], self._source, self._sha256)

    def map(self, fn: Callable[[Flight], Flight]) -> Flights:
        """The flights with `fn` applied to each."""
        return Flights([fn(f) for f in self._flights], self._source, self._sha256)

    def __repr__(self) -> str:
        where = f", from {self._source}" if self._source else ""
        return f"Flights({len(self)} flight{'s' * (len(self) > 1)}: {', '.join(self.names)}{where})"


def _read_text(path: str) -> tuple[str, str]:
    """The decoded text of the file and the SHA-256 of its bytes, or DataError on an
    unreadable/binary/empty one."""
    try:
        raw = pathlib.Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise DataError(f"{path}: not a text CSV file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file") from None
    if not text.strip():
        raise DataError(f"{path}: file is empty")
    return text, hashlib.sha256(raw).hexdigest()


def _roles(flight, x) -> tuple[str, str]:
    """The names of the flight and station columns, checked."""
    if not (isinstance(flight, str) and isinstance(x, str) and flight and x and flight != x):
        raise DataError(f"read_flights: flight={flight!r} and x={x!r} must name two different columns")
    return flight, x


def _check_columns(names: list, flight: str, x: str, source: str) -> list[int]:
    """The positions of the data columns among `names`; DataError on a bad header.

    The flight and station columns must be present; every name must appear once; the
    data columns must be identifiers and not ``flight``/``x`` (the names they take
    in a `Flight`).
    """
    for required in (flight, x):
        if required not in names:
            shown = ", ".join(n if isinstance(n, str) and n.isprintable() else repr(n) for n in names)  # one line
            raise DataError(f"{source}: missing required column {required!r} (columns: {shown})")
    data = []
    for i, name in enumerate(names):
        if name in names[:i]:
            raise DataError(f"{source}: column {name!r} appears twice in the header")
        if name in (flight, x):
            continue
        if not isinstance(name, str) or not name.isidentifier():
            raise DataError(f"{source}: column {i + 1} name {name!r} is not an identifier")
        if name in _RESERVED:
            role = "flight names" if name == "flight" else "stations"
            column = flight if name == "flight" else x
            raise DataError(f"{source}: column {i + 1} name {name!r} is reserved ({role} are column {column!r})")
        data.append(i)
    return data


@dataclasses.dataclass(frozen=True)
class _Table:
    """Checked rows in the long layout, before they are grouped into flights.

    `flights` (a name per row), `x` (n,) and `values` (n, len(names)) are in source
    order; `labels` name each row in messages (line numbers of a file, index labels of
    a DataFrame), `labels_word` says what they are ("rows 5 and 9").
    """

    source: str
    names: list[str]
    flights: list[str]
    x: np.ndarray
    values: np.ndarray
    labels: list
    labels_word: str


def _parse_value(cell: str, where: str, *, required: bool = False) -> float:
    """The number in `cell`; NaN for an empty, ``nan`` or ``NA`` cell unless `required`.

    A number is what Python's ``float()`` reads, after surrounding whitespace is
    stripped, limited to ASCII: ``float()`` alone would also take ``5_0`` and
    Arabic-Indic or full-width digits.
    """
    text = cell.strip()
    try:
        value = float(text)
    except ValueError:
        if text.lower() not in _MISSING:
            raise DataError(f"{where}: {text[:40]!r} is not a number") from None
        value = math.nan
    else:
        if not text.isascii() or "_" in text:
            raise DataError(f"{where}: {text[:40]!r} is not a number (digits must be ASCII 0-9, without '_')")
        if math.isinf(value):
            raise DataError(f"{where}: infinite value {text[:40]!r}")
    if required and math.isnan(value):
        raise DataError(f"{where}: value is {'empty' if not text else repr(text)}; x must be given")
    return value


def _records(text: str, path: str):
    """The records of a CSV text: first its header (names stripped), then ``(line,
    fields)`` for each data row, lazily, so that a header's problem is reported
    before any row's. Blank lines are skipped; a row whose field count is not the
    header's, or malformed CSV, raises `DataError` naming the line (the 1-based line
    where the record starts: quoted fields may span lines)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    header, line = None, 1
    try:
        for fields in reader:
            if fields and header is None:
                header = [f.strip() for f in fields]
                yield header
            elif fields:
                if len(fields) != len(header):
                    raise DataError(f"{path}, row {line}: {len(fields)} fields, header has {len(header)}")
                yield line, fields
            line = reader.line_num + 1
    except csv.Error as exc:
        raise DataError(f"{path}, row {line}: malformed CSV ({exc})") from None


def _parse_csv(text: str, path: str, flight: str, x: str) -> _Table:
    """The rows of a CSV text, checked in file order, as a `_Table`.

    The stdlib `csv` module splits the records, not `pandas.read_csv`: pandas pads a
    row with too few fields with empty cells (pandas-dev/pandas#9729, open since
    2015), reads a blank line like a row of empty cells, fails on blank lines before
    the header, and keeps no line numbers, while every check here names the line.
    """
    names: list[str] = []
    flights: list[str] = []
    stations: list[float] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    records = _records(text, path)
    header = next(records, None)
    if header is not None:
        data = _check_columns(header, flight, x, path)
        names = [header[i] for i in data]
        iflight, ix = header.index(flight), header.index(x)
    for line, fields in records:
        where = f"{path}, row {line}"
        name = fields[iflight].strip()
        problem = _name_problem(name)
        if problem:
            raise DataError(f"{where}, column {flight!r}: {problem}")
        stations.append(_parse_value(fields[ix], f"{where}, column {x!r}", required=True))
        rows.append([_parse_value(fields[i], f"{where}, column {header[i]!r}") for i in data])
        flights.append(name)
        lines.append(line)
    if not flights:
        raise DataError(f"{path}: no data rows (header only)")
    values = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    return _Table(path, names, flights, np.array(stations, dtype=np.float64), values, lines, "rows")


def _assemble(table: _Table) -> list[Flight]:
    """The flights of `table`, in order of first appearance, stations sorted by x.

    The sort is stable, so equal stations keep source order for the message.
    """
    first: dict[str, int] = {}
    codes = np.array([first.setdefault(name, len(first)) for name in table.flights], dtype=np.intp)
    order = np.argsort(table.x, kind="stable")
    order = order[np.argsort(codes[order], kind="stable")]
    codes, x = codes[order], table.x[order]
    twice = (codes[1:] == codes[:-1]) & (x[1:] == x[:-1])
    if twice.any():
        i = int(np.argmax(twice))
        a, b = table.labels[order[i]], table.labels[order[i + 1]]
        name = table.flights[order[i]]
        where = f"{table.source}, flight {name!r}: station x = {float(x[i + 1])!r}"
        raise DataError(f"{where} appears twice ({table.labels_word} {a} and {b})")
    values = table.values[order]
    bounds = np.flatnonzero(np.diff(codes)) + 1
    flights = []
    for name, rows in zip(first, np.split(np.arange(codes.size), bounds)):
        try:
            flights.append(Flight(name, x[rows], dict(zip(table.names, values[rows].T))))
        except DataError as exc:  # not expected after the checks above, but name the source
            raise DataError(f"{table.source}: {exc}") from None
    return flights


def _is_dataframe(obj) -> bool:
    pandas = sys.modules.get("pandas")  # a DataFrame means pandas is imported: never import it here
    return pandas is not None and isinstance(obj, pandas.DataFrame)


def read_flights(source, *, flight: str = "flight", x: str = "x", columns: Mapping[str, str] | None = None,
                 layout: str = "long") -> Flights:
    """Read flights from a CSV file or a pandas DataFrame, in the long or the wide layout.

    Long (the default): one row per station, a column naming the flight, a column
    with the station, and every other column a numeric channel or known input (see
    the module docstring). Wide (``layout="wide"``): one row per station `x` shared by
    the flights, and a column ``NAME[FLIGHT]`` for each channel or input of each
    flight (``x, alpha[run575], alpha[run582], beta[run575]``; in a DataFrame also a
    two-level column index ``(NAME, FLIGHT)``); a flight's stations are the rows where
    any of its columns is given. The same checks and messages as the long layout.

    **Arguments:**

    - `source`: the path of a CSV file, or a `pandas.DataFrame` (its columns are
      used, its index only names rows in messages).
    - `flight`, `x`: the names of the flight and station columns, when they are not
      ``flight`` and ``x``: ``read_flights(df, flight="shot", x="range")``. They
      become `Flight.name` and `Flight.x`; every other column keeps its name.
    - `columns`: ``{column in the data: name}`` for the channel and input columns
      whose names are not the model's: ``columns={"AoA": "alpha", "rho": "density"}``.
      A column it names must exist, and no two may end with one name. In the wide
      layout it renames the NAME part (``{"AoA": "alpha"}`` for ``AoA[run575]``).
    - `layout`: ``"long"`` or ``"wide"``; `flight` has no role in the wide layout.

    **Returns:** the `Flights`, in order of first appearance, with `source` = the path
    (None for a DataFrame).
    """
    flight, x = _roles(flight, x)
    if layout not in ("long", "wide"):
        raise DataError(f"read_flights: layout={layout!r}; expected 'long' or 'wide'")
    if columns is not None:
        return _renamed(read_flights(source, flight=flight, x=x, layout=layout), columns)
    if _is_dataframe(source):
        from ._frame import frame_columns, frame_wide

        if layout == "wide":
            header, stations, values, labels = frame_wide(source, x)
            return Flights(_assemble(_long_of_wide("DataFrame", header, stations, values, labels, "index")))
        names, flights, stations, values, labels = frame_columns(source, flight, x)
        return Flights(_assemble(_Table("DataFrame", names, flights, stations, values, labels, "index")))
    if not isinstance(source, (str, os.PathLike)):
        raise DataError(f"read_flights: cannot read a {type(source).__name__}; pass a path or a pandas DataFrame")
    path = os.fspath(source)
    if not isinstance(path, str):
        raise DataError(f"read_flights: cannot read a {type(path).__name__} path; pass a str or pathlib.Path")
    text, digest = _read_text(path)
    table = _parse_wide_csv(text, path, x) if layout == "wide" else _parse_csv(text, path, flight, x)
    return Flights(_assemble(table), source=path, sha256=digest)


_WIDE_NAME = re.compile(r"^(.*)\[(.*)\]$")


def _parse_wide_csv(text: str, path: str, x: str) -> _Table:
    """The wide layout's CSV text as the long layout's `_Table`: the rows read (`_records`),
    then each ``NAME[FLIGHT]`` column's given values made rows (`_long_of_wide`)."""
    records = _records(text, path)
    header, rows, lines = next(records, None), [], []
    if header is not None and x not in header:
        raise DataError(f"{path}: missing required column {x!r} (columns: {', '.join(header)})")
    for line, fields in records:
        rows.append([_parse_value(cell, f"{path}, row {line}, column {name!r}", required=name == x)
                     for name, cell in zip(header, fields)])
        lines.append(line)
    if not rows:
        raise DataError(f"{path}: no data rows" + (" (header only)" if header else ""))
    values = np.array(rows, dtype=np.float64)
    ix = header.index(x)
    others = [i for i in range(len(header)) if i != ix]
    return _long_of_wide(path, [header[i] for i in others], values[:, ix], values[:, others], lines, "rows")


def _long_of_wide(source, header, stations, values, labels, word) -> _Table:
    """The long-layout `_Table` of a wide table: `header` the ``NAME[FLIGHT]`` column
    names, `stations` ``(n,)``, `values` ``(n, len(header))``; a flight's rows are
    the stations where any of its columns is given."""
    if not header:
        raise DataError(f"{source}: no NAME[FLIGHT] columns besides the stations (the wide layout)")
    pairs = []
    for i, column in enumerate(header):
        match = _WIDE_NAME.match(column) if isinstance(column, str) else None
        if match is None:
            raise DataError(f"{source}: column {i + 1} name {column!r} is not NAME[FLIGHT] (the wide layout)")
        name, flight = match.groups()
        problem = _name_problem(flight)
        if problem:
            raise DataError(f"{source}: column {column!r}: {problem}")
        if (name, flight) in pairs:
            raise DataError(f"{source}: column {column!r} appears twice in the header")
        pairs.append((name, flight))
    names = list(dict.fromkeys(name for name, _ in pairs))
    for name in names:  # the NAMEs are data-column names of the long layout
        if not name.isidentifier() or name in _RESERVED:
            raise DataError(f"{source}: columns {name}[...]: {name!r} is not an identifier other than flight and x")
    flights, x, rows, row_labels = [], [], [], []
    for flight in dict.fromkeys(f for _, f in pairs):
        block = np.full((len(stations), len(names)), np.nan)
        for k, (name, f) in enumerate(pairs):
            if f == flight:
                block[:, names.index(name)] = values[:, k]
        given = np.flatnonzero(~np.all(np.isnan(block), axis=1))
        flights += [flight] * given.size
        x.append(stations[given])
        rows.append(block[given])
        row_labels += [labels[g] for g in given]
    return _Table(source, names, flights, np.concatenate(x), np.concatenate(rows), row_labels, word)


def _renamed(flights: Flights, columns) -> Flights:
    """`flights` with the columns renamed by `columns` (``{old: new}``), checked."""
    if not isinstance(columns, Mapping) or not all(isinstance(k, str) and isinstance(v, str) and v
                                                  for k, v in columns.items()):
        raise DataError(f"read_flights: columns must map column names to names, got {columns!r}")
    where = flights.source or "DataFrame"
    present = list(dict.fromkeys(c for f in flights for c in f.columns))
    missing = [c for c in columns if c not in present]
    if missing:
        raise DataError(f"{where}: columns= names {', '.join(map(repr, missing))}, not in the data; "
                        f"columns: {', '.join(present)}")
    final = [columns.get(c, c) for c in present]
    twice = sorted({n for n in final if final.count(n) > 1})
    if twice or any(n in ("flight", "x") for n in columns.values()):
        raise DataError(f"{where}: columns= gives two columns the name {', '.join(map(repr, twice or ['flight/x']))}")
    return Flights([Flight(f.name, f.x, {columns.get(c, c): v for c, v in f.columns.items()}) for f in flights],
                   flights.source, flights.sha256)


def _cell(value: float) -> str:
    """The text of a value: ``repr`` round-trips every float exactly; NaN is empty."""
    return "" if math.isnan(value) else repr(float(value))


def write_flights(
    flights: Flights | Iterable[Flight], path: str | os.PathLike, *, overwrite: bool = False
) -> pathlib.Path:
    """Write flights to a long-format CSV file that `read_flights` reads back exactly.

    Columns are the union over flights in order of first appearance; a flight lacking
    a column writes empty cells there. The file is written to a temporary file in the
    same directory and then moved into place, so it is never left half-written.

    **Arguments:**

    - `flights`: a `Flights`, a `Flight`, or an iterable of `Flight`.
    - `path`: the file to write.
    - `overwrite`: replace an existing file. The file the flights were read from
      (`Flights.source`) is never written over.

    **Returns:** the path written, as a `pathlib.Path`.
    """
    if not isinstance(flights, Flights):
        flights = Flights([flights] if isinstance(flights, Flight) else flights)
    label = "write_flights"
    check_output(path, label=label, inputs=[flights.source], replace=overwrite)  # before the work
    names = list(dict.fromkeys(k for f in flights for k in f.columns))
    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["flight", "x", *names])
    for f in flights:
        cols = [f.columns.get(k, np.full(f.n_stations, np.nan)) for k in names]
        for i in range(f.n_stations):
            writer.writerow([f.name, _cell(f.x[i]), *(_cell(c[i]) for c in cols)])
    return write_text(path, text.getvalue(), label=label, inputs=[flights.source], replace=overwrite)


def for_model(model, obj) -> Flights:
    """`as_flights` of `obj`, with every channel in ``model.optional`` that a flight
    lacks added as a column of NaN (not measured there), so that the fitting code sees
    every channel of the model on every flight."""
    flights = as_flights(obj)
    if not any(c not in f.columns for f in flights for c in model.optional):
        return flights
    return Flights([f.with_columns(**{c: np.full(f.n_stations, np.nan) for c in model.optional if c not in f.columns})
                    for f in flights], source=flights.source, sha256=flights.sha256)


def as_flights(obj) -> Flights:
    """`obj` as `Flights`: a `Flights`, a `Flight`, an iterable of `Flight`, or what
    `read_flights` reads with its default column names (a path, a pandas DataFrame)."""
    if isinstance(obj, Flights):
        return obj
    if isinstance(obj, Flight):
        return Flights([obj])
    if isinstance(obj, (str, os.PathLike)) or _is_dataframe(obj):
        return read_flights(obj)
    if isinstance(obj, Iterable):
        return Flights(obj)
    raise DataError(f"cannot make flights from a {type(obj).__name__}")
