"""MCAP export (tools/mcap_export.py): read the file back with the mcap reader, decode every
channel with the protobuf decoder, and check the counts against the run folder."""

from __future__ import annotations

import csv
import json

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from common.config import load_config
from common.messages import Delivery, Event, ReferencePose, VehicleState, decode
from common.runtime import read_log
from tools import runner
from tools.cli import main
from tools.mcap_export import export_mcap

FOXGLOVE = {"/track": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransform",
            "/vehicle/pose": "foxglove.PoseInFrame",
            "/vehicle/pose_estimated": "foxglove.PoseInFrame",
            "/operator/delayed_pose": "foxglove.PoseInFrame",
            "/operator/delayed_pose_estimated": "foxglove.PoseInFrame",
            "/operator/reference_pose": "foxglove.PoseInFrame",
            "/vehicle/reference_pose": "foxglove.PoseInFrame",
            "/vehicle/nmpc_path": "foxglove.PosesInFrame", "/events": "foxglove.Log",
            "/vehicle/state": "srpt.VehicleSample", "/link/downlink_delay": "srpt.LinkDelay",
            "/link/uplink_delay": "srpt.LinkDelay"}


def _run(tmp_path, telemetry_log: bool, mode: str = "srpt-actual"):
    cfg = load_config(None, ["vehicle.s_end_m=45", f"out_dir={tmp_path}"], mode=mode,
                      transport="inprocess", delay="paper")
    return runner.run(cfg, telemetry_log=telemetry_log)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    return _run(tmp, True), tmp


def read_back(path):
    """{topic: [decoded messages]}, {topic: schema name}, [log times in ns] per topic."""
    msgs, schemas, times = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append(decoded)
            schemas[channel.topic] = schema.name
            times.setdefault(channel.topic, []).append(message.log_time)
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
    return msgs, schemas, times


def test_every_channel_decodes_with_the_counts_of_the_run_folder(recorded, tmp_path):
    summary, _ = recorded
    run_dir = summary["run_dir"]
    out = tmp_path / "run.mcap"
    result = export_mcap(run_dir, out)
    msgs, schemas, times = read_back(out)
    assert result["notes"] == []
    assert {t: len(m) for t, m in msgs.items()} == result["topics"]
    for topic, schema in FOXGLOVE.items():
        assert schemas[topic] == schema, topic

    with open(f"{run_dir}/vehicle_traj.csv") as f:
        rows = list(csv.DictReader(f))
    for topic in ("/tf", "/vehicle/pose", "/vehicle/pose_estimated", "/vehicle/state"):
        assert len(msgs[topic]) == len(rows) > 400
    assert len(msgs["/track"]) == 1
    assert [e.id for e in msgs["/track"][0].entities][:2] == ["region/A", "region/B"]

    def deliveries(node, kind):
        out = []
        for _, d, _, p in read_log(f"{run_dir}/{node}.log"):
            if d == "rx" and isinstance(fr := decode(p), Delivery):
                if isinstance(m := decode(fr.payload), kind):
                    out.append((fr, m))
        return out

    down = deliveries("operator", VehicleState)
    assert len(msgs["/operator/delayed_pose"]) == len(msgs["/link/downlink_delay"]) == len(down)
    up = deliveries("vehicle", ReferencePose)
    assert len(msgs["/vehicle/reference_pose"]) == len(msgs["/link/uplink_delay"]) == len(up)
    sent = [m for _, d, _, p in read_log(f"{run_dir}/operator.log") if d == "tx"
            and isinstance(m := decode(p), ReferencePose)]
    assert len(msgs["/operator/reference_pose"]) == len(sent) > 100
    events = sum(1 for n in ("vehicle", "operator", "netem")
                 for _, d, _, p in read_log(f"{run_dir}/{n}.log")
                 if d == "evt" and isinstance(decode(p), Event))
    assert len(msgs["/events"]) == events > 0
    nmpc = [m for *_, p in read_log(f"{run_dir}/telemetry.log")
            if (m := decode(p)).channel == "nmpc"]
    assert len(msgs["/vehicle/nmpc_path"]) == len(msgs["/telemetry/vehicle/nmpc"]) == len(nmpc)
    assert len(nmpc) > 30  # 10 Hz for > 3 s

    # values: simulated time, and the numbers of the run folder
    first = msgs["/vehicle/pose"][0]
    assert times["/vehicle/pose"][0] == 0 and first.frame_id == "map"
    assert first.pose.position.x == pytest.approx(float(rows[0]["x_m"]))
    k = 123
    assert times["/vehicle/state"][k] == round(float(rows[k]["t_s"]) * 1e9)
    assert msgs["/vehicle/state"][k].dy_m == float(rows[k]["dy_m"])
    fr, st = down[7]
    assert times["/operator/delayed_pose"][7] == fr.t_deliver_us * 1000
    assert msgs["/operator/delayed_pose"][7].pose.position.y == st.oracle_y_m
    assert msgs["/link/downlink_delay"][7].delay_s == pytest.approx(fr.delay_us / 1e6)
    assert 0.169 <= min(m.delay_s for m in msgs["/link/downlink_delay"])
    path = msgs["/vehicle/nmpc_path"][5]
    assert len(path.poses) == sum(1 for key in nmpc[5].values if key.startswith("px")) > 10
    assert path.poses[-1].position.x == nmpc[5].values[f"px{len(path.poses) - 1}"]
    assert times["/events"] == sorted(times["/events"])


def test_without_telemetry_the_export_says_the_nmpc_path_is_missing(tmp_path):
    summary = _run(tmp_path, False)
    assert not (tmp_path / summary["run_id"] / "telemetry.log").exists()
    result = export_mcap(summary["run_dir"], tmp_path / "x.mcap")
    assert "/vehicle/nmpc_path" not in result["topics"]
    assert any("NMPC predicted path" in n for n in result["notes"])
    msgs, _, _ = read_back(tmp_path / "x.mcap")
    assert {t: len(m) for t, m in msgs.items()} == result["topics"]


def test_recording_the_telemetry_leaves_the_run_unchanged(recorded, tmp_path):
    with_log, _ = recorded
    without = _run(tmp_path, False)
    drop = set(runner.WALL_FIELDS) | {"run_id", "run_dir"}
    assert {k: v for k, v in with_log.items() if k not in drop} == {
        k: v for k, v in without.items() if k not in drop}
    a, b = (f"{s['run_dir']}/vehicle_traj.csv" for s in (with_log, without))
    assert open(a).read() == open(b).read()


def test_lad_run_exports_steer_commands(tmp_path):
    summary = _run(tmp_path, False, mode="lad")
    export_mcap(summary["run_dir"], tmp_path / "lad.mcap")
    msgs, schemas, _ = read_back(tmp_path / "lad.mcap")
    assert schemas["/vehicle/steer_command"] == "srpt.SteerCommand"
    assert len(msgs["/vehicle/steer_command"]) == len(msgs["/link/uplink_delay"]) > 100
    assert "/vehicle/reference_pose" not in msgs and "/operator/reference_pose" not in msgs


def test_cli_export_and_run_mcap(recorded, tmp_path, capsys):
    summary, _ = recorded
    out = tmp_path / "cli.mcap"
    assert main(["export", summary["run_dir"], "--mcap", str(out)]) == 0
    text = capsys.readouterr().out
    assert "/vehicle/nmpc_path" in text and out.is_file()
    assert main(["export", str(tmp_path), "--mcap", str(out)]) == 2  # not a run folder
    assert "no config.toml" in capsys.readouterr().err
    out2 = tmp_path / "run.mcap"
    rc = main(["run", "--transport", "inprocess", "--out-dir", str(tmp_path), "--set",
               "vehicle.s_end_m=20", "--mcap", str(out2), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    msgs, _, _ = read_back(out2)
    assert len(msgs["/vehicle/nmpc_path"]) > 10 and s["completed"]


@pytest.mark.slow
def test_wall_clock_run_exports_its_start_up_events_at_t0(tmp_path):
    """On the wall clock the nodes see their peers before the run's t = 0 (negative event
    times): those are stamped 0, not a failed export."""
    cfg = load_config(None, ["vehicle.s_end_m=10", f"out_dir={tmp_path}"],
                      mode="srpt-actual", transport="inprocess", delay="paper", clock="wall")
    summary = runner.run(cfg)
    events = json.loads((tmp_path / summary["run_id"] / "vehicle_result.json").read_text())
    assert min(e[0] for e in events["events"]) < 0  # what this test is about
    export_mcap(summary["run_dir"], tmp_path / "wall.mcap")
    msgs, _, times = read_back(tmp_path / "wall.mcap")
    assert times["/events"][0] == 0 and times["/events"] == sorted(times["/events"])
    assert any("alive" in m.message for m in msgs["/events"])


@pytest.mark.slow
def test_run_mcap_over_zenoh_records_the_nmpc_path(tmp_path, capsys):
    """Three processes on loopback: the recorder is a Zenoh client of the proxy."""
    out = tmp_path / "z.mcap"
    rc = main(["run", "--out-dir", str(tmp_path), "--set", "vehicle.s_end_m=20", "--mcap",
               str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    msgs, _, _ = read_back(out)
    nmpc = [p for *_, p in read_log(f"{s['run_dir']}/telemetry.log")
            if decode(p).channel == "nmpc"]
    assert s["transport"] == "zenoh" and len(msgs["/vehicle/nmpc_path"]) == len(nmpc) > 20
