"""A pandas DataFrame in the long layout, checked as `read_flights` checks a CSV file.

Imported by `read_flights` only when it is given a DataFrame, so pandas is already
imported by then. The rules are those of the file (see `freeflight._data`), applied to
what a DataFrame holds instead of text:

- numeric columns (integers, floats, pandas' nullable ``Int64``/``Float64``) are taken
  as float64, ``NaN``/``NA`` meaning "not given"; in other columns, text is parsed as
  in a file, Python and NumPy numbers are taken, missing values (``None``, ``NaN``,
  ``NA``) mean "not given", and anything else (bool, complex, dates, lists) is refused;
- flight names are ``str`` (kept as they are, not stripped) or integers (written
  with ``str``);
- the first problem in row order is reported, as a file reports it, with the row's
  index label: ``DataFrame, index 17, column 'alpha': 'abc' is not a number``.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import pandas as pd

from ._data import _check_columns, _name_problem, _parse_value
from ._errors import DataError

_SOURCE = "DataFrame"


def frame_columns(frame: pd.DataFrame, flight: str, x: str):
    """The checked contents of `frame`, for `freeflight._data._assemble`.

    **Arguments:** `frame`: the DataFrame; `flight`, `x`: the names of its flight and
    station columns.

    **Returns:** ``(names, flights, stations, values, labels)``: the data column
    names, a flight name per row, the stations ``(n,)``, the data ``(n, len(names))``
    (float64, NaN where not given) and the index label of each row as messages show
    it (``repr``). DataError on the
    first problem in row order (within a row: flight, x, then the data columns).
    """
    columns = list(frame.columns)
    try:
        data = _check_columns(columns, flight, x, _SOURCE)
    except DataError as exc:
        if flight in frame.index.names or x in frame.index.names:  # e.g. after set_index or groupby
            raise DataError(f"{exc}; the index has it: pass frame.reset_index()") from None
        raise
    if frame.shape[0] == 0:
        raise DataError(f"{_SOURCE}: no data rows")
    labels = [repr(label) for label in frame.index.tolist()]  # as messages show them

    def where(row: int, column) -> str:
        return f"{_SOURCE}, index {labels[row]}, column {column!r}"

    flights, first_bad = _flight_names(frame.iloc[:, columns.index(flight)], flight, where)
    problems = [first_bad]
    stations, first_bad = _numbers(frame.iloc[:, columns.index(x)], x, where, required=True)
    problems.append(first_bad)
    values = np.empty((frame.shape[0], len(data)), dtype=np.float64)
    for j, i in enumerate(data):
        values[:, j], first_bad = _numbers(frame.iloc[:, i], columns[i], where, required=False)
        problems.append(first_bad)
    found = [(problem[0], k, problem[1]) for k, problem in enumerate(problems) if problem]
    if found:
        raise DataError(min(found)[2])
    return [columns[i] for i in data], flights, stations, values, labels


def _flight_names(series: pd.Series, column, where):
    """A flight name per row, and ``(row, message)`` of the first bad one (or None)."""
    codes, uniques = pd.factorize(series, use_na_sentinel=False)  # uniques in order of first appearance
    names = []
    for k, value in enumerate(uniques.tolist()):
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            value = str(value)
        elif not isinstance(value, str) and _missing(value):
            value = ""
        problem = _name_problem(value)
        if problem:
            row = int(np.argmax(codes == k))
            return [], (row, f"{where(row, column)}: {problem}")
        names.append(value)
    return np.array(names, dtype=object)[codes].tolist(), None


def _numbers(series: pd.Series, column, where, *, required: bool):
    """The column as float64 (NaN where not given), and ``(row, message)`` of the first
    bad cell (or None). `required`: a missing value is a problem (the stations)."""
    dtype = series.dtype
    types = pd.api.types
    if types.is_numeric_dtype(dtype) and not (types.is_bool_dtype(dtype) or types.is_complex_dtype(dtype)):
        values = series.to_numpy(dtype=np.float64, na_value=np.nan)
        bad = np.isinf(values) | (np.isnan(values) if required else False)
        if not bad.any():
            return values, None
        row = int(np.argmax(bad))
        if np.isnan(values[row]):
            return values, (row, f"{where(row, column)}: value is missing; x must be given")
        return values, (row, f"{where(row, column)}: infinite value {repr(float(values[row]))!r}")
    values = np.full(series.size, np.nan)
    for row, cell in enumerate(series.tolist()):
        try:
            values[row] = _cell(cell, where(row, column), required)
        except DataError as exc:
            return values, (row, str(exc))
    return values, None


def _cell(cell, where: str, required: bool) -> float:
    """One cell of a column that is not numeric as a whole: text as in a file, a
    number, or a missing value."""
    if isinstance(cell, str):
        return _parse_value(cell, where, required=required)
    if isinstance(cell, numbers.Real) and not isinstance(cell, bool):
        value = float(cell)
        if math.isinf(value):
            raise DataError(f"{where}: infinite value {repr(value)!r}")
    elif _missing(cell):
        value = math.nan
    else:
        raise DataError(f"{where}: a {type(cell).__name__} is not a number")
    if required and math.isnan(value):
        raise DataError(f"{where}: value is missing; x must be given")
    return value


def _missing(cell) -> bool:
    """Whether `cell` is a missing scalar to pandas (None, NaN, NA, NaT)."""
    return bool(pd.api.types.is_scalar(cell) and pd.isna(cell))


def frame_wide(frame: pd.DataFrame, x: str):
    """The checked contents of a wide-layout `frame` (`read_flights(layout="wide")`):
    ``(header, stations, values, labels)``, the ``NAME[FLIGHT]`` names of its data
    columns (a two-level column index ``(NAME, FLIGHT)`` is written so), the stations
    ``(n,)``, the data ``(n, len(header))`` and the index labels as messages show them."""
    if isinstance(frame.columns, pd.MultiIndex):
        if frame.columns.nlevels != 2:
            raise DataError(f"{_SOURCE}: a wide layout has a column index of 2 levels (NAME, FLIGHT), "
                            f"not {frame.columns.nlevels}")
        header = [n if n == x and f in ("", None) else f"{n}[{f}]" for n, f in frame.columns]
    else:
        header = list(frame.columns)
    if x not in header:
        raise DataError(f"{_SOURCE}: missing required column {x!r} (columns: {', '.join(map(str, header))})")
    if frame.shape[0] == 0:
        raise DataError(f"{_SOURCE}: no data rows")
    labels = [repr(label) for label in frame.index.tolist()]

    def where(row: int, column) -> str:
        return f"{_SOURCE}, index {labels[row]}, column {column!r}"

    columns, found = [], []
    for i, name in enumerate(header):
        values, first_bad = _numbers(frame.iloc[:, i], name, where, required=name == x)
        columns.append(values)
        if first_bad:
            found.append((first_bad[0], i, first_bad[1]))
    if found:
        raise DataError(min(found)[2])  # the first in row order, then column order, as a file reports it
    ix = header.index(x)
    others = [i for i in range(len(header)) if i != ix]
    values = np.stack([columns[i] for i in others], axis=1) if others else np.zeros((len(labels), 0))
    return [header[i] for i in others], columns[ix], values, labels
