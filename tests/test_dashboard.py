"""The dashboard: its files come from the service alone, the band and today's energy have known
answers, the files reach a wheel, and, in headless Chromium against a running site (serve,
sim-room, mosquitto), the plot fills, the page updates itself, and an override made on the page
reaches the broker and ends there."""

from __future__ import annotations

import html.parser
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import pytest
from fastapi.testclient import TestClient
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.support.ui import Select

from conftest import Broker
from models.timebase import parse_utc
from service.api.app import create_app
from service.api.routes.dashboard import STATIC
from service.clock import SimClock
from service.config import ComfortSettings, RoomSettings, Settings, StoreSettings
from service.controller import local_midnight_s
from service.runtime import Runtime
from service_harness import (
    REPO,
    TOKEN,
    Process,
    Recorder,
    Serve,
    TimeBase,
    demo_model_pair,
    free_port,
    wait_for,
    write_config,
)

SVG_NAMESPACE = "http://www.w3.org/2000/svg"
T0 = datetime(2021, 7, 1, 23, 0, tzinfo=UTC).timestamp()  # 01:00 on 2 July in Zurich


def _utc(text: str) -> float:
    return datetime.fromisoformat(text).replace(tzinfo=UTC).timestamp()


def _runtime(tmp_path: Path, rooms: list[RoomSettings]) -> Runtime:
    settings = Settings(site="t", rooms=rooms, store=StoreSettings(path=tmp_path / "s.sqlite"),
                        api_token=TOKEN)  # type: ignore[arg-type]
    return Runtime.create(settings, SimClock(T0, 1.0, 0.0, wall_time=lambda: 0.0),
                          connect=False)


@pytest.fixture
def api(tmp_path: Path) -> Iterator[tuple[TestClient, Runtime]]:
    comfort = ComfortSettings(lower_c=21.0, upper_day_c=26.0, upper_night_c=24.0,
                              day_start_h=7.0, day_end_h=21.5)
    runtime = _runtime(tmp_path, [RoomSettings(name="r1", comfort=comfort)])
    runtime.rooms["r1"].restore(T0)
    with TestClient(create_app(runtime, manage=False)) as client:
        yield client, runtime
    runtime.store.close()


# -- served by the service alone -----------------------------------------------------------------
class _Links(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.links += [v for k, v in attrs if k in ("src", "href", "action") and v is not None]


def test_the_page_loads_nothing_from_elsewhere(api: tuple[TestClient, Runtime]) -> None:
    client, _ = api
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    csp = page.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "script-src 'self'" in csp
    assert "connect-src 'self'" in csp and "style-src 'self'" in csp
    parser = _Links()
    parser.feed(page.text)
    assert {"static/dashboard.js", "static/dashboard.css"} <= set(parser.links)
    for link in parser.links:  # relative to this service, or inline data
        assert not re.match(r"^[a-z][a-z0-9+.-]*:|^//", link) or link.startswith("data:"), link
    texts = {"index.html": page.text}
    for name, kind in (("dashboard.js", "text/javascript"), ("dashboard.css", "text/css")):
        r = client.get(f"/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(kind)
        texts[name] = r.text
    for name, text in texts.items():
        urls = set(re.findall(r"[a-z]+://[^\s\"'`)]+", text)) - {SVG_NAMESPACE}
        assert not urls, (name, urls)
        assert "@import" not in text and "url(" not in text, name
        assert TOKEN not in text
    assert not re.search(r"\bimport\s*\(|\bimportScripts\b|\beval\s*\(", texts["dashboard.js"])


def test_only_the_static_directory_is_served(api: tuple[TestClient, Runtime]) -> None:
    client, _ = api
    for path in ("/static/nope.js", "/static/..%2Fapp.py", "/static/%2e%2e%2fdeps.py",
                 "/static/.hidden", "/static/index"):
        assert client.get(path).status_code == 404, path
    names = {p.name for p in STATIC.iterdir()}
    assert {"index.html", "dashboard.js", "dashboard.css"} <= names


def test_the_band_is_the_controllers(api: tuple[TestClient, Runtime]) -> None:
    client, _ = api
    # Zurich is UTC+2 in July: the day bound (26 C) from 07:00 to 21:30 local = 05:00 to 19:30 Z
    r = client.get("/dashboard/band", params={"room": "r1", "since": "2021-07-01T04:50:00Z",
                                              "until": "2021-07-01T19:40:00Z"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["timezone"] == "Europe/Zurich" and body["step_s"] == 300
    upper = dict(zip(body["time_s"], body["upper_c"], strict=True))
    assert upper[_utc("2021-07-01T04:55:00")] == 24.0
    assert upper[_utc("2021-07-01T05:00:00")] == 26.0
    assert upper[_utc("2021-07-01T19:25:00")] == 26.0
    assert upper[_utc("2021-07-01T19:30:00")] == 24.0
    assert set(body["lower_c"]) == {21.0}
    assert body["time_s"][0] == _utc("2021-07-01T04:50:00")
    assert body["time_s"][-1] >= _utc("2021-07-01T19:40:00")
    bad = [({"room": "nope", "since": "2021-07-01T00:00:00Z", "until": "2021-07-01T01:00:00Z"},
            404),
           ({"room": "r1", "since": "2021-07-01T00:00:00", "until": "2021-07-01T01:00:00Z"}, 422),
           ({"room": "r1", "since": "2021-07-02T00:00:00Z", "until": "2021-07-01T00:00:00Z"}, 422),
           ({"room": "r1", "since": "2021-07-01T00:00:00Z", "until": "2021-07-20T00:00:00Z"}, 422)]
    for params, code in bad:
        assert client.get("/dashboard/band", params=params).status_code == code, params


def test_local_midnight_follows_daylight_saving() -> None:
    zurich = ZoneInfo("Europe/Zurich")
    assert local_midnight_s(_utc("2021-07-01T23:00:00"), zurich) == _utc("2021-07-01T22:00:00")
    assert local_midnight_s(_utc("2021-07-01T21:59:59"), zurich) == _utc("2021-06-30T22:00:00")
    # the days daylight saving time starts and ends: midnight was still on the other offset
    assert local_midnight_s(_utc("2021-03-28T12:00:00"), zurich) == _utc("2021-03-27T23:00:00")
    assert local_midnight_s(_utc("2021-10-31T12:00:00"), zurich) == _utc("2021-10-30T22:00:00")
    assert local_midnight_s(_utc("2021-07-01T12:00:00"), ZoneInfo("UTC")) == _utc(
        "2021-07-01T00:00:00")


def test_energy_today_sums_the_periods_since_local_midnight(
        api: tuple[TestClient, Runtime]) -> None:
    client, runtime = api
    room = runtime.rooms["r1"]
    # one heat_energy reading per 20-minute period, a minute before each grid instant; the
    # period ending at 22:00Z (local midnight) belongs to yesterday
    energy = {"21:40": -0.5, "22:00": -0.25, "22:20": -0.125, "22:40": 0.0625, "23:00": -0.0625}
    for hm, kwh in energy.items():
        t0 = _utc(f"2021-07-01T{hm}:00")
        assert room.inputs.accept_sensor("heat_energy", kwh, t0 - 60, t0 - 60) is None
        runtime.run_cycle(int(t0), t0)
    e = client.get("/status").json()["rooms"]["r1"]["energy_today"]
    assert e == {"since": "2021-07-01T22:00:00Z", "until": "2021-07-01T23:00:00Z",
                 "cooling_kwh": 0.1875, "heating_kwh": 0.0625, "periods": 3}
    assert client.get("/status").json()["timezone"] == "Europe/Zurich"


@pytest.mark.slow
def test_the_static_files_reach_a_wheel(tmp_path: Path) -> None:
    """A non-editable install has the page: setuptools' package data, checked in the wheel."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for package in ("models", "service"):
        shutil.copytree(REPO / package, src / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-index",
                          "--no-build-isolation", "-q", "-w", str(tmp_path), str(src)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("icnn_mpc-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"service/api/static/{p.name}" for p in STATIC.iterdir() if p.is_file()}
    assert expected and expected <= names, expected - names


# -- end to end, in headless Chromium ----------------------------------------------------------
SPEED = 1800.0  # a control cycle every 0.67 s; the 8 h warm-up takes 16 s
BASE = "icnn-mpc/dash/umar"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--window-size=1280,1800")


def _chromium() -> tuple[str, str] | None:
    """(browser, driver) of Debian's chromium and chromium-driver, if installed."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver") or (
        "/usr/lib/chromium/chromedriver" if Path("/usr/lib/chromium/chromedriver").is_file()
        else None)
    return (browser, driver) if browser and driver else None


@pytest.fixture(scope="session")
def demo_models(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The demo's model pair, trained once per session (tests/test_demo.py shares the cache)."""
    return demo_model_pair(tmp_path_factory.getbasetemp() / "demo")


class Page:
    """The dashboard in headless Chromium, and what the tests read from it."""

    def __init__(self, browser: str, driver: str, profile: Path, log: Path) -> None:
        options = webdriver.ChromeOptions()
        options.binary_location = browser
        for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
            options.add_argument(flag)
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(options=options,
                                       service=Service(driver, log_output=str(log)))
        self.driver.set_page_load_timeout(30)

    def css(self, selector: str) -> Any:
        return self.driver.find_element("css selector", selector)

    # The page redraws its charts on every poll, so elements are read in one script call
    # (a found element may be replaced before a second call reads it).
    def text(self, selector: str) -> str:
        """The element's text as the page set it; "" while the page has not built it yet."""
        return str(self.driver.execute_script(
            "const e = document.querySelector(arguments[0]); return e ? e.textContent : '';",
            selector))

    def attr(self, selector: str, name: str) -> str:
        return str(self.driver.execute_script(
            "const e = document.querySelector(arguments[0]);"
            "return e ? e.getAttribute(arguments[1]) || '' : '';", selector, name))

    def rows(self, selector: str) -> int:
        return int(self.driver.execute_script(
            "return document.querySelectorAll(arguments[0]).length;", selector))

    def count(self, chart: str, series: str) -> int:
        return int(self.attr(f"svg[data-chart={chart}] [data-series={series}]", "data-n") or 0)

    def severe_console(self) -> list[str]:
        """Errors in the browser's console (script errors, refused loads), less the 401 of the
        wrong token and the 422 of the too long reason that the test sends on purpose."""
        return [e["message"] for e in self.driver.get_log("browser")
                if e["level"] == "SEVERE" and "status of 401" not in e["message"]
                and not ("/override" in e["message"] and "status of 422" in e["message"])]

    def quit(self) -> None:
        self.driver.quit()


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None,
                    reason="chromium and chromium-driver are not installed (deploy/setup.sh --dev)")
def test_the_dashboard_in_chromium(mosquitto_broker: Broker, demo_models: list[Path],
                                   tmp_path: Path) -> None:
    found = _chromium()
    assert found is not None
    api_port = free_port()
    config = write_config(
        tmp_path / "controller.toml", broker_port=mosquitto_broker.port, api_port=api_port,
        store=tmp_path / "store.sqlite", site="dash",
        rooms=[{"name": "umar", "base": BASE, "models": [str(p) for p in demo_models],
                "max_heat_kwh": 0.25}])
    recorder = Recorder(mosquitto_broker.host, mosquitto_broker.port, [f"{BASE}/valve/command"])
    page = Page(*found, Path(tempfile.mkdtemp(dir=tmp_path)), tmp_path / "chromedriver.log")
    clock = TimeBase.now("2021-07-10T00:00:00Z", SPEED)
    # a gateway every 5 minutes, and no interval in the settings: the controller learns it
    room = Process(["sim-room", "--port", str(mosquitto_broker.port), "--base", BASE,
                    "--seed", "3", "--publish-interval", "300", *clock.args()],
                   tmp_path / "sim-room.log")
    serve = Serve(config, clock, api_port, tmp_path / "serve.log")
    try:
        serve.wait_healthy()
        _check_live_page(page, serve)
        _check_override_round_trip(page, serve, recorder, clock)
        assert page.severe_console() == []
    finally:
        page.quit()
        assert serve.stop() == 0, serve.output()[-3000:]
        room.stop()
        recorder.close()


def _check_live_page(page: Page, serve: Serve) -> None:
    d = page.driver
    d.get(f"{serve.url}/?poll=300&history_poll=1000")
    d.execute_script("window.__loadedOnce = 'yes';")  # gone if the page ever reloads
    # the thermostat decides while the history fills; the reason says how far it is
    wait_for(lambda: "warming up" in page.text("[data-room=umar] [data-field=reason]"), 15,
             "the warm-up on the page", every_s=0.2)
    assert page.text("[data-room=umar] [data-field=mode]") == "thermostat"
    # a room with hand-placed models does not commission itself, and the page says so
    assert page.text("[data-room=umar] [data-field=lifecycle]") == \
        "off: the models of the settings"
    # and it measures how much its models' pulses swing it (none yet while it warms up)
    assert page.text("[data-room=umar] [data-field=pulse]").startswith(
        "pulses of 1200 s: swing being measured")
    age = "[data-room=umar] tr[data-signal=room_temperature] td.age"
    ages = {page.attr(age, "data-age-s")}
    clocks = {page.attr("#clock", "data-now")}
    deadline = time.monotonic() + 5
    while (len(ages) < 3 or len(clocks) < 3) and time.monotonic() < deadline:
        time.sleep(0.3)
        ages.add(page.attr(age, "data-age-s"))
        clocks.add(page.attr("#clock", "data-now"))
    assert len(ages) >= 3 and len(clocks) >= 3, (ages, clocks)
    # the MPC's own reason beside it (between cycles its safety floor may hand the room to
    # the thermostat, "floor: ..."; the page shows that as it comes)
    wait_for(lambda: page.text("[data-room=umar] [data-field=mode]") == "mpc"
             and page.text("[data-room=umar] [data-field=reason]").startswith("mpc:"), 40,
             "the page to show the MPC in charge", every_s=0.2)
    wait_for(lambda: page.count("temperature", "predicted") >= 6, 10, "the plan on the plot")
    assert page.text("[data-room=umar] tr[data-signal=room_temperature] td.max") == \
        "10 min (learned: every 5 min)"
    assert d.execute_script("return window.__loadedOnce;") == "yes"
    # the plot has data: the history since the start, the band, the plan and the inputs
    assert page.count("temperature", "measured") >= 20
    assert page.count("temperature", "band") >= 20
    assert page.count("temperature", "predicted-points") == 5
    assert page.count("duty", "duty") >= 20 and page.count("heat", "metered") >= 20
    assert page.count("heat", "planned") == 6
    path = page.attr("svg[data-chart=temperature] [data-series=measured]", "d")
    assert path.startswith("M") and path.count("L") >= 19
    assert page.rows("[data-room=umar] table.plan tbody tr") == 5
    status = serve.status("umar")
    shown = page.attr("[data-room=umar] [data-field=energy]", "data-kwh")
    assert shown != "" and status["energy_today"]["periods"] > 0


def _command_after(recorder: Recorder, sim_s: float, mode: str) -> bool:
    return any(c["mode"] == mode and parse_utc(str(c["ts"])) >= sim_s
               for c in recorder.commands())


def _mpc_on_page(page: Page, room: str) -> bool:
    """The page shows the MPC deciding: its mode, or its safety floor's reason (between cycles
    the floor hands the room to the thermostat while it is out of the band)."""
    reason = page.text(f"{room} [data-field=reason]")
    return page.text(f"{room} [data-field=mode]") == "mpc" or reason.startswith("floor:")


def _check_override_round_trip(page: Page, serve: Serve, recorder: Recorder,
                               clock: TimeBase) -> None:
    d = page.driver
    room = "[data-room=umar]"
    # without a token the page asks for one; a wrong token is refused and forgotten
    page.css(f"{room} .override-set").click()
    wait_for(lambda: "token" in page.text(f"{room} .override-msg"), 5, "the request for a token")
    page.css("#token").send_keys("wrong-token-0123456789")
    page.css("#token-use").click()
    page.css(f"{room} .override-set").click()
    wait_for(lambda: "refused" in page.text(f"{room} .override-msg"), 5, "the refusal")
    assert serve.status("umar")["override"] is None
    assert d.execute_script("return window.sessionStorage.getItem('icnn-mpc-api-token');") is None
    # the right token, an override for 24 h: a thermostat command reaches the broker
    page.css("#token").send_keys(TOKEN)
    page.css("#token-use").click()
    assert TOKEN not in d.page_source
    reason = page.css(f"{room} .override-reason")
    # a reason the API refuses (over 200 characters, past the field's own limit): its problem
    # in words, nothing set
    d.execute_script("arguments[0].value = arguments[1];", reason, "x" * 201)
    page.css(f"{room} .override-set").click()
    wait_for(lambda: "body.reason:" in page.text(f"{room} .override-msg"), 5, "the 422 shown")
    assert "object Object" not in page.text(f"{room} .override-msg")
    assert serve.status("umar")["override"] is None
    reason.clear()
    reason.send_keys("window cleaning")
    Select(page.css(f"{room} .override-hours")).select_by_value("24")
    asked_s = clock.now_s()
    page.css(f"{room} .override-set").click()
    wait_for(lambda: _command_after(recorder, asked_s, "thermostat"), 10,
             "a thermostat command on the broker")
    override = serve.status("umar")["override"]
    assert override["reason"] == "window cleaning" and override["actor"] == "127.0.0.1"
    assert parse_utc(override["until"]) == pytest.approx(asked_s + 86400, abs=SPEED * 5)
    wait_for(lambda: "127.0.0.1" in page.text(f"{room} [data-field=override]"), 5,
             "who set the override")
    shown = page.text(f"{room} [data-field=override]")
    assert "window cleaning" in shown and "until" in shown and "until ended" not in shown
    wait_for(lambda: page.text(f"{room} [data-field=mode]") == "thermostat", 5, "thermostat")
    # ending it on the page gives the room back to the MPC
    ended_s = clock.now_s()
    page.css(f"{room} .override-end").click()
    wait_for(lambda: _command_after(recorder, ended_s, "mpc"), 15, "an MPC command after the end")
    wait_for(lambda: _mpc_on_page(page, room), 10, "the MPC on the page")
    assert serve.status("umar")["override"] is None
    assert "No override" in page.text(f"{room} [data-field=override]")
