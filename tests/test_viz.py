"""The Rerun bridge (tools/viz.py): recordings read back with ``rerun.chunk.RrdReader``.

No viewer is spawned: every test logs to a file sink only.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from common import keys
from common.config import load_config
from common.messages import Delivery, Event, ReferencePose, Telemetry, VehicleState, encode
from common.transport import InMemoryBus
from tools import runner
from tools.viz import (
    APP_ID,
    TRAIL_RESEND_S,
    VizOptions,
    _Trail,
    open_recording,
    run_recording_id,
    start_bridge,
)

SHORT = ["vehicle.s_end_m=30"]  # ~4.8 s simulated


def read_rrd(path: Path) -> dict[str, dict]:
    """Per entity: temporal rows (``t_s``, ``cols``: component → list of row values) and
    whether it has static data; ``timelines``: every timeline seen."""
    out: dict[str, dict] = {}
    for ch in RrdReader(path).stream():
        e = out.setdefault(ch.entity_path.lstrip("/"), {"t_s": [], "cols": {}, "static": False,
                                                       "timelines": set()})
        if ch.is_static:
            e["static"] = True
            continue
        e["timelines"].update(ch.timeline_names)
        rb = ch.to_record_batch()
        e["t_s"] += (np.asarray(rb.column("sim_time").cast(pa.int64())) / 1e9).tolist()
        for name in rb.schema.names:
            if ":" in name:
                e["cols"].setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short in-process run (look-ahead driver, no delay) with ``--rrd``."""
    tmp = tmp_path_factory.mktemp("viz")
    rrd = tmp / "run.rrd"
    cfg = load_config(None, SHORT, mode="lad",
                      transport="inprocess", delay="none", out_dir=str(tmp))
    summary = runner.run(cfg, viz=VizOptions(save=str(rrd)))
    return summary, Path(summary["run_dir"]), rrd


def test_recording_has_the_run_id_and_a_blueprint(recorded):
    summary, _, rrd = recorded
    reader = RrdReader(rrd)
    (rec,) = reader.recordings()
    assert rec.application_id == APP_ID
    assert rec.recording_id == run_recording_id(summary["run_id"])
    assert run_recording_id(summary["run_id"]) == run_recording_id(summary["run_id"])
    assert len(reader.blueprints()) == 1


def test_recording_holds_the_expected_entities_and_rows(recorded):
    summary, run_dir, rrd = recorded
    data = read_rrd(rrd)
    traj = np.genfromtxt(run_dir / "vehicle_traj.csv", delimiter=",", names=True)
    veh = json.loads((run_dir / "vehicle_result.json").read_text())
    op = json.loads((run_dir / "operator_result.json").read_text())
    # static map: one strip per region, and the timeline of everything else is sim_time only
    for region in "ABCDEFGH":
        assert data[f"map/track/{region}"]["static"]
    assert all(e["timelines"] <= {"sim_time"} for e in data.values())
    # telemetry: one row per 0.1 s, the trajectory's own values at its own times
    tel_rows = np.flatnonzero(np.round(traj["t_s"] * 100).astype(int) % 10 == 0)
    dy = data["telemetry/vehicle/vehicle/dy_m"]
    assert len(dy["t_s"]) == tel_rows.size == pytest.approx(10 * summary["sim_time_s"], abs=1)
    np.testing.assert_allclose(dy["t_s"], traj["t_s"][tel_rows], atol=1e-9)
    np.testing.assert_allclose([v[0] for v in dy["cols"]["Scalars:scalars"]],
                               traj["dy_m"][tel_rows], rtol=0, atol=1e-12)
    actual = data["map/vehicle/actual"]
    assert len(actual["t_s"]) == tel_rows.size
    np.testing.assert_allclose([p[0][:2] for p in actual["cols"]["Points3D:positions"]],
                               np.column_stack([traj["x_m"], traj["y_m"]])[tel_rows], atol=1e-5)
    # streams (a link without loss delivers every message): every state sent (estimate)
    # and delivered (operator view), every steer command delivered
    sent, steers = veh["vehicle_messages"]["sent"], op["operator_messages"]["sent"]
    assert len(data["map/vehicle/estimated"]["t_s"]) == sent
    assert len(data["ekf/err_lat_m"]["t_s"]) == sent
    assert len(data["map/operator/view"]["t_s"]) == sent
    assert len(data["links/downlink/delay_ms"]["t_s"]) == sent
    assert len(data["links/uplink/steer_rad"]["t_s"]) == steers
    assert len(data["links/uplink/delay_ms"]["t_s"]) == steers
    # actual states in this mode: the estimate's error is zero
    assert max(abs(v[0]) for v in data["ekf/err_lat_m"]["cols"]["Scalars:scalars"]) == 0.0
    # operator view = the delayed pose, shown at its delivery time = send time + delay
    delay_s = [v[0] / 1e3 for v in data["links/downlink/delay_ms"]["cols"]["Scalars:scalars"]]
    np.testing.assert_allclose(data["map/operator/view"]["t_s"],
                               np.add(data["links/downlink/delay_ms"]["t_s"], delay_s),
                               atol=1e-6)
    np.testing.assert_allclose(data["links/downlink/delay_ms"]["t_s"],
                               data["map/vehicle/estimated"]["t_s"], atol=1e-9)
    assert data["map/vehicle/actual/trail/0000"]["t_s"]
    assert data["events/vehicle"]["t_s"] and data["events/operator"]["t_s"]
    assert max(dy["t_s"]) <= summary["sim_time_s"] + 1e-9
    stats = json.loads((run_dir / "viz_stats.json").read_text())
    assert stats["bad"] == stats["dropped"] == stats["errors"] == stats["rejected_frames"] == 0
    assert stats["rows"] >= sum(len(e["t_s"]) for e in data.values()) - 10
    assert stats["bridge_cpu_ms_per_sim_s"] > 0


def test_the_bridge_does_not_change_the_run(recorded, tmp_path):
    _, run_dir, _ = recorded
    cfg = load_config(None, SHORT, mode="lad",
                      transport="inprocess", delay="none", out_dir=str(tmp_path))
    plain = runner.run(cfg)
    assert (Path(plain["run_dir"]) / "vehicle_traj.csv").read_text() == \
        (run_dir / "vehicle_traj.csv").read_text()


def _tel(t_us: int, sender: str, channel: str, values: dict) -> bytes:
    return encode(Telemetry(sender=sender, seq=0, t_send_us=t_us, channel=channel,
                            values=values))


def _state(t_us: int, x: float, yaw: float) -> VehicleState:
    return VehicleState(sender="vehicle", seq=t_us // 33_333, t_send_us=t_us, est_x_m=x,
                        est_y_m=2.0, est_yaw_rad=yaw, est_speed_mps=6.0, est_beta_rad=0.0,
                        est_yaw_rate_radps=0.0, est_fy_front_n=0.0, est_fy_rear_n=0.0,
                        est_steer_rad=0.0, oracle_x_m=x - 0.5, oracle_y_m=2.0,
                        oracle_yaw_rad=yaw, oracle_speed_mps=6.0, echo_seq=-1,
                        echo_t_send_us=0, echo_hold_us=0, safe_stop=False)


def test_expected_channels_bad_input_and_relative_references(tmp_path):
    """Telemetry the nodes may publish later lights up its entities; bad bytes are shown,
    not raised; a relative reference is placed on the estimate it was decided on."""
    run = "synthetic"
    bus = InMemoryBus()
    pub = bus.transport()
    rrd = tmp_path / "s.rrd"
    bridge = start_bridge(VizOptions(save=str(rrd)), run, None, bus.transport())
    path = {f"px{i}": 1.0 * i for i in range(21)} | {f"py{i}": 0.1 * i for i in range(21)}
    for k in range(30):  # 50 Hz for 0.6 s
        pub.publish(keys.telemetry(run, "vehicle", "nmpc"),
                    _tel(20_000 * k, "vehicle", "nmpc", path | {"solve_ms": 1.0 + k}))
    pub.publish(keys.telemetry(run, "operator", "operator"),
                _tel(100_000, "operator", "operator", {"d_x_m": 7.0, "d_y_m": 1.0, "tau_s": 0.3}))
    st = _state(500_000, 10.0, 0.5)
    tags = bytes(32)  # a viewer takes a sample's tags off unchecked (it holds no keys)
    pub.publish(keys.stream(run, keys.DOWN, keys.TX, "state"), encode(st) + tags)
    rel = ReferencePose(sender="operator", seq=0, t_send_us=700_000, frame="relative", x_m=6.0,
                        y_m=0.0, yaw_rad=0.1, speed_mps=6.0, basis_seq=st.seq,
                        basis_t_us=st.t_send_us)
    up_rx = keys.stream(run, keys.UP, keys.RX, "ref")
    frame = Delivery(sender="netem", seq=0, t_send_us=700_000, t_deliver_us=760_000,
                     delay_us=60_000, copy=0, payload=encode(rel), payload_tag=tags[:16])
    pub.publish(up_rx, encode(frame) + tags[:16])
    bad_inner = Delivery(sender="netem", seq=1, t_send_us=800_000, t_deliver_us=860_000,
                         delay_us=60_000, copy=0, payload=b"\x81\xa1v\x07",
                         payload_tag=tags[:16])
    pub.publish(up_rx, encode(bad_inner) + tags[:16])
    pub.publish(keys.telemetry(run, "vehicle", "x"), b"\xc1 not msgpack")
    pub.publish(keys.event(run, "vehicle"), encode(Event(
        sender="vehicle", seq=0, t_send_us=900_000, kind="safe_stop", text="test stop")))
    stats = bridge.close()
    assert stats["bad"] == 1 and stats["rejected_frames"] == 1 and stats["errors"] == 0

    data = read_rrd(rrd)
    strips = data["map/nmpc/predicted"]
    assert strips["t_s"] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])  # 50 → 10 Hz
    assert len(strips["cols"]["LineStrips3D:strips"][0][0]) == 21
    assert len(data["telemetry/vehicle/nmpc/solve_ms"]["t_s"]) == 30
    assert not any(p.startswith("telemetry/vehicle/nmpc/px") for p in data)
    assert data["map/operator/lookahead_d"]["cols"]["Points3D:positions"] == [[[7.0, 1.0, 0.0]]]
    err = data["ekf/err_lon_m"]["cols"]["Scalars:scalars"]
    assert err == [[pytest.approx(0.5 * math.cos(0.5))]]  # estimate 0.5 m ahead in x
    (ref,) = data["map/reference"]["cols"]["Points3D:positions"]
    assert data["map/reference"]["t_s"] == [pytest.approx(0.76)]  # delivery time
    assert ref[0][:2] == pytest.approx([10.0 + 6.0 * math.cos(0.5), 2.0 + 6.0 * math.sin(0.5)],
                                       abs=1e-5)
    assert data["links/uplink/delay_ms"]["cols"]["Scalars:scalars"] == [[60.0]]
    texts = data["events/viz"]["cols"]["TextLog:text"]
    assert any("undecodable" in t[0] for t in texts)
    assert any("reject" in t[0] for t in texts)
    assert data["events/vehicle"]["cols"]["TextLog:level"] == [["WARN"]]


def _rerun_cli() -> str | None:
    return shutil.which("rerun") or next(
        (str(p) for p in [Path(sys.executable).with_name("rerun")] if p.exists()), None)


def test_one_bridge_per_node_fills_one_recording(recorded, tmp_path):
    """Two bridges, ``only`` the vehicle's and ``only`` the operator's data (as on two
    hosts), write the same recording id; merged they hold what one bridge records."""
    summary, _, rrd_one = recorded
    from common.runtime import run_virtual_inprocess

    cfg = load_config(None, SHORT, mode="lad",
                      transport="inprocess", delay="none", out_dir=str(tmp_path))
    cfg, run_dir = runner.prepare_run(cfg)
    bus = InMemoryBus()
    bridges = {n: start_bridge(VizOptions(save=str(tmp_path / f"{n}.rrd")), cfg.run_id, None,
                               bus.transport(), only=(n,)) for n in ("vehicle", "operator")}
    ring = runner.run_keyring(cfg)
    proxy = runner.make_proxy(cfg, bus.transport(), None, ring)
    nodes = [runner.make_vehicle(cfg, bus.transport(), None, ring),
             runner.make_operator(cfg, bus.transport(), None, ring)]
    proxy.start()
    run_virtual_inprocess(nodes)
    for n in nodes:  # as the runner does: the operator's "peer_lost" comes from this
        n.close()
    proxy.close()
    for b in bridges.values():
        b.close()
    parts = {n: read_rrd(tmp_path / f"{n}.rrd") for n in bridges}
    ids = {RrdReader(tmp_path / f"{n}.rrd").recordings()[0].recording_id for n in bridges}
    assert ids == {run_recording_id(cfg.run_id)}
    temporal = {n: {p for p, e in d.items() if e["t_s"]} for n, d in parts.items()}
    assert not temporal["vehicle"] & temporal["operator"]  # no row logged twice
    assert {"map/vehicle/estimated", "links/uplink/steer_rad"} <= temporal["vehicle"]
    assert {"map/operator/view", "links/downlink/delay_ms"} <= temporal["operator"]
    exe = _rerun_cli()
    if exe is None:
        pytest.skip("no rerun executable to merge with")
    merged = tmp_path / "merged.rrd"
    subprocess.run([exe, "rrd", "merge", str(tmp_path / "vehicle.rrd"),
                    str(tmp_path / "operator.rrd"), "-o", str(merged)], check=True,
                   capture_output=True)
    assert len(RrdReader(merged).recordings()) == 1
    one, both = read_rrd(rrd_one), read_rrd(merged)
    for path, e in one.items():
        if e["t_s"]:
            assert sorted(both[path]["t_s"]) == sorted(e["t_s"]), path


def test_liveliness_tells_when_the_run_has_ended(tmp_path):
    bus = InMemoryBus()
    node = bus.transport()
    rec = open_recording("r1", VizOptions(save=str(tmp_path / "a.rrd")))
    from tools.viz import RerunBridge

    bridge = RerunBridge(rec, "r1")
    bridge.attach(bus.transport(), watch_alive=True)
    tokens = [node.declare_alive(keys.alive("r1", n)) for n in ("vehicle", "operator")]
    tokens[0].close()
    assert not bridge.ended.is_set()  # the operator is still there
    tokens[1].close()
    assert bridge.ended.is_set()
    bridge.close()


def test_trail_segments_join_and_are_resent_as_they_grow():
    trail = _Trail("map/x")
    for k in range(250):  # 25 s at 10 Hz
        trail.add(0.1 * k, float(k), 0.0)
    out = trail.take(final=True)
    by_path: dict[str, list] = {}
    for path, t, pts in out:
        by_path.setdefault(path, []).append((t, pts))
    assert sorted(by_path) == ["map/x/trail/0000", "map/x/trail/0001", "map/x/trail/0002"]
    last0 = by_path["map/x/trail/0000"][-1][1]
    first1 = by_path["map/x/trail/0001"][-1][1]
    assert last0[-1][0] == first1[0][0]  # segments join
    times = [t for t, _ in by_path["map/x/trail/0001"]]
    assert max(np.diff(times)) <= TRAIL_RESEND_S + 0.1 + 1e-9


@pytest.mark.slow
def test_zenoh_run_records_what_the_inprocess_run_records(recorded, tmp_path):
    """``srpt run --rrd`` over Zenoh: the bridge process, a client of the proxy, sees the
    nodes' telemetry and the proxy's streams; same rows as in one process."""
    summary, _, rrd_inproc = recorded
    rrd = tmp_path / "zenoh.rrd"
    cfg = load_config(None, SHORT, mode="lad",
                      transport="zenoh", delay="none", out_dir=str(tmp_path))
    zsum = runner.run(cfg, viz=VizOptions(save=str(rrd)))
    assert zsum["dy_max_m"] == summary["dy_max_m"]
    a, b = read_rrd(rrd_inproc), read_rrd(rrd)
    # every row but the events (liveliness comes and goes on the wall clock) is the same
    paths = {p for p, e in a.items() if e["t_s"] and not p.startswith("events/")}
    assert paths == {p for p, e in b.items() if e["t_s"] and not p.startswith("events/")}
    assert len(paths) > 30
    for path in paths:
        assert b[path]["t_s"] == a[path]["t_s"], path
        assert b[path]["cols"] == a[path]["cols"], path
    assert RrdReader(rrd).recordings()[0].recording_id == run_recording_id(zsum["run_id"])


def test_a_viewer_without_a_display_is_refused_before_the_run(monkeypatch, capsys):
    """Spawning a viewer on a machine without a screen fails inside Rerun and holds the
    run's end ~20 s; it is one line up front instead, naming what works."""
    from tools.cli import main
    from tools.viz import VizOptions, has_display

    assert has_display({"DISPLAY": ":0"}, "linux")
    assert has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert not has_display({}, "linux") and has_display({}, "darwin")
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(ValueError, match="needs a display"):
        VizOptions(spawn=True)
    VizOptions(save="x.rrd")  # the other sinks need none
    assert main(["run", "--viewer"]) == 2
    err = capsys.readouterr().err
    assert "needs a display" in err and "--rrd FILE" in err and "Traceback" not in err
