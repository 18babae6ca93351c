"""The operator station in a browser: Playwright driving the system Chromium (issue 15).

The page loads and draws the track and the car, key presses reach the station and turn the
car, the dead-man (keys released, page hidden) stops it, the page reconnects after its link
drops, the token is required when one is set, and a scripted driver in the page completes
150 m in lad and in srpt-actual on the wall clock over three processes. Skipped only where
no browser can be had (no ``playwright`` package, no Chromium executable).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from common.config import load_config
from operator_side.station.config import StationConfig
from tools import runner

pytestmark = pytest.mark.slow

CHROMIUM = os.environ.get("SRPT_CHROMIUM") or shutil.which("chromium") or shutil.which(
    "chromium-browser")


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="no playwright package: pip install -e '.[dev]'")
    if CHROMIUM is None:
        pytest.skip("no Chromium executable (apt-get install chromium, or set SRPT_CHROMIUM)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True)
        yield b
        b.close()


def _wait(page, expr: str, timeout_s: float, what: str):
    """Poll a JavaScript expression on the page until it is truthy."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = page.evaluate(expr)
        if value:
            return value
        page.wait_for_timeout(50)
    raise AssertionError(f"{what}: not within {timeout_s:g} s ({expr})")


class _Run:
    """``runner.run`` with the station, in a thread; the page is opened by the test."""

    def __init__(self, tmp_path: Path, start_in_s: float, overrides: list[str], **settings):
        cfg = load_config(None, overrides, clock="wall", out_dir=str(tmp_path), **settings)
        self.cfg = dataclasses.replace(cfg, wall_origin_unix_us=time.time_ns() // 1000
                                       + int(start_in_s * 1e6))
        self.station = StationConfig(port=runner.free_port())
        self.summary: dict | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._go, daemon=True)
        self.thread.start()

    def _go(self):
        try:
            self.summary = runner.run(self.cfg, station=self.station)
        except BaseException as exc:  # reported by join()
            self.error = exc

    def open(self, page, query: str = "", timeout_s: float = 60.0):
        end = time.monotonic() + timeout_s
        while True:  # the station's server comes up with its node (a process of its own)
            try:
                page.goto(self.station.url() + query)
                return
            except Exception:
                if time.monotonic() > end or not self.thread.is_alive():
                    raise
                time.sleep(0.2)

    def join(self, timeout_s: float) -> dict:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "the run did not end"
        if self.error is not None:
            raise self.error
        return self.summary


def test_page_draws_turns_stops_reconnects_in_process(browser, tmp_path):
    from PIL import Image

    run = _Run(tmp_path, 6.0, ["vehicle.max_time_s=24.0", "vehicle.off_course_m=0.0"],
               mode="lad", delay="paper",
               transport="inprocess")
    page = browser.new_page(viewport={"width": 960, "height": 600})
    run.open(page)
    _wait(page, "srpt.connected && srpt.hello", 10, "page connected")
    page.keyboard.down("ArrowUp")  # the dead-man pedal, before the start
    _wait(page, "srpt.view && srpt.view.car && srpt.view.engaged", 15, "driving")
    # the canvas shows the car and the track: pixels of a screenshot
    shot = page.screenshot()
    (tmp_path / "station.png").write_bytes(shot)
    img = Image.open(io.BytesIO(shot)).convert("RGB")
    cx, cy = page.evaluate("srpt.carScreen()")
    box = img.crop((round(cx - 40), round(cy - 40), round(cx + 40), round(cy + 40)))
    car = sum(n for n, c in box.getcolors(6400) if c == (0xE8, 0xEE, 0xF7))
    assert car > 600, car  # the car body (4.4 m × 1.8 m at 14 px/m, less its windscreen)
    colours = img.getcolors(maxcolors=1 << 20)
    band = sum(n for n, c in colours if c == (85, 85, 90))  # the dry road's surface band
    assert band > 2000, band
    # key presses reach the station, which steers; the car turns right (the course turns left)
    page.keyboard.down("ArrowRight")
    page.wait_for_timeout(700)
    page.keyboard.up("ArrowRight")
    _wait(page, "srpt.view.steer_cmd_rad < -0.2", 3, "the station sends a right steer")
    _wait(page, "srpt.view.car.yaw < -0.1", 5, "the car turns right")
    assert page.evaluate("srpt.view.input_seq") > 0
    # dead-man: no input → the station stops sending → the vehicle's watchdog stops the car
    page.keyboard.down("Space")  # centre the steering (a key: still input) ...
    page.keyboard.up("Space")
    page.keyboard.up("ArrowUp")  # ... then let go of everything
    _wait(page, "!srpt.view.engaged", 2, "station stops sending")
    _wait(page, "srpt.view.safe_stop", 3, "the vehicle stops safely")
    page.keyboard.down("ArrowUp")
    _wait(page, "srpt.view.engaged && !srpt.view.safe_stop", 4, "driving again")
    # the page hidden, the pedal held: the dead-man again
    page.evaluate("""Object.defineProperty(document, 'visibilityState',
                     {configurable: true, get: () => 'hidden'});
                     document.dispatchEvent(new Event('visibilitychange'))""")
    _wait(page, "!srpt.view.engaged", 2, "hidden page: station stops sending")
    page.evaluate("delete document.visibilityState")
    _wait(page, "srpt.view.engaged", 2, "visible again: sending")
    # a blip: the link drops and the page reconnects by itself
    n = page.evaluate("srpt.reconnects")
    page.evaluate("srpt.ws.close()")
    _wait(page, f"srpt.reconnects > {n} && srpt.connected && srpt.hello", 5, "reconnected")
    _wait(page, "srpt.view.engaged", 3, "driving after the blip")
    # a gamepad (the standard mapping: left stick, right trigger) instead of the keyboard
    page.keyboard.up("ArrowUp")
    page.evaluate("""navigator.getGamepads = () => [{connected: true, id: 'test pad',
        axes: [-0.3, 0, 0, 0], buttons: Array.from({length: 17}, (_, i) =>
        ({pressed: i === 7, value: i === 7 ? 1 : 0}))}]""")
    _wait(page, "srpt.input.source === 'gamepad' && srpt.view.engaged", 3, "gamepad drives")
    _wait(page, "Math.abs(srpt.view.steer_cmd_rad - 0.3 * 35 * Math.PI / 180) < 1e-9", 3,
          "the stick's -0.3 (left) is a steer of 0.3 × 35° left")
    page.keyboard.down("ArrowUp")
    page.evaluate("navigator.getGamepads = () => []")
    assert page.evaluate("srpt.view.t_s") < 22.0, "the run is too near its end for the test"
    assert page.evaluate("srpt.drawError") is None
    page.keyboard.up("ArrowUp")
    summary = run.join(60)
    page.close()
    run_dir = Path(summary["run_dir"])
    events = json.loads((run_dir / "vehicle_result.json").read_text())["events"]
    assert [e[1] for e in events].count("safe_stop") >= 1
    station = json.loads((run_dir / "operator_result.json").read_text())["station"]
    assert station["deadman_stops"] >= 2 and station["connections"] >= 2  # (the blip is
    # shorter than the dead-man's 0.5 s)
    rows = list(csv.DictReader((run_dir / "station_inputs.csv").open()))
    assert len(rows) >= station["inputs"] > 300  # (the page sends until the server closes)
    assert {r["source"] for r in rows} >= {"keyboard"}
    assert max(float(r["steer"]) for r in rows) > 0.5


def test_token_is_required_when_set(browser):
    from operator_side.station.server import StationServer

    server = StationServer("127.0.0.1", 0, "T" * 24, lambda obj, t: None,
                           lambda: {"mode": "lad", "track": {"regions": []}})
    server.start()
    page = browser.new_page()
    try:
        resp = page.goto(f"http://127.0.0.1:{server.port}/")
        assert resp.status == 403 and "access token" in page.content()
        resp = page.goto(server.url)
        assert resp.status == 200
        _wait(page, "srpt.connected && srpt.hello && srpt.hello.mode === 'lad'", 5,
              "page with the token connects")
        page.goto(f"http://127.0.0.1:{server.port}/?token=" + "x" * 24)
        assert "access token" in page.content()  # a wrong token, even with the cookie set
    finally:
        page.close()
        server.close()


@pytest.mark.parametrize("mode, speed_kph", [("lad", 15.0), ("srpt-actual", 22.0)])
def test_scripted_driver_completes_150_m_over_three_processes(browser, tmp_path, mode,
                                                              speed_kph):
    """Through the paper's delay. lad at 15 km/h: at 22 km/h the look-ahead loop through
    that delay is marginal (the model's own lad leaves the road in C with 50 ms more
    uplink delay), and the station adds ~20-50 ms (input to wire) plus the page's
    reaction; on a loaded machine the scripted driver then fails about half the time
    (``python -m tools.bench_station`` measures it at 22 km/h)."""
    from tools.cli import main

    port, out = runner.free_port(), tmp_path / "summary.json"
    argv = ["run", "--operator", "human", "--mode", mode, "--delay", "paper",
            "--port", str(port), "--start-in", "12", "--out-dir", str(tmp_path),
            "--summary", str(out), "--json", "--set", "vehicle.s_end_m=150.0",
            "--set", "vehicle.max_time_s=60.0", "--set", f"vehicle.speed_kph={speed_kph}"]
    rc: list[int] = []
    cli = threading.Thread(target=lambda: rc.append(main(argv)), daemon=True)
    cli.start()  # srpt run --operator human: proxy, vehicle and station processes
    page = browser.new_page(viewport={"width": 960, "height": 600})
    end = time.monotonic() + 60
    while True:
        try:
            page.goto(f"http://127.0.0.1:{port}/?autopilot=1")
            break
        except Exception:
            if time.monotonic() > end or not cli.is_alive():
                raise
            time.sleep(0.2)
    cli.join(120)
    assert not cli.is_alive(), "srpt run did not end"
    steps = page.evaluate("srpt.autopilot.steps")
    page.close()
    summary = json.loads(out.read_text())
    assert rc == [0] and summary["completed"], summary
    assert summary["mode"] == mode and summary["clock"] == "wall"
    print(f"{mode}: 150 m, max|dY| {summary['dy_max_m']:.2f} m, safe stops "
          f"{summary['safe_stops']}, scripted-driver steps {steps}")
    run_dir = Path(summary["run_dir"])
    station = json.loads((run_dir / "operator_result.json").read_text())["station"]
    assert station["inputs"] > 200
    assert (run_dir / "station_inputs.csv").exists()
    assert main(["report", str(run_dir)]) == 0
