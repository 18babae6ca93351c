"""The station on another host: proxy, vehicle and station in their own network namespaces
(tests/test_netns.py's three), the browser on a fourth machine's place — the proxy's
namespace, which reaches the station's address but is not the station's host.

The station serves on every interface (``--host 0.0.0.0``), so it demands its token: the
page without it is refused, with it the scripted driver drives 40 m through the paper's
delay on the wall clock. Chromium runs inside the namespace through ``ip netns exec``
(Playwright talks to it over inherited pipes, so no network is needed between them).
Needs root, iproute2, Playwright and Chromium; skipped with the reason otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import subprocess
import time
from pathlib import Path

import pytest

from common.config import EndpointConfig, load_config
from tests import test_netns as plain
from tests.test_station_browser import CHROMIUM
from tools import runner

netns = plain.netns  # the namespaces fixture (vehicle, proxy, operator)
pytestmark = pytest.mark.slow

PAGE_PORT = 8765
START_IN_S = 15.0  # time for the nodes to start and the browser to open the page


def _chromium_in(ns: str, tmp_path: Path) -> str:
    """An executable that starts Chromium inside namespace ``ns`` with its arguments."""
    wrapper = tmp_path / "chromium-in-ns"
    wrapper.write_text(f'#!/bin/sh\nexec ip netns exec {ns} {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper)


def test_a_browser_on_another_host_drives_with_the_token(netns, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="no playwright package: pip install -e '.[dev]'")
    if CHROMIUM is None:
        pytest.skip("no Chromium executable (apt-get install chromium, or set SRPT_CHROMIUM)")
    port = runner.free_port()
    base = load_config(None, ["vehicle.s_end_m=40.0", "vehicle.max_time_s=60.0"],
                       mode="srpt-actual", transport="zenoh", clock="wall", delay="paper",
                       out_dir=str(tmp_path))
    zenoh = dataclasses.replace(
        base.zenoh,
        proxy=EndpointConfig(listen=(f"tcp/{plain.PROXY_V_IP}:{port}",
                                     f"tcp/{plain.PROXY_O_IP}:{port}")),
        vehicle=EndpointConfig(connect=(f"tcp/{plain.PROXY_V_IP}:{port}",)),
        operator=EndpointConfig(connect=(f"tcp/{plain.PROXY_O_IP}:{port}",)))
    cfg, run_dir = runner.prepare_run(dataclasses.replace(
        base, zenoh=zenoh, wall_origin_unix_us=time.time_ns() // 1000 + int(START_IN_S * 1e6)))
    token = secrets.token_urlsafe(24)
    ring = runner.run_keyring(cfg)
    commands = {
        "netem": (netns["proxy"], runner.node_command("netem", run_dir)),
        "vehicle": (netns["vehicle"], runner.node_command("vehicle", run_dir)),
        "operator": (netns["operator"], [*runner.node_command("station", run_dir), "--host",
                                         "0.0.0.0", "--port", str(PAGE_PORT),  # noqa: S104
                                         f"--token={token}"])}  # (it may start with "-")
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role, (ns, cmd) in commands.items():
            with open(run_dir / f"{role}.stderr", "w") as err:
                procs[role] = subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=err,
                                               stderr=subprocess.STDOUT,
                                               env=runner.node_env(ring, role))
        page_url = f"http://{plain.OPERATOR_IP}:{PAGE_PORT}/"
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=_chromium_in(netns["proxy"], tmp_path),
                                        headless=True)
            page = browser.new_page(viewport={"width": 960, "height": 600})
            end = time.monotonic() + START_IN_S
            while True:  # the station's server comes up with its node
                try:
                    refused = page.goto(page_url)
                    break
                except Exception:
                    if time.monotonic() > end or procs["operator"].poll() is not None:
                        raise
                    time.sleep(0.2)
            assert refused.status == 403 and "access token" in page.content()
            assert page.goto(f"{page_url}?token={token}&autopilot=1").status == 200
            rc = {role: procs[role].wait(timeout=90) for role in ("vehicle", "operator",
                                                                  "netem")}
            steps = page.evaluate("srpt.autopilot.steps")
            browser.close()
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    logs = {r: (run_dir / f"{r}.stderr").read_text()[-1500:] for r in commands}
    assert rc == {"vehicle": 0, "operator": 0, "netem": 0}, logs
    summary = runner.summarize(cfg, run_dir, 1.0)
    station = json.loads((run_dir / "operator_result.json").read_text())["station"]
    print(f"\nstation in another namespace: 40 m, max|dY| {summary['dy_max_m']:.2f} m, "
          f"safe stops {summary['safe_stops']}, page inputs {station['inputs']}, refused "
          f"{station['refused_requests']}, scripted-driver steps {steps}")
    assert summary["completed"] and summary["messages"]["rejected"] == 0, summary
    assert station["refused_requests"] >= 1 and station["inputs"] > 100
    assert station["connections"] >= 1 and steps > 100
