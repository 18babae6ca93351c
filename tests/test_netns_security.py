"""Zenoh mTLS and access control (issue 13, item 4), on loopback and across network namespaces.

Each session is a process of its own (``tests/zenoh_probe.py``) so that the namespace
variant can place it: the proxy's session (role netem, mTLS + ACL) listens; certified
vehicle, operator and viewer sessions and three intruders connect to it at the same time:

- an intruder with a certificate from another CA, one with no certificate, one over plain
  TCP: none gets a link to the proxy, nothing they put arrives;
- the certified vehicle's puts on ``down/tx`` arrive, its put on ``up/tx/ref`` and its
  token ``alive/operator`` (impersonating the operator) do not;
- the certified viewer receives the vehicle's telemetry through the proxy, but its puts on
  ``up/tx/ref`` (to the proxy's subscriber) and ``up/rx/ref`` (to the vehicle) and its
  token ``alive/relay/operator`` reach nobody; its query to the proxy's statistics, sent
  after the puts over the same link, is answered (so the puts were processed, and dropped).

And a short virtual-clock run with mTLS + ACL equals the in-process run. The namespace
variant needs root (``ip netns``) and reuses tests/test_netns.py's namespaces (vehicle and
operator reach only the proxy); the loopback variant runs on 127.0.0.1 anywhere.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from common import keys
from common.config import load_config
from common.zenoh_transport import ZenohConfig
from tests import test_netns as plain
from tools import runner
from tools.cmd_certs import make_certs

netns = plain.netns  # the namespaces fixture (vehicle, proxy, operator)
OVERRIDES, SEED, PROXY_V_IP, PROXY_O_IP = plain.OVERRIDES, plain.SEED, plain.PROXY_V_IP, \
    plain.PROXY_O_IP

pytestmark = pytest.mark.slow

RUN = "sec"
PROBE = str(Path(__file__).with_name("zenoh_probe.py"))
PUT_S = 3.0
TIMEOUT_S = 60.0


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> dict[str, Path]:
    """Our CA's files (SANs: loopback and the proxy's namespace addresses) and another CA's."""
    base = tmp_path_factory.mktemp("certs")
    sans = ("localhost", "127.0.0.1", PROXY_V_IP, PROXY_O_IP)
    make_certs(base / "ours", sans=sans)
    make_certs(base / "other", sans=sans)
    return {"ours": base / "ours", "other": base / "other"}


def _secure(certs_dir: Path, listen: tuple[str, ...], connect_v: str, connect_o: str,
            **extra):
    overrides = [f"zenoh.tls_dir={json.dumps(str(certs_dir))}", "zenoh.acl=true"]
    cfg = load_config(None, overrides, run_id=RUN, **extra)
    z = cfg.zenoh
    z = dataclasses.replace(
        z, proxy=dataclasses.replace(z.proxy, listen=listen, connect=()),
        vehicle=dataclasses.replace(z.vehicle, connect=(connect_v,)),
        operator=dataclasses.replace(z.operator, connect=(connect_o,)))
    return dataclasses.replace(cfg, zenoh=z)


def _spec(zc: ZenohConfig, **fields) -> dict:
    return {"session": dataclasses.asdict(zc), **fields}


def _start(tmp: Path, name: str, spec: dict, prefix: list[str]) -> subprocess.Popen:
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(spec))
    return subprocess.Popen([*prefix, sys.executable, PROBE, str(path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _result(name: str, proc: subprocess.Popen) -> dict:
    try:
        out, _ = proc.communicate(input="", timeout=TIMEOUT_S)  # closes its stdin
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
        pytest.fail(f"{name} did not finish in {TIMEOUT_S:g} s:\n{out[-2000:]}")
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert proc.returncode == 0 and lines, f"{name} failed ({proc.returncode}):\n{out[-2000:]}"
    return json.loads(lines[-1])


def _scenario(tmp: Path, certs: dict, place: dict) -> dict[str, dict]:
    """Run the proxy's session and the others at once; their results by name.

    ``place``: ``listen`` (the proxy's endpoints), per side ``v``/``o`` the endpoint to
    connect to and the command prefix that puts a process on that side, ``p`` the proxy's.
    """
    cfg = _secure(certs["ours"], place["listen"], place["v"][0], place["o"][0])
    z = cfg.zenoh
    down_tx, up_tx = keys.stream(RUN, keys.DOWN, keys.TX), keys.stream(RUN, keys.UP, keys.TX)
    ref_tx = keys.stream(RUN, keys.UP, keys.TX, "ref")
    ref_rx = keys.stream(RUN, keys.UP, keys.RX, "ref")
    state_tx = keys.stream(RUN, keys.DOWN, keys.TX, "state")
    tel = keys.telemetry(RUN, "vehicle", "pose")
    put = {"put_s": PUT_S, "duration_s": PUT_S + 1.0}
    (ep_v, pre_v), (ep_o, pre_o) = place["v"], place["o"]
    other = _secure(certs["other"], place["listen"], ep_v, ep_o).zenoh
    ours = z.tls_files("vehicle")
    specs = {
        "vehicle": (pre_v, _spec(
            ZenohConfig.for_role(z, "vehicle", RUN),
            put=[[state_tx, "veh"], [tel, "tel"], [ref_tx, "veh-forged"]],
            subscribe=[keys.stream(RUN, keys.UP, keys.RX)],
            tokens=[keys.alive(RUN, "vehicle"), keys.alive(RUN, "operator")], **put)),
        "operator": (pre_o, _spec(ZenohConfig.for_role(z, "operator", RUN),
                                  put=[[ref_tx, "op"]], **put)),
        "viewer": (pre_o, _spec(
            ZenohConfig.for_role(z, "viewer", RUN, listen=(), connect=(ep_o,)),
            subscribe=[keys.telemetry(RUN, "vehicle")],
            put=[[ref_tx, "forged"], [ref_rx, "forged-rx"]],
            tokens=[keys.alive(RUN, "operator", relay=True)],
            query=keys.netem_stats(RUN), **put)),
        "other_ca": (pre_v, _spec(ZenohConfig.for_role(other, "vehicle", RUN),
                                  put=[[state_tx, "intruder"]], **put)),
        "no_cert": (pre_v, _spec(ZenohConfig(
            mode="client", connect=(ep_v,),
            extra={"transport/link/tls/root_ca_certificate": ours.ca}),
            put=[[state_tx, "intruder"]], **put)),
        "plain_tcp": (pre_v, _spec(ZenohConfig(
            mode="client", connect=("tcp/" + ep_v.split("/", 1)[1],)),
            put=[[state_tx, "intruder"]], **put)),
    }
    proxy = _start(tmp, "proxy", _spec(
        ZenohConfig.for_role(z, "netem", RUN), subscribe=[down_tx, up_tx],
        watch_alive=[keys.alive(RUN)], serve=keys.netem_stats(RUN), until_stdin_closes=True,
        duration_s=TIMEOUT_S), place["p"])
    try:
        assert proxy.stdout.readline().strip() == "READY"
        procs = {name: _start(tmp, name, spec, prefix) for name, (prefix, spec) in specs.items()}
        results = {name: _result(name, p) for name, p in procs.items()}
        results["proxy"] = _result("proxy", proxy)  # stops it
    finally:
        if proxy.poll() is None:
            proxy.kill()
            proxy.wait(timeout=10)
    return results


def _check(r: dict[str, dict]) -> None:
    proxy = r["proxy"]
    got = {(k, p) for k, p in proxy["received"]}
    # what the certified vehicle and operator may send arrives ...
    assert (keys.stream(RUN, keys.DOWN, keys.TX, "state"), "veh") in got, got
    assert (keys.stream(RUN, keys.UP, keys.TX, "ref"), "op") in got, got
    # ... and nothing else: not the vehicle's reference, the viewer's, the intruders'
    assert {p for _, p in got} == {"veh", "op"}, got
    alive = {(k, a) for k, a in proxy["alive"]}
    assert (keys.alive(RUN, "vehicle"), True) in alive
    assert not any(k in (keys.alive(RUN, "operator"), keys.alive(RUN, "operator", relay=True))
                   for k, _ in alive), alive
    # the viewer reads the vehicle's telemetry through the proxy; its puts reach nobody
    viewer = r["viewer"]
    assert viewer["opened"] and any(p == "tel" for _, p in viewer["received"])
    assert viewer["replies"] == ["stats"]  # answered after its puts were routed (dropped)
    assert r["vehicle"]["received"] == []  # no forged up/rx/ref from the viewer
    proxy_zid = [proxy["zid"]]
    assert r["vehicle"]["peers"] == r["operator"]["peers"] == viewer["peers"] == proxy_zid
    # intruders: no link to the proxy at all
    for name in ("other_ca", "no_cert", "plain_tcp"):
        res = r[name]
        assert not res["opened"] or (res["peers"] == [] and res["routers"] == []), (name, res)
    assert not r["no_cert"]["opened"] and not r["plain_tcp"]["opened"]  # clients fail to open


def test_mtls_acl_on_loopback(tmp_path, certs):
    port = runner.free_port()
    ep = f"tls/127.0.0.1:{port}"
    _check(_scenario(tmp_path, certs, {"listen": (ep,), "p": [], "v": (ep, []),
                                       "o": (ep, [])}))


def test_mtls_acl_across_namespaces(tmp_path, certs, netns):
    port = runner.free_port()
    ns = ["ip", "netns", "exec"]
    _check(_scenario(tmp_path, certs, {
        "listen": (f"tls/{PROXY_V_IP}:{port}", f"tls/{PROXY_O_IP}:{port}"),
        "p": [*ns, netns["proxy"]],
        "v": (f"tls/{PROXY_V_IP}:{port}", [*ns, netns["vehicle"]]),
        "o": (f"tls/{PROXY_O_IP}:{port}", [*ns, netns["operator"]])}))


def _same_as_inprocess(tmp_path: Path, b: dict, run_dir: Path) -> None:
    a = runner.run(load_config(None, OVERRIDES, mode="lad", transport="inprocess", delay="paper",
                               seed=SEED, out_dir=str(tmp_path / "inprocess")))
    assert b["completed"] and b["messages"]["sent"] > 300 and b["messages"]["rejected"] == 0
    skip = set(runner.WALL_FIELDS) | {"transport", "run_id", "run_dir"}

    def same(s: dict) -> str:  # as text: regions not driven hold NaN, and NaN != NaN
        return json.dumps({k: v for k, v in s.items() if k not in skip}, sort_keys=True)

    assert same(b) == same(a)
    traj_a = (Path(a["run_dir"]) / "vehicle_traj.csv").read_bytes()
    assert traj_a == (run_dir / "vehicle_traj.csv").read_bytes()


def test_virtual_run_with_mtls_acl_on_loopback_equals_inprocess(tmp_path, certs):
    cfg = load_config(None, [*OVERRIDES, f"zenoh.tls_dir={json.dumps(str(certs['ours']))}",
                             "zenoh.acl=true"], mode="lad", transport="zenoh", delay="paper",
                      seed=SEED, out_dir=str(tmp_path / "secure"))
    b = runner.run(cfg)
    run_dir = Path(b["run_dir"])
    text = (run_dir / "config.toml").read_text()
    assert "tls/127.0.0.1:" in text and "acl = true" in text
    key_pem = (certs["ours"] / "vehicle-key.pem").read_text()
    assert "PRIVATE KEY" in key_pem and "PRIVATE KEY" not in text  # paths only, never keys
    _same_as_inprocess(tmp_path, b, run_dir)


def test_virtual_run_with_mtls_acl_across_namespaces_equals_inprocess(tmp_path, certs, netns):
    port = runner.free_port()
    base = _secure(certs["ours"], (f"tls/{PROXY_V_IP}:{port}", f"tls/{PROXY_O_IP}:{port}"),
                   f"tls/{PROXY_V_IP}:{port}", f"tls/{PROXY_O_IP}:{port}")
    base = dataclasses.replace(
        load_config(None, OVERRIDES, mode="lad", transport="zenoh", delay="paper", seed=SEED,
                    out_dir=str(tmp_path / "netns")), zenoh=base.zenoh)
    cfg, run_dir = runner.prepare_run(base)
    assert cfg.zenoh == base.zenoh
    b = runner.summarize(cfg, run_dir, plain._run_in_namespaces(netns, cfg, run_dir))
    _same_as_inprocess(tmp_path, b, run_dir)
