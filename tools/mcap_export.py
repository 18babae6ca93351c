"""A run folder as an MCAP recording with Foxglove's well-known schemas (protobuf encoding).

Read from the run folder: ``config.toml`` (the track), ``vehicle_traj.csv`` (100 Hz), the
nodes' message logs (``vehicle.log``, ``operator.log``, ``netem.log``;
:func:`common.runtime.read_log`) and, when the run was made with ``srpt run --mcap``,
``telemetry.log`` (:mod:`tools.telemetry_log`: the NMPC's predicted path is only there;
without it the file has no ``/vehicle/nmpc_path`` and the exporter says so). Every message is
stamped with simulated time: ``log_time`` = ``publish_time`` = t [ns] from the run's t = 0,
and the messages' own ``timestamp`` fields the same.

Schemas: Foxglove's well-known schemas (``foxglove.PoseInFrame``, ``foxglove.SceneUpdate``,
``foxglove.Log``, ...) compiled to protobuf (``foxglove-schemas-protobuf``), written with the
``mcap`` and ``mcap-protobuf-support`` libraries. Why these and not ROS 2 CDR: Foxglove draws
them natively (3D scene, poses, paths, logs); the schema travels in the file as a protobuf
FileDescriptorSet, so any protobuf reader decodes it without hand-copied ``.msg`` texts; a
scene with a static track has no ROS 2 standard type short of ``visualization_msgs``. The
cost: ``ros2 bag`` cannot play it (it needs CDR). The time series have no well-known schema:
they are small protobuf messages of the project's own (package ``srpt``, built here from the
column names), which Foxglove's Plot panel reads by field name. The mapping is in
``tools/MCAP_FORMAT.md``.
"""

from __future__ import annotations

import csv
import math
import tomllib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap_protobuf.writer import Writer

from common.messages import (
    Delivery,
    Event,
    ReferencePose,
    SteerCommand,
    Telemetry,
    VehicleState,
    decode,
)
from common.pose import Pose2
from common.runtime import read_log
from common.track import Track
from tools.telemetry_log import TELEMETRY_LOG

MAP_FRAME = "map"  #: the track's (global) frame
VEHICLE_FRAME = "base_link"  #: the car's CG, x forward, y left
#: Log levels of the event kinds (foxglove.Log.Level)
EVENT_LEVEL = {"safe_stop": Log.WARNING, "fallback": Log.WARNING, "rejected": Log.WARNING,
               "peer_lost": Log.WARNING, "resume": Log.INFO, "peer_back": Log.INFO,
               "info": Log.INFO}


# --- small helpers ----------------------------------------------------------------------------


def _ns(t_us: int | float) -> int:
    """Run time in µs as MCAP's unsigned ns; before t = 0 (a wall-clock run's start-up:
    peers appearing, an early rejection) at t = 0."""
    return max(int(round(t_us * 1000)), 0)


def _stamp(t_us: int | float) -> timestamp_pb2.Timestamp:
    ns = _ns(t_us)
    return timestamp_pb2.Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _pose_in_frame(t_us, x, y, yaw) -> PoseInFrame:
    return PoseInFrame(timestamp=_stamp(t_us), frame_id=MAP_FRAME, pose=_pose(x, y, yaw))


def _field_name(column: str) -> str:
    name = "".join(c if c.isalnum() or c == "_" else "_" for c in column)
    return name if name and not name[0].isdigit() else f"f_{name}"


class _Scalars:
    """Protobuf message types of the project's own, ``srpt.<Name>``: a Timestamp and doubles."""

    def __init__(self):
        self.pool = descriptor_pool.DescriptorPool()
        ts = descriptor_pb2.FileDescriptorProto()
        timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
        self.pool.Add(ts)
        self._types: dict[str, tuple[list[str], type]] = {}

    def message_type(self, name: str, fields: list[str]):
        """The class ``srpt.<name>`` with a ``timestamp`` and one double per field (the
        same class for the same name and fields)."""
        if name in self._types:
            known, cls = self._types[name]
            if known != list(fields):
                raise ValueError(f"srpt.{name} defined twice with different fields")
            return cls
        fdp = descriptor_pb2.FileDescriptorProto(
            name=f"srpt/{name}.proto", package="srpt", syntax="proto3",
            dependency=["google/protobuf/timestamp.proto"])
        m = fdp.message_type.add(name=name)
        F = descriptor_pb2.FieldDescriptorProto
        m.field.add(name="timestamp", number=1, type=F.TYPE_MESSAGE, label=F.LABEL_OPTIONAL,
                    type_name=".google.protobuf.Timestamp")
        for i, f in enumerate(fields):
            m.field.add(name=_field_name(f), number=i + 2, type=F.TYPE_DOUBLE,
                        label=F.LABEL_OPTIONAL)
        self.pool.Add(fdp)
        cls = message_factory.GetMessageClass(self.pool.FindMessageTypeByName(f"srpt.{name}"))
        self._types[name] = (list(fields), cls)
        return cls

    @staticmethod
    def make(cls, t_us, **values):
        """A message of a class from :meth:`message_type` (its Timestamp class is this
        pool's, so the stamp is set field by field)."""
        m = cls(**values)
        ns = _ns(t_us)
        m.timestamp.seconds, m.timestamp.nanos = ns // 1_000_000_000, ns % 1_000_000_000
        return m


# --- reading the run folder -------------------------------------------------------------------


@dataclass
class RunFolder:
    """What the exporter reads from one run folder."""

    path: Path
    config: dict
    track: Track
    traj_columns: list[str]
    traj: np.ndarray  # rows × columns
    logs: dict[str, list[tuple[int, str, str, bytes]]] = field(default_factory=dict)

    @classmethod
    def read(cls, run_dir: str | Path) -> RunFolder:
        path = Path(run_dir)
        cfg_path = path / "config.toml"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"not a run folder (no config.toml): {path}")
        config = tomllib.loads(cfg_path.read_text())
        track = Track.from_file(config["track"]) if config.get("track") else Track.default()
        with open(path / "vehicle_traj.csv", newline="") as f:
            rows = list(csv.reader(f))
        columns = rows[0]
        traj = np.array(rows[1:], dtype=float).reshape(-1, len(columns))
        logs = {}
        for node in ("vehicle", "operator", "netem"):
            p = path / f"{node}.log"
            if p.is_file():
                logs[node] = read_log(p)
        tel = path / TELEMETRY_LOG
        if tel.is_file():
            logs["telemetry"] = read_log(tel)
        return cls(path, config, track, columns, traj, logs)

    def col(self, name: str) -> np.ndarray:
        return self.traj[:, self.traj_columns.index(name)]


# --- writing ----------------------------------------------------------------------------------


class _Out:
    def __init__(self, writer: Writer):
        self.writer = writer
        self.counts: dict[str, int] = defaultdict(int)

    def write(self, topic: str, msg, t_us) -> None:
        ns = _ns(t_us)
        self.writer.write_message(topic, msg, log_time=ns, publish_time=ns,
                                  sequence=self.counts[topic])
        self.counts[topic] += 1


def _rgba(mu: float) -> Color:
    """Grey on μ = 1, towards blue as μ falls (as the Rerun map and the report plots)."""
    k = min(max(1.0 - mu, 0.0), 1.0)
    return Color(r=0.55 - 0.45 * k, g=0.55 - 0.25 * k, b=0.55 + 0.45 * k, a=1.0)


def track_scene(track: Track) -> SceneUpdate:
    """The track as one static scene: centre line by region (coloured by μ), road edges,
    cones and region labels; lifetime 0 = for ever."""
    entities = []
    idx = track.region_index(track.s_m)
    for i, r in enumerate(track.regions):
        sel = np.flatnonzero(idx == i)
        stop = min(int(sel[-1]) + 2, track.s_m.size)
        pts = [Point3(x=float(x), y=float(y), z=0.0)
               for x, y in zip(track.x_m[sel[0]:stop], track.y_m[sel[0]:stop], strict=True)]
        x, y, h, _ = track.pose_at(0.5 * (r.s_start_m + r.s_end_m))
        entities.append(SceneEntity(
            timestamp=_stamp(0), frame_id=MAP_FRAME, id=f"region/{r.name}",
            lines=[LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(0, 0, 0),
                                 thickness=0.3 + 0.6 * (1 - r.mu), points=pts,
                                 color=_rgba(r.mu))],
            texts=[TextPrimitive(pose=_pose(x - 3 * math.sin(h), y + 3 * math.cos(h), 0),
                                 billboard=True, font_size=14, scale_invariant=True,
                                 color=Color(r=1, g=1, b=1, a=1),
                                 text=f"{r.name} μ={r.mu:g}")]))
    from common.road import road_edges_xy

    edges = road_edges_xy(track)
    if edges is not None:
        lines = [LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(0, 0, 0),
                               thickness=0.08, color=Color(r=0.9, g=0.9, b=0.9, a=1),
                               points=[Point3(x=float(a), y=float(b), z=0.0)
                                       for a, b in zip(ex, ey, strict=True)])
                 for ex, ey in (edges[:2], edges[2:])]
        entities.append(SceneEntity(timestamp=_stamp(0), frame_id=MAP_FRAME, id="road_edges",
                                    lines=lines))
    if len(track.cones_xy_m):
        cones = [CylinderPrimitive(pose=_pose(float(cx), float(cy), 0),
                                   size=Vector3(x=0.3, y=0.3, z=0.7), bottom_scale=1,
                                   top_scale=0.1, color=Color(r=1, g=0.5, b=0, a=1))
                 for cx, cy in track.cones_xy_m]
        entities.append(SceneEntity(timestamp=_stamp(0), frame_id=MAP_FRAME, id="cones",
                                    cylinders=cones))
    return SceneUpdate(entities=entities)


def export_mcap(run_dir: str | Path, out: str | Path) -> dict:
    """Write the run in ``run_dir`` to ``out`` (MCAP); returns ``{"topics": {topic: count},
    "notes": [...]}`` (notes: what the run folder lacked)."""
    run = RunFolder.read(run_dir)
    notes: list[str] = []
    scalars = _Scalars()
    with open(out, "wb") as f:
        writer = Writer(f)
        o = _Out(writer)
        o.write("/track", track_scene(run.track), 0)
        _write_vehicle(o, run, scalars)
        _write_operator(o, run, scalars)
        _write_uplink_received(o, run, scalars)
        if "telemetry" in run.logs:
            _write_telemetry(o, run, scalars)
        else:
            notes.append(f"no {TELEMETRY_LOG} in the run folder (run with srpt run --mcap to "
                         "record it): no NMPC predicted path")
        _write_events(o, run)
        writer.finish()
    return {"topics": dict(sorted(o.counts.items())), "notes": notes}


def _write_vehicle(o: _Out, run: RunFolder, scalars: _Scalars) -> None:
    t_us = np.rint(run.col("t_s") * 1e6)
    x, y, yaw = run.col("x_m"), run.col("y_m"), run.col("yaw_rad")
    has_est = "est_x_m" in run.traj_columns
    if has_est:
        ex, ey, eyaw = run.col("est_x_m"), run.col("est_y_m"), run.col("est_yaw_rad")
    fields = [c for c in run.traj_columns if c != "t_s"]
    Sample = scalars.message_type("VehicleSample", fields)
    names = [_field_name(c) for c in fields]
    cols = [run.traj_columns.index(c) for c in fields]
    for k in range(len(t_us)):
        t = t_us[k]
        o.write("/tf", FrameTransform(
            timestamp=_stamp(t), parent_frame_id=MAP_FRAME, child_frame_id=VEHICLE_FRAME,
            translation=Vector3(x=x[k], y=y[k], z=0.0),
            rotation=Quaternion(z=math.sin(yaw[k] / 2), w=math.cos(yaw[k] / 2))), t)
        o.write("/vehicle/pose", _pose_in_frame(t, x[k], y[k], yaw[k]), t)
        if has_est:
            o.write("/vehicle/pose_estimated", _pose_in_frame(t, ex[k], ey[k], eyaw[k]), t)
        row = run.traj[k]
        o.write("/vehicle/state", _Scalars.make(Sample, t, **{
            n: float(row[c]) for n, c in zip(names, cols, strict=True)}), t)


def _delivered(records, kinds):
    """(t_deliver_us, frame, message) of the logged deliveries of the given message types."""
    for _, direction, _, payload in records:
        if direction != "rx":
            continue
        frame = decode(payload)
        if not isinstance(frame, Delivery):
            continue  # a clock
        msg = decode(frame.payload)
        if isinstance(msg, kinds):
            yield frame.t_deliver_us, frame, msg


def _global_reference(run: RunFolder, msg: ReferencePose) -> tuple[float, float, float] | None:
    """A reference pose in the map frame (a relative one composed onto the estimate at its
    basis time, as the vehicle does)."""
    if msg.frame == "global":
        return msg.x_m, msg.y_m, msg.yaw_rad
    from operator_side.human_model import vehicle_reference_from_relative

    t = np.rint(run.col("t_s") * 1e6)
    k = int(np.searchsorted(t, msg.basis_t_us))
    if k >= len(t) or t[k] != msg.basis_t_us:
        return None
    basis = Pose2(run.col("est_x_m")[k], run.col("est_y_m")[k], run.col("est_yaw_rad")[k])
    ref = vehicle_reference_from_relative(Pose2(msg.x_m, msg.y_m, msg.yaw_rad), basis)
    return ref.x_m, ref.y_m, ref.yaw_rad


def _write_operator(o: _Out, run: RunFolder, scal: _Scalars) -> None:
    """The operator's delayed view (the oracle pose of each state as delivered to the
    operator), the downlink delay, and the reference poses as sent."""
    records = run.logs.get("operator", [])
    Delay = scal.message_type("LinkDelay", ["delay_s", "seq", "copy"])
    for t, frame, st in _delivered(records, (VehicleState,)):
        o.write("/operator/delayed_pose",
                _pose_in_frame(t, st.oracle_x_m, st.oracle_y_m, st.oracle_yaw_rad), t)
        o.write("/operator/delayed_pose_estimated",
                _pose_in_frame(t, st.est_x_m, st.est_y_m, st.est_yaw_rad), t)
        o.write("/link/downlink_delay", _Scalars.make(Delay, t, delay_s=frame.delay_us / 1e6,
                                              seq=float(st.seq), copy=float(frame.copy)), t)
    for _, direction, _, payload in records:
        if direction != "tx":
            continue
        msg = decode(payload)
        if isinstance(msg, ReferencePose):
            ref = _global_reference(run, msg)
            if ref is not None:
                o.write("/operator/reference_pose", _pose_in_frame(msg.t_send_us, *ref),
                        msg.t_send_us)


def _write_uplink_received(o: _Out, run: RunFolder, scal: _Scalars) -> None:
    """What reached the vehicle: reference poses (map frame) or steer commands, and the
    uplink delay."""
    Delay = scal.message_type("LinkDelay", ["delay_s", "seq", "copy"])
    Steer = scal.message_type("SteerCommand", ["steer_rad", "speed_mps"])
    for t, frame, msg in _delivered(run.logs.get("vehicle", []), (ReferencePose, SteerCommand)):
        if isinstance(msg, ReferencePose):
            ref = _global_reference(run, msg)
            if ref is not None:
                o.write("/vehicle/reference_pose", _pose_in_frame(t, *ref), t)
        else:
            o.write("/vehicle/steer_command", _Scalars.make(Steer, t, steer_rad=msg.steer_rad,
                                                    speed_mps=msg.speed_mps), t)
        o.write("/link/uplink_delay", _Scalars.make(Delay, t, delay_s=frame.delay_us / 1e6,
                                            seq=float(msg.seq), copy=float(frame.copy)), t)


def _write_telemetry(o: _Out, run: RunFolder, scalars: _Scalars) -> None:
    """The NMPC's predicted path (``/vehicle/nmpc_path``) and every telemetry channel's
    scalars (``/telemetry/<node>/<channel>``)."""
    types: dict[str, tuple] = {}
    for _, _, _, payload in run.logs["telemetry"]:
        msg = decode(payload)
        if not isinstance(msg, Telemetry):
            continue
        t, v = msg.t_send_us, msg.values
        if msg.channel == "nmpc":
            n = sum(1 for k in v if k.startswith("px"))
            px = [v[f"px{i}"] for i in range(n)]
            py = [v[f"py{i}"] for i in range(n)]
            poses = []
            for i in range(n):
                j, k = (i, i + 1) if i + 1 < n else (i - 1, i)
                yaw = math.atan2(py[k] - py[j], px[k] - px[j]) if n > 1 else 0.0
                poses.append(_pose(px[i], py[i], yaw))
            o.write("/vehicle/nmpc_path", PosesInFrame(timestamp=_stamp(t), frame_id=MAP_FRAME,
                                                       poses=poses), t)
            v = {k: x for k, x in v.items() if not k.startswith(("px", "py"))}
        topic = f"/telemetry/{msg.sender}/{msg.channel}"
        if topic not in types:
            keys = sorted(v)
            name = "".join(p.capitalize() for p in f"{msg.sender}_{msg.channel}".split("_"))
            types[topic] = (scalars.message_type(f"{name}Telemetry", keys), keys)
        cls, keys = types[topic]
        o.write(topic, _Scalars.make(cls, t, **{
            _field_name(k): float(v.get(k, math.nan)) for k in keys}), t)


def _write_events(o: _Out, run: RunFolder) -> None:
    """Events of every node (and rejected messages) as foxglove.Log, by time."""
    entries = []
    for node in ("vehicle", "operator", "netem"):
        for t, direction, key, payload in run.logs.get(node, []):
            if direction == "evt":
                ev = decode(payload)
                if isinstance(ev, Event):
                    entries.append((ev.t_send_us, EVENT_LEVEL.get(ev.kind, Log.INFO),
                                    f"{ev.kind}: {ev.text}", ev.sender))
            elif direction == "rej":
                entries.append((t, Log.WARNING, f"rejected: {key}", node))
    for t, level, text, name in sorted(entries, key=lambda e: e[0]):
        o.write("/events", Log(timestamp=_stamp(t), level=level, message=text, name=name,
                               file="", line=0), t)
