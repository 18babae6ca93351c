"""Benchmark of the operator station (not a test): ``python -m tools.bench_station``.

Runs the station over three processes on the wall clock (Zenoh on loopback, the paper's
delay by default) with the page in headless Chromium driven by the scripted driver
(``?autopilot=1``: keyboard events from a law over what the page shows; ``--query``
for its reaction time and rate), once per mode,
and prints per run:

* the lap: completed, max |ΔY| and RMS ΔY (and, for comparison, the model operator's on
  the virtual clock with the same settings);
* input-to-wire latency: from a key event on the page (its ``KeyboardEvent.timeStamp`` as
  Unix time) to the first uplink message the station published after it had that input
  (the browser and the station share this machine's clock);
* the page's frame rate (requestAnimationFrame, as the page reports it with each input);
* the station process's CPU: its CPU time over its wall time (all its threads: the node,
  the web server, Zenoh).

``--screenshot FILE`` saves the page at ``--shot-at`` seconds into the first run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import threading
import time
from pathlib import Path

from common.config import load_config
from operator_side.station.config import StationConfig
from tools import runner


def drive(mode: str, args, shot: Path | None) -> dict:
    from playwright.sync_api import sync_playwright

    overrides = [f"vehicle.s_end_m={args.s_end}"] if args.s_end else []
    cfg = load_config(None, overrides, mode=mode, delay=args.delay, clock="wall",
                      transport="zenoh", out_dir=args.out_dir, seed=args.seed)
    cfg = dataclasses.replace(cfg, wall_origin_unix_us=time.time_ns() // 1000
                              + int(args.start_in * 1e6))
    station = StationConfig(port=runner.free_port())
    out: dict = {}

    def go():
        try:
            out["summary"] = runner.run(cfg, station=station)
        except BaseException as exc:
            out["error"] = exc

    worker = threading.Thread(target=go)
    worker.start()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium, headless=True)
        page = browser.new_page(viewport={"width": args.width, "height": args.height})
        end = time.monotonic() + 60
        while True:
            try:
                page.goto(station.url() + "?autopilot=1" + (f"&{args.query}" if args.query
                                                             else ""))
                break
            except Exception:
                if time.monotonic() > end or not worker.is_alive():
                    raise
                time.sleep(0.2)
        if shot is not None:
            while worker.is_alive() and (page.evaluate("srpt.view && srpt.view.t_s") or 0) \
                    < args.shot_at:
                page.wait_for_timeout(100)
            page.screenshot(path=str(shot))
        worker.join()
        browser.close()
    if "error" in out:
        raise out["error"]
    return out["summary"]


def model_lap(mode: str, args) -> dict:
    overrides = [f"vehicle.s_end_m={args.s_end}"] if args.s_end else []
    cfg = load_config(None, overrides, mode=mode, delay=args.delay, transport="inprocess",
                      out_dir=args.out_dir, seed=args.seed)
    return runner.run(cfg)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default="lad,srpt-actual", help="comma-separated modes")
    ap.add_argument("--delay", default="paper", help="link preset or TOML (default paper)")
    ap.add_argument("--s-end", type=float, default=0.0, help="end at this arc length, m "
                    "(default 0: the whole lap)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--start-in", type=float, default=15.0, help="s from launch to t = 0")
    ap.add_argument("--out-dir", default="runs/bench-station")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--screenshot", type=Path, default=None, metavar="FILE")
    ap.add_argument("--shot-at", type=float, default=14.0, metavar="S")
    ap.add_argument("--query", default="", help="more URL parameters of the scripted "
                    "driver, e.g. reaction=0.2&rate=10 (operator_side/station/static/"
                    "autopilot.js)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    rows = []
    for i, mode in enumerate(args.modes.split(",")):
        s = drive(mode, args, args.screenshot if i == 0 else None)
        st = json.loads((Path(s["run_dir"]) / "operator_result.json").read_text())["station"]
        m = model_lap(mode, args)
        rows.append({"mode": mode, "completed": s["completed"], "dy_max_m": s["dy_max_m"],
                     "dy_rms_m": s["dy_rms_m"], "safe_stops": s["safe_stops"],
                     "model_dy_max_m": m["dy_max_m"], "model_completed": m["completed"],
                     "latency_ms": st["input_to_wire_ms"], "page_fps": st["page_fps"],
                     "station_cpu": st["cpu_fraction"], "run_dir": s["run_dir"],
                     "clock_stats": s["clock_stats"]})
        r = rows[-1]
        lat, fps = r["latency_ms"] or {}, r["page_fps"] or {}
        print(f"{mode:<12} completed {s['completed']!s:<5} max|dY| {s['dy_max_m']:.2f} m "
              f"(model {m['dy_max_m']:.2f} m)  RMS {s['dy_rms_m']:.2f} m  safe stops "
              f"{s['safe_stops']}  key-to-wire median {lat.get('median', float('nan')):.1f} "
              f"ms p95 {lat.get('p95', float('nan')):.1f} ms (n {lat.get('n', 0)})  page "
              f"{fps.get('mean', float('nan')):.1f} fps  station CPU "
              f"{100 * (r['station_cpu'] or 0):.1f} %", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
