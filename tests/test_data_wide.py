"""The wide layout (`read_flights(layout="wide")`): one row per station shared by the
flights, a ``NAME[FLIGHT]`` column per channel and flight. It reads the same flights
as the long layout of the same data, from a file or a DataFrame (flat or two-level
columns), and refuses what the long layout refuses, naming where."""

from __future__ import annotations

import numpy as np
import pytest

import freeflight as ff
from freeflight.data import bundled

pd = pytest.importorskip("pandas")


def _wide_frame(flights):
    """The wide DataFrame of `flights`: the union of their stations, NaN where a
    flight has no station."""
    xs = np.unique(np.concatenate([f.x for f in flights]))
    columns = {"x": xs}
    for f in flights:
        for name, values in f.columns.items():
            column = np.full(xs.size, np.nan)
            column[np.searchsorted(xs, f.x)] = values
            columns[f"{name}[{f.name}]"] = column
    return pd.DataFrame(columns)


def _same(a, b):
    assert [f.name for f in a] == [f.name for f in b]
    for f, g in zip(a, b):
        np.testing.assert_array_equal(f.x, g.x)
        assert list(f.columns) == list(g.columns)
        for name in f.columns:
            np.testing.assert_array_equal(f.columns[name], g.columns[name])


@pytest.fixture(scope="module")
def gemini():
    long = ff.read_flights(bundled("gemini.csv"))
    # Other stations per flight: each flight misses some of the union's rows.
    return ff.Flights([f.select(np.arange(f.n_stations) % (k + 2) != 1) for k, f in enumerate(long)])


def test_a_wide_file_reads_the_flights_of_the_long_layout(tmp_path, gemini):
    path = tmp_path / "wide.csv"
    _wide_frame(gemini).to_csv(path, index=False, na_rep="")
    wide = ff.read_flights(path, layout="wide")
    _same(wide, gemini)
    assert wide.source == str(path) and wide.sha256


def test_a_wide_dataframe_flat_or_two_level_reads_the_same(gemini):
    frame = _wide_frame(gemini)
    _same(ff.read_flights(frame, layout="wide"), gemini)
    levels = frame.set_index("x")
    levels.columns = pd.MultiIndex.from_tuples([tuple(c[:-1].split("[")) for c in levels.columns])
    _same(ff.read_flights(levels.reset_index(), layout="wide"), gemini)


def test_a_wide_layout_takes_other_station_names_and_renames(tmp_path, gemini):
    frame = _wide_frame(gemini).rename(columns=lambda c: "range" if c == "x" else c.replace("alpha", "AoA"))
    flights = ff.read_flights(frame, x="range", layout="wide", columns={"AoA": "alpha"})
    _same(flights, gemini)


@pytest.mark.parametrize("text, match", [
    ("x,alpha\n1,2\n", "column 1 name 'alpha' is not NAME\\[FLIGHT\\]"),
    ("x,alpha[a]\n1,abc\n", "row 2, column 'alpha\\[a\\]': 'abc' is not a number"),
    ("alpha[a]\n1\n", "missing required column 'x'"),
    ("x,alpha[a],alpha[a]\n1,2,3\n", "'alpha\\[a\\]' appears twice"),
    ("x,1a[f]\n1,2\n", "'1a' is not an identifier"),
    ("x\n1\n", "no NAME\\[FLIGHT\\] columns"),
    ("x,alpha[a]\n,2\n", "row 2, column 'x': value is empty; x must be given"),
    ("x,alpha[a]\n1,2\n1,3\n", "flight 'a': station x = 1.0 appears twice \\(rows 2 and 3\\)"),
    ("x,alpha[a]\n", "no data rows"),
    ("x,alpha[ a]\n1,2\n", "column 'alpha\\[ a\\]'"),
])
def test_a_bad_wide_file_is_refused_in_one_line_naming_where(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ff.DataError, match=match) as caught:
        ff.read_flights(path, layout="wide")
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)


def test_an_unknown_layout_is_refused():
    with pytest.raises(ff.DataError, match="layout='tall'"):
        ff.read_flights(bundled("gemini.csv"), layout="tall")
