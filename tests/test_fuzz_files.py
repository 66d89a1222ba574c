"""Bad files, property-based: generated measurement tables, weather files, model artifacts and
configuration files (truncated, huge, wrong types, NaN and infinities, wrong units, shuffled or
duplicated rows, missing or unknown keys).

The readers (``models.icnn.dataset``, ``models.weather.files``, ``models.icnn.artifact``) take
many of them each: a reader either returns what its contract promises (a regular grid of
plausible values, a loadable model that saves to the same document) or raises its error class
with one line that names the file; nothing else escapes. The commands that read them (``train``
up to the fit, ``simulate-data --weather``, ``bench-solver --model``, ``serve --config`` up to
the point where it would start serving) either do their work (exit 0) or say what is wrong in
one line and exit with status 2. The commands run in this process (``service.cli.main``);
``test_startup_errors.py`` runs ``serve`` as a process on the worst of them. The readers' tests
are fast; the commands' are slow (each file is simulated, solved, trained on or served), except
for the files that are not UTF-8 or have a huge field, which the readers refuse at once.

The good files are the tiny table and trained pair of ``tests/data``, made by
``make-tiny-pair.sh``; a slow test checks that the script still makes them.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from models.errors import ArtifactError, ConfigError, DataError
from models.icnn import artifact, dataset
from models.timebase import BASE_PERIOD_S
from models.weather.files import read_weather
from service.cli import main

T = TypeVar("T")

DATA = Path(__file__).resolve().parent / "data"
TINY_TABLE = DATA / "tiny-table.csv"
TINY_PAIR = [DATA / "tiny-picnn-mpc-20.json", DATA / "tiny-picnn-mpc-180.json"]
MAKE_TINY_PAIR = DATA / "make-tiny-pair.sh"

_UNHEALTHY = [HealthCheck.too_slow, HealthCheck.data_too_large]
#: a reader takes milliseconds a file
READERS = settings(max_examples=100, deadline=None, database=None, derandomize=True,
                   suppress_health_check=_UNHEALTHY)
#: a command that goes on to work on what it read (simulate, solve, train, build a runtime)
COMMANDS = settings(max_examples=40, deadline=None, database=None, derandomize=True,
                    suppress_health_check=_UNHEALTHY)
NOT_UTF8 = (b"\xff\xfe\x00\x01", b"caf\xe9", b"\xc3\x28", b"\xed\xa0\x80")
HUGE_FIELD_BYTES = 200_000


def run(argv: list[str]) -> tuple[int, str]:
    """Exit status and stderr of one command; an escaping exception fails the test."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def assert_one_line_or_success(code: int, stderr: str, command: str) -> None:
    """Exit 0, or exit 2 with one error line of under 2000 characters (an offending value is
    quoted cut short, whatever its length)."""
    assert code in (0, 2), (code, stderr[-2000:])
    assert "Traceback" not in stderr
    if code == 2:
        errors = [line for line in stderr.splitlines() if line.startswith(f"icnn-mpc {command}:")]
        assert len(errors) == 1 and errors[0].startswith(f"icnn-mpc {command}: error: "), \
            stderr[-2000:]
        assert len(errors[0]) < 2000, errors[0][:2000]


def read_or_refused(read: Callable[[], T], errors: tuple[type[Exception], ...],
                    path: Path) -> T | None:
    """What ``read()`` returns, or None where it raised one of ``errors`` with one line that
    names ``path``; any other exception fails the test."""
    try:
        return read()
    except errors as exc:
        message = str(exc)
        assert message and "\n" not in message, message[:2000]
        assert str(path) in message, message[:2000]
        return None


# -- generic mutations of a text file ----------------------------------------------------------

JUNK_CELLS = st.one_of(
    st.sampled_from(["nan", "NaN", "inf", "-Infinity", "1e999", "-1e999", "", "null", "23,4",
                     "0x1A", "1" * 5000, "297.15", "-300", "1e300", "true", "  ", "\"\"", "€",
                     "2021-13-45T25:61:00Z", "2021-05-01T00:20:00", "1620000000"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=20),
)


@st.composite
def mutated_csv(draw: st.DrawFn, base: str) -> str:
    """One fault in a CSV: a cell, a header, a row order, a truncation, a huge line."""
    lines = base.rstrip("\n").split("\n")
    header, rows = lines[0], lines[1:]
    kind = draw(st.sampled_from(["cell", "cell", "cell", "truncate", "header", "shuffle",
                                 "duplicate", "huge", "empty", "only_header", "scale",
                                 "drop_column", "extra_column"]))
    if kind == "cell":
        i = draw(st.integers(0, len(rows) - 1))
        cells = rows[i].split(",")
        cells[draw(st.integers(0, len(cells) - 1))] = draw(JUNK_CELLS)
        rows[i] = ",".join(cells)
    elif kind == "truncate":
        text = "\n".join(lines)
        return text[: draw(st.integers(0, len(text) - 1))]
    elif kind == "header":
        names = header.split(",")
        names[draw(st.integers(0, len(names) - 1))] = draw(st.sampled_from(
            ["", "Room_Temperature", "temp", "timestamp", "ambient_temperature_k"]))
        header = ",".join(names)
    elif kind == "shuffle":
        rows = draw(st.permutations(rows))
    elif kind == "duplicate":
        i = draw(st.integers(0, len(rows) - 1))
        rows.insert(i, rows[i])
    elif kind == "huge":  # under the csv module's field limit: see test_*_huge_field
        rows.insert(draw(st.integers(0, len(rows))), draw(st.sampled_from(["9", "x", "1,"]))
                    * 60_000)
    elif kind == "empty":
        return ""
    elif kind == "only_header":
        rows = []
    elif kind == "scale":  # wrong units: a column in other units (K, kW/m2, Wh, F)
        column = draw(st.integers(1, len(header.split(",")) - 1))
        factor, offset = draw(st.sampled_from([(1.0, 273.15), (1e-3, 0.0), (1e3, 0.0),
                                               (1.8, 32.0)]))

        def scaled(row: str) -> str:
            cells = row.split(",")
            with contextlib.suppress(ValueError, IndexError):
                cells[column] = repr(float(cells[column]) * factor + offset)
            return ",".join(cells)

        rows = [scaled(r) for r in rows]
    elif kind == "drop_column":
        column = draw(st.integers(0, len(header.split(",")) - 1))
        header, *rows = [",".join(c for j, c in enumerate(line.split(",")) if j != column)
                         for line in [header, *rows]]
    else:
        header += ",extra"
        rows = [r + "," + draw(JUNK_CELLS) for r in rows[:3]] + rows[3:]
    return "\n".join([header, *rows]) + "\n"


# -- measurement tables: the reader, and train --------------------------------------------------

@pytest.fixture(scope="module")
def table() -> str:
    """Three simulated summer days at 20-minute rows (``tests/data/tiny-table.csv``)."""
    return TINY_TABLE.read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("scratch")


def assert_plausible_grid(data: dataset.GridData) -> None:
    """An accepted table: a regular 20-minute grid of finite or missing (NaN) values inside the
    plausibility limits, as many points as its summary says."""
    grid = data.grid
    assert len(grid) == data.summary.grid_points >= 1
    assert grid.start_s % BASE_PERIOD_S == 0
    limits = {
        "room_temperature_c": dataset.TEMPERATURE_RANGE_C,
        "neighbor_temperature_c": dataset.TEMPERATURE_RANGE_C,
        "ambient_temperature_c": dataset.TEMPERATURE_RANGE_C,
        "solar_irradiance_w_m2": dataset.IRRADIANCE_RANGE_W_M2,
    }
    heat_kwh = dataset.MAX_HEAT_RATE_KWH_PER_H * BASE_PERIOD_S / 3600.0 * (1 + 1e-9)
    limits["heat_energy_kwh"] = (-heat_kwh, heat_kwh)
    for name, (lo, hi) in limits.items():
        values = getattr(grid, name)
        known = values[~np.isnan(values)]
        assert np.all((known >= lo) & (known <= hi)), (name, known.min(), known.max())


def _read_table(path: Path) -> dataset.GridData | None:
    return read_or_refused(lambda: dataset.load_base_grid(path), (DataError,), path)


def test_the_base_table_is_good(table: str, tmp_path: Path) -> None:
    path = tmp_path / "table.csv"
    path.write_text(table, encoding="utf-8")
    data = _read_table(path)
    assert data is not None and len(data.grid) == 3 * 72 + 1
    assert_plausible_grid(data)


@READERS
@given(data=st.data())
def test_the_table_reader_on_generated_tables(table: str, scratch: Path,
                                              data: st.DataObject) -> None:
    path = scratch / "table.csv"
    path.write_text(data.draw(mutated_csv(table)), encoding="utf-8")
    read = _read_table(path)
    if read is not None:
        assert_plausible_grid(read)


class Fitting(Exception):
    """Raised in place of the fit: the command accepted the table and went on to train."""


def _no_fit(*args: object, **kwargs: object) -> None:
    raise Fitting


def _train(path: Path, tmp: Path) -> tuple[int, str]:
    return run(["train", "--data", str(path), "--arch", "picnn", "--variant", "mpc",
                "--step-minutes", "20", "--epochs", "1", "--hidden", "3,3",
                "--out", str(tmp / "m.json")])


def _train_until_the_fit(path: Path, tmp: Path) -> tuple[int, str]:
    """``_train`` with the fit left out: exit 0 where the command reached it."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("models.icnn.forms.train_model", _no_fit)
        try:
            return _train(path, tmp)
        except Fitting:
            return 0, ""


@pytest.mark.slow  # the command on top of the reader: seconds for all the files
@settings(READERS, max_examples=150)
@given(data=st.data())
def test_train_until_the_fit_on_generated_tables(table: str, scratch: Path,
                                                 data: st.DataObject) -> None:
    path = scratch / "table.csv"
    path.write_text(data.draw(mutated_csv(table)), encoding="utf-8")
    assert_one_line_or_success(*_train_until_the_fit(path, scratch), "train")


@pytest.mark.slow  # trains a model a file
@settings(COMMANDS, max_examples=10)
@given(data=st.data())
def test_train_to_the_end_on_generated_tables(table: str, scratch: Path,
                                              data: st.DataObject) -> None:
    path = scratch / "table.csv"
    path.write_text(data.draw(mutated_csv(table)), encoding="utf-8")
    assert_one_line_or_success(*_train(path, scratch), "train")


@pytest.mark.parametrize("junk", NOT_UTF8)
def test_train_on_a_table_that_is_not_utf8(table: str, tmp_path: Path, junk: bytes) -> None:
    path = tmp_path / "table.csv"
    path.write_bytes(table.encode()[:300] + junk + table.encode()[300:])
    assert_one_line_or_success(*_train(path, tmp_path), "train")


def test_train_on_a_table_with_a_huge_field(table: str, tmp_path: Path) -> None:
    path = tmp_path / "table.csv"
    head, rest = table.split("\n", 1)
    path.write_text(f"{head}\n{'9' * HUGE_FIELD_BYTES}\n{rest}", encoding="utf-8")
    assert_one_line_or_success(*_train(path, tmp_path), "train")


# -- weather files: the reader, and simulate-data ------------------------------------------------

@pytest.fixture(scope="module")
def weather() -> str:
    """Three days of hourly weather in the format of the shared files."""
    lines = ["timestamp_utc,ambient_temperature_c,ghi_w_m2,dni_w_m2,dhi_w_m2"]
    for h in range(72):
        hour = h % 24
        sun = max(0.0, 700.0 * math.sin(math.pi * (hour - 6) / 14)) if 6 < hour < 20 else 0.0
        stamp = f"2021-05-{1 + h // 24:02d}T{hour:02d}:00:00Z"
        lines.append(f"{stamp},{18 + 6 * math.sin(2 * math.pi * (hour - 9) / 24):.2f},"
                     f"{sun:.1f},0.0,0.0")
    return "\n".join(lines) + "\n"


def _read_weather(path: Path) -> None:
    """The reader's contract on ``path``: a regular series of finite values whose irradiance is
    not negative, or a one-line DataError naming the file."""
    series = read_or_refused(lambda: read_weather(path), (DataError, ConfigError), path)
    if series is not None:
        assert series.step_s > 0 and np.all(np.diff(series.time_s) == series.step_s)
        assert np.all(np.isfinite(series.ambient_temperature_c))
        assert np.all(np.isfinite(series.solar_irradiance_w_m2))
        assert np.all(series.solar_irradiance_w_m2 >= 0.0)


def _simulate(path: Path, tmp: Path) -> tuple[int, str]:
    return run(["simulate-data", "--weather", str(path), "--start", "2021-05-01T06:00:00Z",
                "--days", "1", "--out", str(tmp / "sim.csv")])


def test_the_base_weather_file_is_good(weather: str, tmp_path: Path) -> None:
    path = tmp_path / "w.csv"
    path.write_text(weather, encoding="utf-8")
    assert len(read_weather(path)) == 72
    assert _simulate(path, tmp_path)[0] == 0


@READERS
@given(data=st.data())
def test_the_weather_reader_on_generated_files(weather: str, scratch: Path,
                                               data: st.DataObject) -> None:
    path = scratch / "weather.csv"
    path.write_text(data.draw(mutated_csv(weather)), encoding="utf-8")
    _read_weather(path)


@pytest.mark.slow  # simulates a day a file
@COMMANDS
@given(data=st.data())
def test_simulate_data_on_generated_weather_files(weather: str, scratch: Path,
                                                  data: st.DataObject) -> None:
    path = scratch / "weather.csv"
    path.write_text(data.draw(mutated_csv(weather)), encoding="utf-8")
    assert_one_line_or_success(*_simulate(path, scratch), "simulate-data")


@pytest.mark.parametrize("junk", NOT_UTF8)
def test_simulate_data_on_a_weather_file_that_is_not_utf8(weather: str, tmp_path: Path,
                                                          junk: bytes) -> None:
    path = tmp_path / "weather.csv"
    path.write_bytes(weather.encode()[:200] + junk + weather.encode()[200:])
    assert_one_line_or_success(*_simulate(path, tmp_path), "simulate-data")


def test_simulate_data_on_a_weather_file_with_a_huge_field(weather: str, tmp_path: Path) -> None:
    path = tmp_path / "weather.csv"
    head, rest = weather.split("\n", 1)
    path.write_text(f"{head}\n{'9' * HUGE_FIELD_BYTES}\n{rest}", encoding="utf-8")
    assert_one_line_or_success(*_simulate(path, tmp_path), "simulate-data")


# -- model artifacts -----------------------------------------------------------------------------

def _paths(doc: Any, where: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield where
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from _paths(value, (*where, key))
    elif isinstance(doc, list) and doc and not isinstance(doc[0], float):
        for i, value in enumerate(doc[:3]):
            yield from _paths(value, (*where, i))


JUNK_JSON = st.one_of(
    st.sampled_from([None, True, "x", "NaN", [], {}, [[]], -1, 0, 10**30, 1e308, -1e-320,
                     [1.0, 2.0], {"a": 1}, "9" * 100]),
    st.floats(allow_nan=False, allow_infinity=False),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=12),
)


@st.composite
def mutated_artifact(draw: st.DrawFn, text: str) -> str:
    doc = json.loads(text)
    kind = draw(st.sampled_from(["value", "value", "delete", "truncate", "nan", "deep",
                                 "huge_number", "scale", "variant"]))
    if kind == "truncate":
        return text[: draw(st.integers(0, len(text) - 1))]
    if kind == "nan":
        i = text.index("input_mean") + 20
        return text[:i] + draw(st.sampled_from(["NaN, ", "Infinity, ", "-Infinity, "])) + text[i:]
    if kind == "deep":
        return "[" * draw(st.integers(1000, 200_000))
    if kind == "huge_number":
        return text.replace('"format_version": 1', '"format_version": 1' + "0" * 5000)
    if kind == "variant":
        doc["variant"] = "amos"
        return json.dumps(doc)
    where = draw(st.sampled_from([p for p in _paths(doc) if p]))
    parent = doc
    for key in where[:-1]:
        parent = parent[key]
    if kind == "delete" and isinstance(parent, dict):
        del parent[where[-1]]
    elif kind == "scale":  # wrong units: a scaling in other units, same shape
        scaling = doc["scaling"]
        scaling["output_scale_k"] = scaling["output_scale_k"] * 1000.0
        scaling["beta_k"] = -abs(scaling["beta_k"]) - 1.0
    else:
        parent[where[-1]] = draw(JUNK_JSON)
    return json.dumps(doc)


@pytest.fixture(scope="module")
def model_20() -> str:
    """A trained 20-minute picnn-mpc (``tests/data/tiny-picnn-mpc-20.json``)."""
    return TINY_PAIR[0].read_text(encoding="utf-8")


def _load(path: Path) -> None:
    """The reader's contract on ``path``: a model whose document loads back to itself (bit for
    bit), or a one-line ArtifactError naming the file."""
    loaded = read_or_refused(lambda: artifact.load(path), (ArtifactError,), path)
    if loaded is not None:
        document = artifact.to_document(loaded.icnn, loaded.metadata)
        again, metadata = artifact.from_document(json.loads(json.dumps(document)))
        assert artifact.to_document(again, metadata) == document


def test_the_base_artifact_is_good(model_20: str, tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    path.write_text(model_20, encoding="utf-8")
    assert artifact.load(path).icnn.step_minutes == 20
    _load(path)


@READERS
@given(data=st.data())
def test_the_artifact_reader_on_generated_artifacts(model_20: str, scratch: Path,
                                                    data: st.DataObject) -> None:
    path = scratch / "model.json"
    path.write_text(data.draw(mutated_artifact(model_20)), encoding="utf-8")
    _load(path)


@pytest.fixture(scope="module")
def table_file(table: str, scratch: Path) -> Path:
    path = scratch / "good-table.csv"
    path.write_text(table, encoding="utf-8")
    return path


def _bench(model: Path, table_file: Path, tmp: Path) -> tuple[int, str]:
    return run(["bench-solver", "--model", str(model), "--data", str(table_file), "--cases",
                "2", "--solvers", "clarabel", "--steps", "20:3", "--out",
                str(tmp / "bench.json")])


@pytest.mark.slow  # solves a file's problems
@settings(COMMANDS, max_examples=60)
@given(data=st.data())
def test_bench_solver_on_generated_model_artifacts(model_20: str, table_file: Path,
                                                   scratch: Path, data: st.DataObject) -> None:
    path = scratch / "model.json"
    path.write_text(data.draw(mutated_artifact(model_20)), encoding="utf-8")
    assert_one_line_or_success(*_bench(path, table_file, scratch), "bench-solver")


@pytest.mark.parametrize("junk", NOT_UTF8)
def test_bench_solver_on_an_artifact_that_is_not_utf8(model_20: str, table_file: Path,
                                                      tmp_path: Path, junk: bytes) -> None:
    path = tmp_path / "model.json"
    path.write_bytes(model_20.encode()[:100] + junk + model_20.encode()[100:])
    code, err = _bench(path, table_file, tmp_path)
    assert code == 2 and "not a UTF-8 text file" in err


# -- configuration files to serve, up to where it would start serving ----------------------------

class NotServing:
    """Stands in for uvicorn: serve checks everything, builds the runtime, and stops there."""

    started = True
    runs: list[bool] = []  # noqa: RUF012 - a test-local record

    def __init__(self, config: Any) -> None:
        self.runtime = config.app.state.runtime

    def run(self) -> None:
        self.runtime.store.close()
        NotServing.runs.append(True)


@pytest.fixture(scope="module")
def not_serving() -> Iterator[None]:
    patch = pytest.MonkeyPatch()
    patch.setattr("service.cli.serve._Server", NotServing)
    yield
    patch.undo()


@pytest.fixture(scope="module")
def config_text(scratch: Path) -> str:
    models = ", ".join(json.dumps(str(p)) for p in TINY_PAIR)
    return (f'site = "fuzz"\ntimezone = "Europe/Zurich"\n[mqtt]\nhost = "127.0.0.1"\nport = 1883\n'
            f'[api]\nport = 0\n[store]\npath = {json.dumps(str(scratch / "store.sqlite"))}\n'
            f'[[rooms]]\nname = "r1"\nmodels = [{models}]\nmax_heat_kwh = 0.25\n'
            f'sensor_interval_s = 60.0\n[rooms.comfort]\nlower_c = 22.0\nupper_day_c = 25.0\n'
            f'[[rooms]]\nname = "r2"\n')


TOML_JUNK = st.sampled_from(["nan", "inf", "-inf", '"x"', "1e999", "[]", "{}", "-1", "0",
                             "100000000000000000000000000000", "true", '""', '"../../etc"',
                             '"' + "y" * 100_000 + '"', "[1, 2]", '{ a = 1 }', '"nan"',
                             '"Mars/Olympus"', "2021-01-01T00:00:00Z", "'''\nx\n'''"])


@st.composite
def mutated_config(draw: st.DrawFn, text: str) -> str:
    lines = text.rstrip("\n").split("\n")
    kind = draw(st.sampled_from(["value", "value", "value", "truncate", "unknown_key",
                                 "syntax", "duplicate_room", "secret", "model_file",
                                 "empty_rooms"]))
    values = [i for i, line in enumerate(lines) if " = " in line]
    if kind == "value":
        i = draw(st.sampled_from(values))
        lines[i] = lines[i].split(" = ")[0] + " = " + draw(TOML_JUNK)
    elif kind == "truncate":
        text = "\n".join(lines)
        return text[: draw(st.integers(0, len(text) - 1))]
    elif kind == "unknown_key":
        lines.insert(draw(st.sampled_from(values)), "colour = \"blue\"")
    elif kind == "syntax":
        i = draw(st.integers(0, len(lines) - 1))
        lines[i] = lines[i][: max(1, len(lines[i]) // 2)] + draw(st.sampled_from(
            ["[", "= =", "\"", "]]", "\\u00"]))
    elif kind == "duplicate_room":
        lines += ["[[rooms]]", 'name = "r1"']
    elif kind == "secret":
        lines.insert(1, 'api_token = "abcdefghijklmnopqrstuvwxyz"')
    elif kind == "model_file":
        i = next(i for i, line in enumerate(lines) if line.startswith("models = "))
        lines[i] = "models = " + draw(st.sampled_from(
            ['["/nonexistent.json"]', '["/"]', '["/dev/null"]', '[1]', '"m.json"']))
    else:
        lines = [line for line in lines if "rooms" not in line and not line.startswith(
            ("name", "models", "max_heat", "sensor", "lower", "upper"))]
    return "\n".join(lines) + "\n"


def _serve(path: Path) -> tuple[int, str]:
    return run(["serve", "--config", str(path)])


def test_the_base_configuration_is_good(config_text: str, scratch: Path,
                                        not_serving: None) -> None:
    path = scratch / "good.toml"
    path.write_text(config_text, encoding="utf-8")
    before = len(NotServing.runs)
    assert _serve(path)[0] == 0 and len(NotServing.runs) == before + 1


@pytest.mark.slow  # builds a runtime a file
@settings(COMMANDS, max_examples=80)
@given(data=st.data())
def test_serve_on_generated_configuration_files(config_text: str, scratch: Path,
                                                not_serving: None, data: st.DataObject) -> None:
    path = scratch / "config.toml"
    path.write_text(data.draw(mutated_config(config_text)), encoding="utf-8")
    assert_one_line_or_success(*_serve(path), "serve")


@pytest.mark.parametrize("junk", NOT_UTF8)
def test_serve_on_a_configuration_that_is_not_utf8(config_text: str, tmp_path: Path,
                                                   not_serving: None, junk: bytes) -> None:
    path = tmp_path / "config.toml"
    path.write_bytes(config_text.encode()[:30] + junk + config_text.encode()[30:])
    code, err = _serve(path)
    assert code == 2 and "cannot read: UnicodeDecodeError" in err


# -- the tiny files of tests/data ----------------------------------------------------------------

def _same(made: Any, kept: Any, where: str = "") -> None:
    """``made`` is ``kept``: the same keys, lengths and strings, numbers to rounding."""
    if isinstance(kept, dict):
        assert isinstance(made, dict) and made.keys() == kept.keys(), where
        for key in kept:
            _same(made[key], kept[key], f"{where}.{key}")
    elif isinstance(kept, list):
        assert isinstance(made, list) and len(made) == len(kept), where
        for i, (a, b) in enumerate(zip(made, kept, strict=True)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(kept, float) and not isinstance(made, bool):
        assert isinstance(made, (int, float)), where
        assert math.isclose(made, kept, rel_tol=1e-6, abs_tol=1e-9), (where, made, kept)
    else:
        assert made == kept, (where, made, kept)


@pytest.mark.slow  # trains the pair
def test_the_tiny_files_are_what_their_script_makes(tmp_path: Path) -> None:
    subprocess.run(["sh", str(MAKE_TINY_PAIR), str(tmp_path)], check=True, capture_output=True,
                   env={**os.environ, "PYTHON": sys.executable}, timeout=600)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        p.name for p in [TINY_TABLE, *TINY_PAIR])

    def cells(path: Path) -> list[list[Any]]:
        def cell(text: str) -> Any:
            with contextlib.suppress(ValueError):
                return float(text)
            return text
        return [[cell(c) for c in line.split(",")] for line in path.read_text().splitlines()]

    _same(cells(tmp_path / TINY_TABLE.name), cells(TINY_TABLE), TINY_TABLE.name)
    for kept in TINY_PAIR:
        made, expected = (json.loads(p.read_text()) for p in (tmp_path / kept.name, kept))
        for doc in (made, expected):  # when and how fast it ran
            del doc["created_at"], doc["training"]["seconds"]
        _same(made, expected, kept.name)
