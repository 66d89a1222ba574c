"""Bad files to the commands, property-based: generated measurement tables (``train``), weather
files (``simulate-data --weather``), model artifacts (``bench-solver --model``) and
configuration files (``serve --config``, up to the point where it would start serving) —
truncated, huge, wrong types, NaN and infinities, wrong units, shuffled or duplicated rows,
missing or unknown keys. Each command either does its work (exit 0) or says what is wrong in one
line and exits with status 2; no exception ever escapes it.

The commands run in this process (``service.cli.main``) so that thousands of files take
seconds; ``test_startup_errors.py`` runs ``serve`` as a process on the worst of them. Files that
are not UTF-8 have tests of their own, marked where a module still lets the decoding error out.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.cli import main

pytestmark = pytest.mark.slow  # a real serve or many generated files: 10-60 s

FAST = settings(max_examples=40, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
NOT_UTF8 = (b"\xff\xfe\x00\x01", b"caf\xe9", b"\xc3\x28", b"\xed\xa0\x80")
HUGE_FIELD_BYTES = 200_000


def run(argv: list[str]) -> tuple[int, str]:
    """Exit status and stderr of one command; an escaping exception fails the test."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    return code, err.getvalue()


def assert_one_line_or_success(code: int, stderr: str, command: str) -> None:
    assert code in (0, 2), (code, stderr[-2000:])
    assert "Traceback" not in stderr
    if code == 2:
        errors = [line for line in stderr.splitlines() if line.startswith(f"icnn-mpc {command}:")]
        assert len(errors) == 1 and errors[0].startswith(f"icnn-mpc {command}: error: "), \
            stderr[-2000:]
        assert len(errors[0]) < 2000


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


# -- measurement tables to train -----------------------------------------------------------------

@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("table") / "data.csv"
    code, err = run(["simulate-data", "--out", str(path), "--start", "2021-05-01", "--days", "3",
                     "--seed", "2", "--mode", "cooling"])
    assert code == 0, err
    return path.read_text(encoding="utf-8")


def _train(path: Path, tmp: Path) -> tuple[int, str]:
    return run(["train", "--data", str(path), "--arch", "picnn", "--variant", "mpc",
                "--step-minutes", "20", "--epochs", "1", "--hidden", "3,3",
                "--out", str(tmp / "m.json")])


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("scratch")


@FAST
@given(data=st.data())
def test_train_on_generated_measurement_tables(table: str, scratch: Path,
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


# -- weather files to simulate-data --------------------------------------------------------------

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


def _simulate(path: Path, tmp: Path) -> tuple[int, str]:
    return run(["simulate-data", "--weather", str(path), "--start", "2021-05-01T06:00:00Z",
                "--days", "1", "--out", str(tmp / "sim.csv")])


def test_the_base_weather_file_is_good(weather: str, tmp_path: Path) -> None:
    path = tmp_path / "w.csv"
    path.write_text(weather, encoding="utf-8")
    assert _simulate(path, tmp_path)[0] == 0


@FAST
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
def model_20(model_pair: list[Path]) -> str:
    return model_pair[0].read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def table_file(table: str, scratch: Path) -> Path:
    path = scratch / "good-table.csv"
    path.write_text(table, encoding="utf-8")
    return path


def _bench(model: Path, table_file: Path, tmp: Path) -> tuple[int, str]:
    return run(["bench-solver", "--model", str(model), "--data", str(table_file), "--cases",
                "2", "--solvers", "clarabel", "--steps", "20:3", "--out",
                str(tmp / "bench.json")])


@settings(max_examples=60, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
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
def config_text(model_pair: list[Path], scratch: Path) -> str:
    models = ", ".join(json.dumps(str(p)) for p in model_pair)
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


@settings(max_examples=80, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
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
