"""Separate hosts on one machine: vehicle, proxy and operator in their own network namespaces.

Three namespaces joined by two veth pairs, so the only path between the vehicle and the
operator is through the proxy's namespace, which does not forward (DESIGN.md: no netem
qdisc here, but namespaces with veth pairs work)::

    vehicle ns 10.231.1.1 ── 10.231.1.2 proxy ns 10.231.2.1 ── 10.231.2.2 operator ns

A short virtual-clock run across them must equal the in-process run byte for byte. Needs
root (CAP_SYS_ADMIN) and iproute2; skipped with the reason otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.config import EndpointConfig, load_config
from tools import runner

pytestmark = pytest.mark.slow

NET_V, NET_O = "10.231.1", "10.231.2"  # vehicle<->proxy and proxy<->operator /24s
VEHICLE_IP, PROXY_V_IP = f"{NET_V}.1", f"{NET_V}.2"
PROXY_O_IP, OPERATOR_IP = f"{NET_O}.1", f"{NET_O}.2"
OVERRIDES = ["vehicle.s_end_m=40.0"]
SEED = 17
RUN_TIMEOUT_S = 120.0


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=15)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()}")
    return r


@pytest.fixture(scope="module")
def netns():
    """{"vehicle", "proxy", "operator"} → namespace name; deleted afterwards, always."""
    if shutil.which("ip") is None:
        pytest.skip("iproute2's `ip` command is not installed")
    tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"  # unique; veth names <= 15 chars
    names = {"vehicle": f"srpt-v-{tag}", "proxy": f"srpt-p-{tag}",
             "operator": f"srpt-o-{tag}"}
    created: list[str] = []
    try:
        for ns in names.values():
            r = ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"`ip netns add` failed (needs root / CAP_SYS_ADMIN): "
                            f"{r.stderr.strip()}")
            created.append(ns)
        v, p, o = names["vehicle"], names["proxy"], names["operator"]
        for (ns_a, if_a, ip_a), (ns_b, if_b, ip_b) in (
                ((v, f"sv{tag}", VEHICLE_IP), (p, f"spv{tag}", PROXY_V_IP)),
                ((p, f"spo{tag}", PROXY_O_IP), (o, f"so{tag}", OPERATOR_IP))):
            # both ends created inside their namespaces: nothing is left in the root one
            ip("link", "add", if_a, "netns", ns_a, "type", "veth", "peer", "name", if_b,
               "netns", ns_b)
            for ns, ifname, addr in ((ns_a, if_a, ip_a), (ns_b, if_b, ip_b)):
                ip("-n", ns, "addr", "add", f"{addr}/24", "dev", ifname)
                ip("-n", ns, "link", "set", ifname, "up")
        for ns in created:
            ip("-n", ns, "link", "set", "lo", "up")
        yield names
    finally:
        for ns in created:
            ip("netns", "del", ns, check=False)
        left = set(ip("netns", "list", check=False).stdout.split())
        assert not left & set(created), "namespaces left behind"


PROBE = """
import errno, socket, sys
s = socket.socket()
s.settimeout(3)
try:
    s.connect((sys.argv[1], int(sys.argv[2])))
    print("CONNECTED")
except OSError as e:
    print(errno.errorcode.get(e.errno, "TIMEOUT" if isinstance(e, TimeoutError) else str(e)))
"""


def tcp_probe(ns: str, addr: str, port: int = 9) -> str:
    """From ``ns``, TCP-connect to ``addr``: ECONNREFUSED means the host answered (nothing
    listens on the port), ENETUNREACH that there is no route."""
    r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", PROBE, addr, str(port)],
                       capture_output=True, text=True, timeout=15)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_vehicle_and_operator_reach_only_the_proxy(netns):
    v, p, o = netns["vehicle"], netns["proxy"], netns["operator"]
    assert tcp_probe(v, PROXY_V_IP) == "ECONNREFUSED"
    assert tcp_probe(o, PROXY_O_IP) == "ECONNREFUSED"
    assert tcp_probe(p, VEHICLE_IP) == "ECONNREFUSED"
    assert tcp_probe(p, OPERATOR_IP) == "ECONNREFUSED"
    assert tcp_probe(v, OPERATOR_IP) == "ENETUNREACH"
    assert tcp_probe(o, VEHICLE_IP) == "ENETUNREACH"
    assert tcp_probe(v, PROXY_O_IP) == "ENETUNREACH"  # not even the proxy's far side
    assert tcp_probe(v, "127.0.0.1") == "ECONNREFUSED"  # its own loopback, not the host's


def _run_in_namespaces(netns: dict, cfg, run_dir: Path) -> float:
    """The three nodes as processes, each in its namespace; returns the wall time."""
    roles = {"netem": netns["proxy"], "vehicle": netns["vehicle"],
             "operator": netns["operator"]}
    ring = runner.run_keyring(cfg)
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.perf_counter()
    try:
        for role, ns in roles.items():
            with open(run_dir / f"{role}.stderr", "w") as err:
                procs[role] = subprocess.Popen(
                    ["ip", "netns", "exec", ns, *runner.node_command(role, run_dir)],
                    stdout=err, stderr=subprocess.STDOUT, env=runner.node_env(ring, role))
        end = time.monotonic() + RUN_TIMEOUT_S
        for role in ("vehicle", "operator", "netem"):
            try:
                rc = procs[role].wait(timeout=max(end - time.monotonic(), 1.0))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{role} did not finish in {RUN_TIMEOUT_S:g} s:\n"
                            + (run_dir / f"{role}.stderr").read_text()[-2000:])
            assert rc == 0, f"{role} exited with {rc}:\n" + (
                run_dir / f"{role}.stderr").read_text()[-2000:]
        return time.perf_counter() - t0
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def test_virtual_run_across_namespaces_equals_inprocess(netns, tmp_path):
    port = runner.free_port()  # any port is free in fresh namespaces; this one is too
    base = load_config(None, OVERRIDES, mode="lad", transport="zenoh", delay="paper", seed=SEED,
                       out_dir=str(tmp_path / "netns"))
    zenoh = dataclasses.replace(
        base.zenoh,
        proxy=EndpointConfig(listen=(f"tcp/{PROXY_V_IP}:{port}", f"tcp/{PROXY_O_IP}:{port}")),
        vehicle=EndpointConfig(connect=(f"tcp/{PROXY_V_IP}:{port}",)),
        operator=EndpointConfig(connect=(f"tcp/{PROXY_O_IP}:{port}",)))
    cfg, run_dir = runner.prepare_run(dataclasses.replace(base, zenoh=zenoh))
    assert cfg.zenoh == zenoh  # prepare_run keeps endpoints that are not the defaults
    b = runner.summarize(cfg, run_dir, _run_in_namespaces(netns, cfg, run_dir))

    a = runner.run(load_config(None, OVERRIDES, mode="lad", transport="inprocess", delay="paper",
                               seed=SEED, out_dir=str(tmp_path / "inprocess")))
    assert (a["transport"], b["transport"]) == ("inprocess", "zenoh")
    assert b["completed"] and b["messages"]["sent"] > 300 and b["messages"]["rejected"] == 0
    skip = set(runner.WALL_FIELDS) | {"transport", "run_id", "run_dir"}
    assert set(a) == set(b)

    def same(s: dict) -> str:  # as text: regions not driven hold NaN, and NaN != NaN
        return json.dumps({k: v for k, v in s.items() if k not in skip}, sort_keys=True)

    assert same(b) == same(a)
    traj_a = (Path(a["run_dir"]) / "vehicle_traj.csv").read_bytes()
    traj_b = (run_dir / "vehicle_traj.csv").read_bytes()
    assert len(traj_b.splitlines()) > 100 and traj_a == traj_b
    stats_a = json.loads((Path(a["run_dir"]) / "netem_stats.json").read_text())
    stats_b = json.loads((run_dir / "netem_stats.json").read_text())
    for d in ("downlink", "uplink"):
        assert stats_a[d]["delay_s"] == stats_b[d]["delay_s"]
