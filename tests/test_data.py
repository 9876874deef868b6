"""Tests of freeflight._data: Flight, Flights, and reading/writing the CSV format."""

from __future__ import annotations

import math
import os
import pickle
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from freeflight._data import Flight, Flights, as_flights, read_flights, write_flights
from freeflight._errors import DataError, FreeflightError


def make_flight(name="run1", n=5, **columns):
    x = np.linspace(0.0, 200.0, n)
    return Flight(name, x, columns or {"alpha": np.arange(n, dtype=float)})


def write_text(tmp_path, text, name="data.csv"):
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8", newline="")
    return path


def bits(a):
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def assert_same_flights(a, b):
    assert a.names == b.names
    for fa, fb in zip(a, b):
        assert np.array_equal(bits(fa.x), bits(fb.x))
        assert list(fa.columns) == list(fb.columns)
        for key in fa.columns:
            va, vb = fa.columns[key], fb.columns[key]
            assert np.array_equal(np.isnan(va), np.isnan(vb)), key
            ok = ~np.isnan(va)
            assert np.array_equal(bits(va[ok]), bits(vb[ok])), key


# ---------------------------------------------------------------- Flight


def test_flight_converts_and_freezes():
    src = [1, 2, 3]
    f = Flight("run1", src, {"alpha": [0, 1, 2], "t": np.array([0.0, 0.1, 0.2], dtype=np.float32)})
    assert f.x.dtype == np.float64 and f.columns["t"].dtype == np.float64
    assert f.n_stations == 3
    assert not f.x.flags.writeable and not f.columns["alpha"].flags.writeable
    with pytest.raises(ValueError):
        f.x[0] = 5.0
    with pytest.raises(TypeError):
        f.columns["beta"] = np.zeros(3)
    with pytest.raises(Exception):
        f.name = "other"
    arr = np.array([0.0, 1.0, 2.0])
    g = Flight("g", [0, 1, 2], {"a": arr})
    arr[0] = 99.0  # the flight holds a copy
    assert g.columns["a"][0] == 0.0


def test_flight_keeps_column_order_and_t():
    f = Flight("r", [0, 1], {"zeta": [1, 2], "alpha": [3, 4], "t": [0, 1]})
    assert list(f.columns) == ["zeta", "alpha", "t"]
    assert np.array_equal(f.t, [0, 1])
    assert make_flight().t is None


@pytest.mark.parametrize("name", ["", " run", "run ", "a[1]", "a]", "a,b", "a\nb", 3])
def test_flight_bad_names(name):
    with pytest.raises(DataError):
        Flight(name, [0, 1], {})


@pytest.mark.parametrize(
    "x, match",
    [([], "no stations"), ([0, 0], "strictly increasing"), ([1, 0], "strictly increasing"),
     ([0, np.nan], "NaN"), ([0, np.inf], "infinite"), ([[0, 1]], "1-D"), (["a", "b"], "not numeric")],
)
def test_flight_bad_x(x, match):
    with pytest.raises(DataError, match=match) as err:
        Flight("run1", x, {})
    assert "run1" in str(err.value)


@pytest.mark.parametrize(
    "columns, match",
    [({"a b": [0, 1]}, "a b"), ({"x": [0, 1]}, "'x'"), ({"flight": [0, 1]}, "'flight'"), ({1: [0, 1]}, "1"),
     ({"a": [0, 1, 2]}, "3 values for 2 stations"), ({"a": [0, np.inf]}, "infinite"), ({"a": [0, -np.inf]}, "infinite"),
     ({"a": ["u", "v"]}, "not numeric")],
)
def test_flight_bad_columns(columns, match):
    with pytest.raises(DataError, match=match) as err:
        Flight("run1", [0, 1], columns)
    assert "run1" in str(err.value)


def test_flight_columns_must_be_mapping():
    with pytest.raises(DataError, match="mapping"):
        Flight("run1", [0, 1], [("a", [0, 1])])


def test_channel():
    f = make_flight()
    assert np.array_equal(f.channel("alpha"), np.arange(5.0))
    with pytest.raises(DataError, match="flight 'run1' has no column 'beta'"):
        f.channel("beta")


def test_constant_and_is_constant():
    f = Flight("run1", [0, 1, 2, 3], {"k": [np.nan, 2.5, 2.5, np.nan], "v": [1, 2, 1, 1], "e": [np.nan] * 4})
    assert f.constant("k") == 2.5 and isinstance(f.constant("k"), float)
    assert f.is_constant("k") and not f.is_constant("v") and not f.is_constant("e")
    with pytest.raises(DataError, match=r"'v'.*not constant \(1\.0 at x = 0\.0, 2\.0 at x = 1\.0\)"):
        f.constant("v")
    with pytest.raises(DataError, match="'e'.*not given"):
        f.constant("e")
    with pytest.raises(DataError, match="no column 'z'"):
        f.constant("z")
    with pytest.raises(DataError):
        f.is_constant("z")


def test_profile():
    f = Flight("run1", [0, 1, 2, 3], {"rho": [1.0, np.nan, 0.9, 0.8], "one": [np.nan, 1, np.nan, np.nan]})
    xk, v = f.profile("rho")
    assert np.array_equal(xk, [0, 2, 3]) and np.array_equal(v, [1.0, 0.9, 0.8])
    with pytest.raises(DataError, match="'one'.*1 station"):
        f.profile("one")
    with pytest.raises(DataError, match="no column"):
        f.profile("nope")


def test_select():
    f = make_flight(n=5)
    mask = np.array([True, False, True, False, True])
    g = f.select(mask)
    assert g.name == "run1" and np.array_equal(g.x, f.x[mask]) and np.array_equal(g.channel("alpha"), [0, 2, 4])
    h = f.select([4, 0, 2])  # integer indices: result is still in x order
    assert np.array_equal(h.x, g.x) and np.array_equal(h.channel("alpha"), [0, 2, 4])
    assert f.select([-1]).x.tolist() == [200.0]
    with pytest.raises(DataError, match="twice"):
        f.select([1, 1])
    with pytest.raises(DataError):
        f.select([True, False])  # wrong mask length
    with pytest.raises(DataError):
        f.select([7])
    with pytest.raises(DataError, match="no stations"):
        f.select(np.zeros(5, dtype=bool))


def test_with_columns_and_replace():
    f = make_flight(n=3)
    g = f.with_columns(alpha=[9, 9, 9], Ix_Iy=0.5)
    assert list(g.columns) == ["alpha", "Ix_Iy"]
    assert np.array_equal(g.channel("alpha"), [9, 9, 9]) and g.constant("Ix_Iy") == 0.5
    assert np.array_equal(f.channel("alpha"), [0, 1, 2])  # original untouched
    with pytest.raises(DataError):
        f.with_columns(beta=[1, 2])
    with pytest.raises(DataError):
        f.with_columns(x=1.0)
    r = f.replace(name="run2")
    assert r.name == "run2" and np.array_equal(r.x, f.x)
    with pytest.raises(DataError):
        f.replace(name="bad,name")
    with pytest.raises(DataError):
        f.replace(x=[0, 1])  # columns no longer match


def test_flight_repr_and_pickle():
    f = Flight("run1", np.linspace(0, 200, 24), {"alpha": np.zeros(24), "beta": np.zeros(24)})
    assert repr(f) == "Flight('run1', 24 stations, x 0..200, columns alpha beta)"
    g = pickle.loads(pickle.dumps(f))
    assert g.name == f.name and np.array_equal(g.x, f.x) and list(g.columns) == ["alpha", "beta"]


# ---------------------------------------------------------------- Flights


@pytest.fixture
def three():
    return Flights([make_flight("a"), make_flight("b"), make_flight("c")], source="data.csv")


def test_flights_sequence(three):
    assert len(three) == 3 and three.names == ("a", "b", "c") and three.source == "data.csv"
    assert [f.name for f in three] == ["a", "b", "c"]
    assert three[0].name == "a" and three[-1].name == "c" and three["b"].name == "b"
    sub = three[1:]
    assert isinstance(sub, Flights) and sub.names == ("b", "c") and sub.source == "data.csv"
    assert "a" in three and "z" not in three and three[0] in three
    assert "3 flights" in repr(three) and "a, b, c" in repr(three)
    with pytest.raises(IndexError):
        three[5]


def test_flights_unknown_name(three):
    with pytest.raises(DataError, match="no flight 'x'; flights: a, b, c"):
        three["x"]


def test_flights_select_without_map(three):
    assert three.select(["c", "a"]).names == ("c", "a")
    assert three.select("b").names == ("b",)
    with pytest.raises(DataError, match="'zz'"):
        three.select(["a", "zz"])
    assert three.without("b").names == ("a", "c")
    with pytest.raises(DataError):
        three.without("zz")
    m = three.map(lambda f: f.with_columns(k=1.0))
    assert m.names == three.names and all(f.constant("k") == 1.0 for f in m) and m.source == "data.csv"


def test_flights_errors():
    with pytest.raises(DataError, match="no flights"):
        Flights([])
    with pytest.raises(DataError, match="'a' appears twice"):
        Flights([make_flight("a"), make_flight("b"), make_flight("a")])
    with pytest.raises(DataError, match="not a Flight"):
        Flights([make_flight("a"), 3])
    with pytest.raises(DataError):
        Flights([make_flight("a")]).without("a")


def test_as_flights(tmp_path, three):
    assert as_flights(three) is three
    assert as_flights(make_flight("q")).names == ("q",)
    assert as_flights(iter([make_flight("a"), make_flight("b")])).names == ("a", "b")
    path = write_flights(three, tmp_path / "f.csv")
    assert as_flights(path).names == ("a", "b", "c")
    assert as_flights(str(path)).source == str(path)
    with pytest.raises(DataError):
        as_flights(42)


# ---------------------------------------------------------------- reading

GOOD = """flight,x,alpha,Ix_Iy
run1,0,1.5,0.1
run2,10,2.5,
run1,20,NaN,0.1
run2,0, 1e-3 ,NA
"""


def test_read_basic(tmp_path):
    path = write_text(tmp_path, GOOD)
    fl = read_flights(path)
    assert fl.names == ("run1", "run2") and fl.source == str(path)
    r1, r2 = fl
    assert r1.x.tolist() == [0, 20] and r2.x.tolist() == [0, 10]  # sorted by x
    assert list(r1.columns) == ["alpha", "Ix_Iy"]
    assert r1.channel("alpha")[0] == 1.5 and math.isnan(r1.channel("alpha")[1])
    assert r2.channel("alpha").tolist() == [1e-3, 2.5]
    assert r1.constant("Ix_Iy") == 0.1 and np.isnan(r2.channel("Ix_Iy")).all()


def test_read_bom_spaces_blank_lines_crlf(tmp_path):
    text = "\ufeff flight , x ,alpha\r\nrun1,1,2\r\n\r\n run1 ,0,nan\r\n\r\n"
    fl = read_flights(write_text(tmp_path, text))
    assert fl.names == ("run1",) and fl[0].x.tolist() == [0, 1] and list(fl[0].columns) == ["alpha"]


def test_read_quoted_multiline_rows_are_numbered_by_line(tmp_path):
    text = 'flight,x,alpha\n"run1",0,"1"\nrun1,1,"2\n"\nrun1,2,abc\n'
    with pytest.raises(DataError, match=r"row 5, column 'alpha'"):
        read_flights(write_text(tmp_path, text))


def test_read_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"data\.csv: no such file"):
        read_flights(tmp_path / "data.csv")


def test_read_directory(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        read_flights(tmp_path)


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_read_empty_file(tmp_path, text):
    with pytest.raises(DataError, match=r"data\.csv: file is empty"):
        read_flights(write_text(tmp_path, text))


@pytest.mark.parametrize("raw", [b"flight,x\nrun1,\x00\n", b"flight,x\nr\xff\xfe,1\n", bytes(range(256))])
def test_read_binary(tmp_path, raw):
    with pytest.raises(DataError, match=r"data\.csv: not a text CSV file"):
        read_flights(write_text(tmp_path, raw))


@pytest.mark.parametrize("header, missing", [("flight,alpha", "x"), ("x,alpha", "flight")])
def test_read_missing_required_column(tmp_path, header, missing):
    with pytest.raises(DataError, match=rf"data\.csv: missing required column '{missing}' \(columns: {header.replace(',', ', ')}\)"):
        read_flights(write_text(tmp_path, header + "\nrun1,1\n"))


def test_read_duplicated_column(tmp_path):
    with pytest.raises(DataError, match=r"data\.csv: column 'alpha' appears twice"):
        read_flights(write_text(tmp_path, "flight,x,alpha, alpha\nrun1,0,1,2\n"))


@pytest.mark.parametrize("header", ["flight,x,a b", "flight,x,", "flight,x,1a"])
def test_read_bad_column_name(tmp_path, header):
    with pytest.raises(DataError, match=r"data\.csv: column 3 name"):
        read_flights(write_text(tmp_path, header + "\nrun1,0,1\n"))


def test_read_wrong_field_count(tmp_path):
    text = "flight,x,alpha,beta\n" + "".join(f"run1,{i},1,2\n" for i in range(5)) + "run1,9,1\n"
    with pytest.raises(DataError, match=r"data\.csv, row 7: 3 fields, header has 4$"):
        read_flights(write_text(tmp_path, text))


def test_read_not_a_number(tmp_path):
    text = "flight,x,alpha\n" + "".join(f"run1,{i},1\n" for i in range(10)) + "run1,10,abc\n"
    with pytest.raises(DataError, match=r"data\.csv, row 12, column 'alpha': 'abc' is not a number$"):
        read_flights(write_text(tmp_path, text))


@pytest.mark.parametrize("value", ["inf", "-inf", "Infinity", "1e999"])
def test_read_infinite(tmp_path, value):
    with pytest.raises(DataError, match=rf"data\.csv, row 3, column 'alpha': infinite value '{value}'"):
        read_flights(write_text(tmp_path, f"flight,x,alpha\nrun1,0,1\nrun1,1,{value}\n"))


@pytest.mark.parametrize("value", ["", "nan", "NA", " NaN "])
def test_read_missing_x(tmp_path, value):
    with pytest.raises(DataError, match=r"data\.csv, row 3, column 'x'"):
        read_flights(write_text(tmp_path, f"flight,x,alpha\nrun1,0,1\nrun1,{value},1\n"))


def test_read_bad_x(tmp_path):
    with pytest.raises(DataError, match=r"data\.csv, row 2, column 'x': 'zero' is not a number"):
        read_flights(write_text(tmp_path, "flight,x\nrun1,zero\n"))


def test_read_duplicated_station(tmp_path):
    rows = ["run1,0,1", "run1,5,1", "run2,12.5,1", "run1,12.5,1", "run1,7,1", "run2,1,1", "run1,9,2", "run1,12.50,3"]
    text = "flight,x,alpha\n" + "\n".join(rows) + "\n"
    with pytest.raises(DataError, match=r"data\.csv, flight 'run1': station x = 12\.5 appears twice \(rows 5 and 9\)$"):
        read_flights(write_text(tmp_path, text))


def test_read_header_only(tmp_path):
    with pytest.raises(DataError, match=r"data\.csv: no data rows"):
        read_flights(write_text(tmp_path, "flight,x,alpha\n\n"))


@pytest.mark.parametrize("name, what", [("", "empty flight name"), ("a[1]", r"'\['"), ("b]", r"'\]'"), ('"a,b"', "','")])
def test_read_bad_flight_name(tmp_path, name, what):
    with pytest.raises(DataError, match=rf"data\.csv, row 3, column 'flight': .*{what}"):
        read_flights(write_text(tmp_path, f"flight,x\nok,0\n{name},1\n"))


def test_read_malformed_csv(tmp_path):
    huge = "1" * 200_000  # beyond the csv module's field size limit
    with pytest.raises(DataError, match=r"data\.csv, row 2: malformed CSV"):
        read_flights(write_text(tmp_path, f'flight,x\n"{huge},1\n'))


def test_errors_are_one_line(tmp_path):
    with pytest.raises(DataError) as err:
        read_flights(write_text(tmp_path, 'flight,x,alpha\nrun1,0,"a\nb"\n'))
    assert "\n" not in str(err.value) and "row 2" in str(err.value)


# ---------------------------------------------------------------- writing

AWKWARD = [0.1, 1e-300, 5e-324, -0.0, 0.0, 1.7976931348623157e308, -2.2250738585072014e-308,
           1 / 3, 123456789.123456789, -1e22, np.nextafter(1.0, 2.0), math.pi]


def test_write_round_trip_exact(tmp_path):
    n = len(AWKWARD)
    a = Flight("run1", np.arange(n) * 0.1, {"alpha": AWKWARD, "t": [np.nan, *AWKWARD[1:]]})
    b = Flight("run-2 (ok)", [-1e308, -5e-324, -0.0, 5e-324, 1 / 3, 1e308],
               {"alpha": [np.nan, -0.0, 5e-324, 0.1, 1e-300, 2.0], "beta": [1, 2, np.nan, 4, 5, 6]})
    path = write_flights([a, b], tmp_path / "out.csv")
    assert path == tmp_path / "out.csv"
    back = read_flights(path)
    assert back[0].columns.keys() == {"alpha", "t", "beta"} and np.isnan(back[0].channel("beta")).all()
    # every flight read back has every column of the file; those it lacked are all NaN
    b_all = Flight(b.name, b.x, {"alpha": b.channel("alpha"), "t": [np.nan] * 6, "beta": b.channel("beta")})
    expected = Flights([a.with_columns(beta=np.nan), b_all])
    assert_same_flights(back, expected)
    assert np.signbit(back[0].channel("alpha")[3])  # -0.0 survives


def test_write_format(tmp_path):
    f = Flight("run1", [0.0, 0.5], {"alpha": [np.nan, 0.1]})
    path = write_flights(f, tmp_path / "out.csv")
    assert path.read_text() == "flight,x,alpha\nrun1,0.0,\nrun1,0.5,0.1\n"


def test_write_refuses_existing(tmp_path):
    path = write_flights(make_flight(), tmp_path / "out.csv")
    with pytest.raises(DataError, match=r"out\.csv exists; pass overwrite=True to replace it"):
        write_flights(make_flight("other"), path)
    assert read_flights(path).names == ("run1",)
    write_flights(make_flight("other"), path, overwrite=True)
    assert read_flights(path).names == ("other",)


def test_write_refuses_source(tmp_path):
    path = write_text(tmp_path, GOOD)
    fl = read_flights(path)
    for target in (path, str(path), tmp_path / "." / "data.csv"):
        with pytest.raises(DataError, match="refusing to write over the input data file"):
            write_flights(fl, target, overwrite=True)
    with pytest.raises(DataError, match="refusing"):
        write_flights(fl.map(lambda f: f.with_columns(k=1.0)), path, overwrite=True)
    assert path.read_text(encoding="utf-8") == GOOD


def test_write_leaves_no_temporary_files(tmp_path):
    write_flights(make_flight(), tmp_path / "out.csv")
    assert os.listdir(tmp_path) == ["out.csv"]


def test_write_over_directory(tmp_path):
    (tmp_path / "out.csv").mkdir()
    with pytest.raises(DataError, match=r"out\.csv: is a folder"):
        write_flights(make_flight(), tmp_path / "out.csv", overwrite=True)
    assert os.listdir(tmp_path) == ["out.csv"]


def test_write_missing_directory(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        write_flights(make_flight(), tmp_path / "nope" / "out.csv")


# ---------------------------------------------------------------- properties

NAMES = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJ0123456789_-. ", min_size=1, max_size=8).map(str.strip).filter(bool)
COLUMNS = st.lists(st.sampled_from(["alpha", "beta", "t", "Ix_Iy", "density", "q1"]), unique=True, max_size=4)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
VALUE = st.one_of(FINITE, st.just(math.nan), st.sampled_from(AWKWARD))


@st.composite
def flight_lists(draw):
    names = draw(st.lists(NAMES, min_size=1, max_size=4, unique=True))
    columns = draw(COLUMNS)  # a shared column set, so that the round trip is exact
    flights = []
    for name in names:
        x = sorted(set(draw(st.lists(FINITE, min_size=1, max_size=8))))
        cols = {c: draw(st.lists(VALUE, min_size=len(x), max_size=len(x))) for c in columns}
        flights.append(Flight(name, x, cols))
    return flights


SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@SETTINGS
@given(flight_lists())
def test_property_round_trip(tmp_path, flights):
    path = write_flights(flights, tmp_path / "rt.csv", overwrite=True)
    assert_same_flights(read_flights(path), Flights(flights))


@SETTINGS
@given(flight_lists(), st.randoms(use_true_random=False))
def test_property_row_order_does_not_matter(tmp_path, flights, rnd: random.Random):
    path = write_flights(flights, tmp_path / "a.csv", overwrite=True)
    header, *rows = path.read_text().splitlines(keepends=True)
    rnd.shuffle(rows)
    shuffled = tmp_path / "b.csv"
    shuffled.write_text(header + "".join(rows))
    a, b = read_flights(path), read_flights(shuffled)
    assert set(a.names) == set(b.names)
    assert_same_flights(a, b.select(a.names))


def test_data_error_is_freeflight_error():
    assert issubclass(DataError, FreeflightError)


# ---------------------------------------------------------------- strict numbers

# Python's float() reads each of these as a finite number; a data file must not.
NOT_ASCII_NUMBERS = ["5_0", "1_000.5", "1e1_0", "\u0665\u0660", "\u06f5", "\uff15\uff10", "\uff11.5", "1\u0660"]


@pytest.mark.parametrize("value", NOT_ASCII_NUMBERS)
@pytest.mark.parametrize("column", ["x", "alpha"])
def test_read_refuses_numbers_float_takes_beyond_ascii(tmp_path, value, column):
    assert math.isfinite(float(value))
    row = {"x": "1", "alpha": "2"} | {column: value}
    text = f"flight,x,alpha\nrun1,0,1\nrun1,{row['x']},{row['alpha']}\n"
    with pytest.raises(DataError, match=rf"data\.csv, row 3, column '{column}': '.+' is not a number \(digits must be ASCII") as err:
        read_flights(write_text(tmp_path, text))
    assert value in str(err.value) and "\n" not in str(err.value)


def test_read_takes_every_ascii_form_float_takes(tmp_path):
    cells = ["1", "-2.5", "+.5", "5.", "1e3", "1E-3", "-0", "0x0".replace("x", ""), " 7 ", "NaN", "-nan", "na"]
    text = "flight,x,alpha\n" + "".join(f"run1,{i},{cell}\n" for i, cell in enumerate(cells))
    alpha = read_flights(write_text(tmp_path, text))[0].channel("alpha")
    expected = [1.0, -2.5, 0.5, 5.0, 1e3, 1e-3, -0.0, 0.0, 7.0, np.nan, np.nan, np.nan]
    assert np.array_equal(alpha, expected, equal_nan=True) and np.signbit(alpha[6])


# ---------------------------------------------------------------- other column names, DataFrames

pd = pytest.importorskip("pandas")

RANGE = "shot,range,alpha,Ix_Iy\ns2,10,2.5,\ns1,0,1.5,0.1\ns1,20,,0.1\ns2,0,1e-3,\n"
SHOT_RANGE = {"flight": "shot", "x": "range"}


def range_frame(**changes):
    columns = {"shot": ["s2", "s1", "s1", "s2"], "range": [10.0, 0.0, 20.0, 0.0],
               "alpha": [2.5, 1.5, np.nan, 1e-3], "Ix_Iy": [np.nan, 0.1, 0.1, np.nan]}
    return pd.DataFrame(columns | changes)


def test_read_csv_with_other_column_names(tmp_path):
    fl = read_flights(write_text(tmp_path, RANGE), **SHOT_RANGE)
    assert fl.names == ("s2", "s1") and fl["s1"].x.tolist() == [0, 20] and list(fl[0].columns) == ["alpha", "Ix_Iy"]
    assert fl["s2"].channel("alpha").tolist() == [1e-3, 2.5] and fl["s1"].constant("Ix_Iy") == 0.1


@pytest.mark.parametrize(
    "text, names, match",
    [(RANGE, {}, r"data\.csv: missing required column 'flight' \(columns: shot, range, alpha, Ix_Iy\)$"),
     (RANGE, {"flight": "shot"}, r"data\.csv: missing required column 'x' \(columns: shot, range, alpha, Ix_Iy\)$"),
     (RANGE.replace("s1,20,", "s1,far,"), SHOT_RANGE, r"data\.csv, row 4, column 'range': 'far' is not a number$"),
     (RANGE.replace("s1,0,", ",0,"), SHOT_RANGE, r"data\.csv, row 3, column 'shot': empty flight name$"),
     ("shot,range,x\ns1,0,1\n", SHOT_RANGE, r"data\.csv: column 3 name 'x' is reserved \(stations are column 'range'\)$"),
     ("shot,range,flight\ns1,0,1\n", SHOT_RANGE, r"data\.csv: column 3 name 'flight' is reserved \(flight names are column 'shot'\)$"),
     ("shot,range,alpha\ns1,0,1\ns1,0,2\n", SHOT_RANGE, r"data\.csv, flight 's1': station x = 0\.0 appears twice \(rows 2 and 3\)$")],
)
def test_read_csv_with_other_column_names_names_them_in_errors(tmp_path, text, names, match):
    with pytest.raises(DataError, match=match):
        read_flights(write_text(tmp_path, text), **names)


@pytest.mark.parametrize("names", [{"flight": "x"}, {"x": ""}, {"flight": 3}])
def test_read_column_names_must_be_two_different_names(tmp_path, names):
    with pytest.raises(DataError, match="must name two different columns"):
        read_flights(write_text(tmp_path, GOOD), **names)


def test_read_dataframe_is_read_as_the_file_is(tmp_path):
    fl = read_flights(range_frame(), flight="shot", x="range")
    assert fl.source is None
    assert_same_flights(fl, read_flights(write_text(tmp_path, RANGE), flight="shot", x="range"))
    default = range_frame().rename(columns={"shot": "flight", "range": "x"})
    assert_same_flights(read_flights(default), fl)
    assert_same_flights(as_flights(default), fl)


def test_read_dataframe_of_text_cells_parses_them_as_a_file():
    frame = range_frame(range=["10", " 0 ", "2e1", "0"], alpha=["2.5", "1.5", "", "1e-3"], Ix_Iy=["NA", "0.1", "0.1", None])
    assert_same_flights(read_flights(frame, flight="shot", x="range"), read_flights(range_frame(), flight="shot", x="range"))


def test_read_dataframe_nullable_and_mixed_columns():
    frame = pd.DataFrame({"flight": pd.array([7, 7, 8], dtype="Int64"), "x": pd.array([0, 1, 0], dtype="Int64"),
                          "alpha": pd.array([1.5, None, 2.0], dtype="Float64"),
                          "beta": pd.Series([np.float32(0.5), 2, None], dtype=object)})
    fl = read_flights(frame)
    assert fl.names == ("7", "8") and fl["7"].x.tolist() == [0.0, 1.0]
    assert np.array_equal(fl["7"].channel("alpha"), [1.5, np.nan], equal_nan=True)
    assert np.array_equal(fl["7"].channel("beta"), [0.5, 2.0]) and np.isnan(fl["8"].channel("beta")).all()


def test_read_dataframe_round_trip_exact():
    n = len(AWKWARD)
    a = Flight("run1", np.arange(n) * 0.1, {"alpha": AWKWARD, "t": [np.nan, *AWKWARD[1:]]})
    rows = pd.DataFrame({"flight": "run1", "x": a.x, **a.columns})
    assert_same_flights(read_flights(rows.iloc[::-1]), Flights([a]))
    as_text = pd.DataFrame({"flight": "run1", **{k: ["" if math.isnan(v) else repr(float(v)) for v in values]
                                                 for k, values in {"x": a.x, **a.columns}.items()}})
    assert_same_flights(read_flights(as_text), Flights([a]))


@pytest.mark.parametrize(
    "changes, match",
    [({"alpha": ["2.5", "1.5", "abc", "x"]}, r"^DataFrame, index 'c', column 'alpha': 'abc' is not a number$"),
     ({"alpha": [2.5, 1.5, np.inf, 1.0]}, r"^DataFrame, index 'c', column 'alpha': infinite value 'inf'$"),
     ({"alpha": [2.5, "1.5", -np.inf, 1.0]}, r"^DataFrame, index 'c', column 'alpha': infinite value '-inf'$"),
     ({"alpha": ["2.5", "1.5", "\u0665", 1.0]}, r"^DataFrame, index 'c', column 'alpha': '\u0665' is not a number \(digits"),
     ({"range": [10.0, 0.0, np.nan, 0.0]}, r"^DataFrame, index 'c', column 'range': value is missing; x must be given$"),
     ({"range": ["10", "0", None, "0"]}, r"^DataFrame, index 'c', column 'range': value is missing; x must be given$"),
     ({"range": [10.0, 0.0, 0.0, 0.0]}, r"^DataFrame, flight 's1': station x = 0\.0 appears twice \(index 'b' and 'c'\)$"),
     ({"alpha": [True, False, True, False]}, r"^DataFrame, index 'a', column 'alpha': a bool is not a number$"),
     ({"alpha": [2.5, 1.5, [1.0], 1.0]}, r"^DataFrame, index 'c', column 'alpha': a list is not a number$"),
     ({"shot": ["s2", "s1", "s,1", "s2"]}, r"^DataFrame, index 'c', column 'shot': flight name 's,1' contains ','$"),
     ({"shot": ["s2", "s1", None, "s2"]}, r"^DataFrame, index 'c', column 'shot': empty flight name$"),
     ({"shot": ["s2", "s1", 1.5, "s2"]}, r"^DataFrame, index 'c', column 'shot': flight name must be a str, not float$"),
     # the first problem in row order: row 'b' (x) comes before row 'c' (flight, alpha)
     ({"shot": ["s2", "s1", "", "s2"], "range": [10.0, np.inf, 0.0, 0.0], "alpha": [1, 2, "?", 4]},
      r"^DataFrame, index 'b', column 'range': infinite value 'inf'$"),
     ({"shot": ["s2", "s1", "", "s2"], "alpha": [1, 2, "?", 4]}, r"^DataFrame, index 'c', column 'shot': empty flight name$")],
)
def test_read_dataframe_errors_name_the_index_label_and_column(changes, match):
    frame = range_frame(**changes).set_axis(["a", "b", "c", "d"])
    with pytest.raises(DataError, match=match):
        read_flights(frame, flight="shot", x="range")


def test_read_dataframe_header_errors():
    with pytest.raises(DataError, match=r"^DataFrame: missing required column 'x' \(columns: shot, range, alpha, Ix_Iy\)$"):
        read_flights(range_frame(), flight="shot")
    with pytest.raises(DataError, match=r"^DataFrame: missing required column 'shot' .*the index has it: pass frame\.reset_index\(\)$"):
        read_flights(range_frame().set_index("shot"), flight="shot", x="range")
    with pytest.raises(DataError, match=r"^DataFrame: column 'alpha' appears twice in the header$"):
        read_flights(range_frame().set_axis(["shot", "range", "alpha", "alpha"], axis=1), flight="shot", x="range")
    with pytest.raises(DataError, match=r"^DataFrame: column 4 name 0 is not an identifier$"):
        read_flights(range_frame().set_axis(["shot", "range", "alpha", 0], axis=1), flight="shot", x="range")
    with pytest.raises(DataError, match=r"^DataFrame: no data rows$"):
        read_flights(range_frame().iloc[:0], flight="shot", x="range")


@pytest.mark.parametrize("source", [42, b"data.csv", [("run1", 0.0)]])
def test_read_refuses_what_is_neither_a_path_nor_a_dataframe(source):
    with pytest.raises(DataError, match="read_flights: cannot read"):
        read_flights(source)


CELL = st.one_of(st.text(alphabet="0123456789.e-+naNAIf_ ,\u0665\uff15", max_size=6), st.none(), st.booleans(),
                 st.integers(-5, 5), st.floats(allow_nan=True, allow_infinity=True), st.just([1.0]))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["a", "b", "", 3, None, "c,d"]), CELL, CELL), min_size=0, max_size=6))
def test_property_dataframe_only_data_errors(rows):
    frame = pd.DataFrame(rows, columns=["flight", "x", "alpha"], dtype=object) if rows else pd.DataFrame(
        {"flight": [], "x": [], "alpha": []})
    try:
        flights = read_flights(frame)
    except DataError as exc:
        assert "\n" not in str(exc)
        return
    for f in flights:
        assert np.isfinite(f.x).all() and (np.diff(f.x) > 0).all() and not np.isinf(f.channel("alpha")).any()


def test_columns_maps_the_data_names_to_the_models(tmp_path):
    path = tmp_path / "range.csv"
    path.write_text("flight,x,AoA,rho\nr1,0,1.5,1.0\nr1,10,2.5,0.9\nr2,0,0.5,1.0\n")
    flights = read_flights(path, columns={"AoA": "alpha", "rho": "density"})
    assert set(flights["r1"].columns) == {"alpha", "density"} and flights.source == str(path)
    assert list(flights["r1"].columns["alpha"]) == [1.5, 2.5] and flights.sha256 == read_flights(path).sha256
    with pytest.raises(DataError, match=r"columns= names 'aoa', not in the data; columns: AoA, rho"):
        read_flights(path, columns={"aoa": "alpha"})
    with pytest.raises(DataError, match="two columns the name 'rho'"):
        read_flights(path, columns={"AoA": "rho"})
