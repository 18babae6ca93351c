"""Rerun bridge: a run's telemetry, events and delayed streams, logged live to Rerun.

The bridge is a side channel (DESIGN.md principle 6): it subscribes, never publishes, and
never slows the nodes. A transport callback only appends the raw bytes to a queue (one
``deque.append``, also when the in-memory bus calls it inside a node's ``publish``); a
worker thread decodes and validates every message (bad input is counted and shown, never
raised, principle 7) and sends what it found every ``flush_period_s`` (0.5 s) in batches
with ``send_columns``: a call costs ~60-90 µs of Python whatever its length, against ~25 µs
for one ``log`` of one row, so a batch costs about one call per entity touched.

One timeline, ``sim_time``, from the senders' stamps: a sample is placed at its
``t_send_us``, a delivered pose at its delivery time ``t_deliver_us`` (= the sender's
``t_send_us`` + the delay on the virtual clock), a delay at the original message's send
time. Subscriptions (``common/keys.py``) and what they become:

``telemetry/<node>/<channel>``  every value as a scalar series ``telemetry/<node>/<channel>/
    <value>``; channels in :data:`POSE_VALUES` and the NMPC path also draw on the map.
``down/tx/state``   the estimate the vehicle sends: ``map/vehicle/estimated`` and its error
    against the oracle pose of the same message, vehicle frame: ``ekf/err_lon_m``,
    ``ekf/err_lat_m``, ``ekf/err_yaw_rad``.
``down/rx/state``   what the operator sees: the delayed actual (oracle) pose,
    ``map/operator/view``; ``links/downlink/delay_ms``.
``up/rx/ref``, ``up/rx/steer``   what the vehicle receives: ``map/reference`` (a relative
    reference placed on the estimate it was decided on), ``links/uplink/steer_rad``;
    ``links/uplink/delay_ms``.
``event/<node>``    ``events/<node>`` text log; frames the receiver will reject and
    undecodable samples go to ``events/viz``.

Telemetry that the nodes do not publish yet, and that lights up its part of the layout as
soon as they do, is listed in :data:`EXPECTED_CHANNELS`.

Several bridges (e.g. one per host, each with ``only``) logging one run share a recording:
:func:`run_recording_id` derives the Rerun recording id from the run id.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common import keys
from common.auth import untagged
from common.messages import (
    DecodeError,
    Delivery,
    Event,
    Message,
    ReferencePose,
    SteerCommand,
    Telemetry,
    VehicleState,
    decode,
)
from common.pose import Pose2, wrap_angle
from common.track import Track
from common.transport import Handle, Transport

APP_ID = "srpt-teleop"
TIMELINE = "sim_time"
TRAIL_SEGMENT_S = 10.0
"""Trails are line strips of this much simulated time each (latest-at shows the past)."""
TRAIL_RESEND_S = 0.5
"""The growing segment is re-sent every this much simulated time: a trail lags its marker
by no more than this, and its rows depend on the data alone (not on batch timing)."""
HEADING_M = 3.0  #: length of the heading arrows on the map, m
MARKER_UI = -6.0  #: radius of the pose markers, UI points (negative: screen units in Rerun)
LINE_UI = -1.5  #: radius of trails and arrows, UI points

EXPECTED_CHANNELS: dict[str, str] = {
    "vehicle/vehicle": "published now (10 Hz): the TRAJ_COLUMNS of vehicle_traj.csv",
    "vehicle/nmpc": "px0..pxN, py0..pyN predicted CG path (global, m); solve_ms; status "
                    "(0 ok, 1 fallback, 2 stop); ref_x_m, ref_y_m, ref_yaw_rad (reference "
                    "in use, global)",
    "vehicle/ekf": "win_dx_m, win_dy_m, win_dpsi_rad (0.3 s window errors, paper Figs. "
                   "15-16); sigma_x_m, sigma_y_m, sigma_yaw_rad (sqrt of P's diagonal); "
                   "any others (the instantaneous estimate - actual errors already come "
                   "from the state messages' est_* and oracle_* fields)",
    "operator/operator": "d_x_m, d_y_m (look-ahead point D); pred_x_m, pred_y_m, "
                         "pred_yaw_rad (predicted current pose); tau_s (round trip); "
                         "l_ind_m (look-ahead distance)",
}
"""Telemetry channels (``<node>/<channel>``) the layout uses, with the value names."""

POSE_VALUES: dict[str, tuple[tuple[str, str, bool], ...]] = {
    "vehicle": (("", "map/vehicle/actual", True),),
    "nmpc": (("ref_", "map/nmpc/reference", False),),
    "operator": (("d_", "map/operator/lookahead_d", False),
                 ("pred_", "map/operator/predicted", False)),
}
"""Per telemetry channel: (value prefix, entity, trail) of the poses it carries as
``<prefix>x_m``, ``<prefix>y_m`` and optionally ``<prefix>yaw_rad``."""

_PATH_VERTEX = re.compile(r"p[xy]\d+")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")

# entity paths the layout refers to
DY = "telemetry/vehicle/vehicle/dy_m"
VX = "telemetry/vehicle/vehicle/speed_mps"
STEER = "telemetry/vehicle/vehicle/steer_rad"
AY = "telemetry/vehicle/vehicle/ay_mps2"
STEER_RX = "links/uplink/steer_rad"
DELAY = {keys.DOWN: "links/downlink/delay_ms", keys.UP: "links/uplink/delay_ms"}
SOLVE = "telemetry/vehicle/nmpc/solve_ms"

COLOURS = {
    "map/vehicle/actual": (230, 57, 70), "map/vehicle/estimated": (52, 120, 235),
    "map/operator/view": (245, 166, 35), "map/reference": (46, 170, 90),
    "map/nmpc/reference": (20, 120, 60), "map/nmpc/predicted": (0, 190, 200),
    "map/operator/lookahead_d": (150, 80, 200), "map/operator/predicted": (200, 120, 230),
}
LABELS = {
    "map/vehicle/actual": "actual", "map/vehicle/estimated": "estimated",
    "map/operator/view": "operator view (delayed)", "map/reference": "reference received",
    "map/nmpc/reference": "NMPC reference", "map/operator/lookahead_d": "D",
    "map/operator/predicted": "operator prediction",
}
MAP_LEGEND = ("map, from above: red actual, blue estimated, orange operator view (delayed), "
              "green reference received, cyan NMPC path, purple D")
SERIES = {
    DY: ("ΔY", (230, 57, 70)), VX: ("V_x", (230, 57, 70)), STEER: ("δ", (230, 57, 70)),
    STEER_RX: ("δ command received", (46, 170, 90)), AY: ("a_y", (230, 57, 70)),
    DELAY[keys.DOWN]: ("downlink", (245, 166, 35)), DELAY[keys.UP]: ("uplink", (46, 170, 90)),
    "ekf/err_lon_m": ("longitudinal [m]", (52, 120, 235)),
    "ekf/err_lat_m": ("lateral [m]", (230, 57, 70)),
    "ekf/err_yaw_rad": ("yaw [rad]", (46, 170, 90)), SOLVE: ("solve", (0, 190, 200)),
}
EVENT_LEVELS = {"safe_stop": "WARN", "rejected": "WARN", "fallback": "WARN",
                "peer_lost": "WARN", "end": "INFO"}


def run_recording_id(run_id: str) -> str:
    """Rerun recording id of a run: the same on every host, so bridges merge."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"srpt-teleop/run/{run_id}"))


def safe_name(name: str) -> str:
    """``name`` as one entity-path part (letters, digits, ``_.-``)."""
    return _UNSAFE.sub("_", name) or "_"


# --- Rerun recording: sinks, layout, static content ------------------------------------
@dataclass(frozen=True)
class VizOptions:
    """Where a bridge logs to; several at once are fine."""

    spawn: bool = False
    """Start a Rerun viewer on this machine (port ``spawn_port``) and stream to it."""
    connect: tuple[str, ...] = ()
    """Viewers to stream to, e.g. ``rerun+http://192.0.2.7:9876/proxy``."""
    save: str | None = None
    """Write the recording to this .rrd file."""
    serve_port: int | None = None
    """Host a gRPC server on this port for viewers to connect to (``rerun URL``)."""
    recording_id: str | None = None
    """Rerun recording id; default :func:`run_recording_id` of the run."""
    spawn_port: int = 9876

    def __post_init__(self):
        if not (self.spawn or self.connect or self.save or self.serve_port is not None):
            raise ValueError("no Rerun sink: give spawn, connect, save or serve_port")
        if self.spawn and not has_display():  # the viewer would fail, the run wait for it
            raise ValueError("a Rerun viewer needs a display here (DISPLAY and WAYLAND_DISPLAY "
                             "are unset): save the recording (srpt run --rrd FILE, srpt viz "
                             "--save FILE; then 'rerun FILE' where there is a screen), or "
                             "stream it to a viewer elsewhere (srpt run --viz-connect, srpt viz "
                             "--connect rerun+http://HOST:9876/proxy)")

    def cli_args(self) -> list[str]:
        """The same options as ``srpt viz`` arguments."""
        out = ["--spawn"] if self.spawn else []
        for url in self.connect:
            out += ["--connect", url]
        if self.save:
            out += ["--save", str(Path(self.save).expanduser().resolve())]
        if self.serve_port is not None:
            out += ["--serve", str(self.serve_port)]
        if self.recording_id:
            out += ["--recording-id", self.recording_id]
        return out


def has_display(environ=os.environ, platform: str = sys.platform) -> bool:
    """Whether a window can open: on Linux and the BSDs an X or Wayland display is set;
    elsewhere (macOS, Windows) assumed."""
    if not platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return True
    return any(environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def _rerun_executable() -> str | None:
    found = shutil.which("rerun")
    beside = Path(sys.executable).with_name("rerun")  # the venv's, when it is not on PATH
    return found or (str(beside) if beside.exists() else None)


def open_recording(run_id: str, options: VizOptions, track: Track | None = None
                   ) -> rr.RecordingStream:
    """A recording stream for ``run_id`` with the options' sinks and the default layout."""
    rec = rr.RecordingStream(APP_ID, recording_id=options.recording_id
                             or run_recording_id(run_id))
    sinks = []
    if options.spawn:
        try:
            rr.spawn(port=options.spawn_port, connect=False,
                     executable_path=_rerun_executable(), recording=rec)
        except RuntimeError as exc:  # no viewer executable
            raise ValueError(f"cannot spawn a Rerun viewer: {str(exc).splitlines()[0]}") \
                from None
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{options.spawn_port}/proxy"))
    sinks += [rr.GrpcSink(url) for url in options.connect]
    if options.serve_port is not None:
        sinks.append(rr.GrpcServerSink(port=options.serve_port))
    if options.save:
        Path(options.save).expanduser().parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(Path(options.save).expanduser())))
    rec.set_sinks(*sinks, default_blueprint=default_blueprint(track))
    rec.send_recording_name(run_id)
    log_static(rec, track)
    return rec


def close_recording(rec: rr.RecordingStream, timeout_s: float = 5.0) -> None:
    """Flush everything to the sinks and finish them (an .rrd gets its footer).

    A sink that cannot take the data (a viewer that went away) is reported, not raised.
    """
    try:
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as exc:  # "Flush timed out": a gRPC sink nobody listens to
        print(f"viz: {exc}; some data did not reach the viewer", file=sys.stderr)
    rec.disconnect()


def _top_down_eye(track: Track | None) -> rrb.EyeControls3D | None:
    if track is None:
        return None
    x0, x1 = float(np.min(track.x_m)), float(np.max(track.x_m))
    y0, y1 = float(np.min(track.y_m)), float(np.max(track.y_m))
    cx, cy, size = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0, 10.0)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[cx, cy, 0.85 * size],
                             look_target=[cx, cy, 0.0], eye_up=[0.0, 1.0, 0.0])


def default_blueprint(track: Track | None = None) -> rrb.Blueprint:
    """Map and events on the left, time series on the right (see the module docstring)."""

    def series(name: str, *paths: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"/{p}" for p in paths])

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name=MAP_LEGEND, origin="/map",
                                  eye_controls=_top_down_eye(track),
                                  line_grid=rrb.LineGrid3D(visible=True, spacing=10.0)),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[3, 1]),
            rrb.Vertical(
                series("ΔY [m]", DY),
                series("V_x [m/s]", VX),
                series("δ [rad]", STEER, STEER_RX),
                series("a_y [m/s²]", AY),
                series("message delay [ms]", DELAY[keys.DOWN], DELAY[keys.UP]),
                rrb.Tabs(series("EKF error", "ekf/**", "telemetry/vehicle/ekf/**"),
                         series("NMPC solve [ms]", SOLVE),
                         series("all telemetry", "telemetry/**"))),
            column_shares=[3, 2]),
        collapse_panels=False)


def _mu_colour(mu: float, i: int) -> tuple[int, int, int]:
    """Grey (two shades, alternating by region) at μ ≥ 1, icy blue at μ ≤ 0.3."""
    w = min(max((1.0 - mu) / 0.7, 0.0), 1.0)
    grey = 105 if i % 2 == 0 else 150
    return (round(grey + w * (120 - grey)), round(grey + w * (190 - grey)),
            round(grey + w * (255 - grey)))


def log_static(rec: rr.RecordingStream, track: Track | None) -> None:
    """The map and the styles of every entity the bridge logs.

    The centre line is one strip per region, labelled with its name and μ, grey on dry
    road turning icy blue and wider as μ falls (so that it never looks like a pose
    trail), alternating two greys to show region boundaries.
    """
    rec.log("map", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if track is not None:
        idx = track.region_index(track.s_m)
        for i, region in enumerate(track.regions):
            sel = np.flatnonzero(idx == i)
            if sel.size == 0:
                continue
            stop = min(int(sel[-1]) + 2, track.s_m.size)  # join to the next region
            pts = np.column_stack([track.x_m[sel[0]:stop], track.y_m[sel[0]:stop],
                                   np.zeros(stop - sel[0])])
            rec.log(f"map/track/{safe_name(region.name)}",
                    rr.LineStrips3D([pts], colors=[_mu_colour(region.mu, i)],
                                    radii=[0.15 + 0.6 * max(0.0, 1.0 - region.mu)],
                                    labels=[f"{region.name} μ={region.mu:g}"]), static=True)
        if len(track.cones_xy_m):
            cones = np.column_stack([track.cones_xy_m, np.zeros(len(track.cones_xy_m))])
            rec.log("map/track/cones", rr.Points3D(cones, colors=[(255, 140, 0)], radii=0.2),
                    static=True)
    for path, colour in COLOURS.items():
        if path == "map/nmpc/predicted":
            continue
        # the actual pose larger, so that an estimate on top of it leaves a red ring
        size = 0.6 if "lookahead" in path or "reference" in path else (
            1.5 if path == "map/vehicle/actual" else 1.0)
        rec.log(path, rr.Points3D.from_fields(colors=[colour], radii=[MARKER_UI * size],
                                              labels=[LABELS.get(path, "")],
                                              show_labels=False), static=True)
        rec.log(f"{path}/heading", rr.Arrows3D.from_fields(colors=[colour], radii=[LINE_UI]),
                static=True)
    rec.log("map/nmpc/predicted", rr.LineStrips3D.from_fields(
        colors=[COLOURS["map/nmpc/predicted"]], radii=[LINE_UI]), static=True)
    for path, (name, colour) in SERIES.items():
        rec.log(path, rr.SeriesLines(names=[name], colors=[colour]), static=True)


# --- buffered rows --------------------------------------------------------------------
class _Trail:
    """A pose history drawn as line strips of ``TRAIL_SEGMENT_S`` each.

    The current segment is re-sent as it grows (every ``TRAIL_RESEND_S``), so a viewer
    scrubbing back in time sees the trail as it was; finished segments are never sent
    again, so the cost stays linear in the run's length.
    """

    def __init__(self, path: str):
        self.path = path
        self.seg: int | None = None
        self.pts: list[tuple[float, float, float]] = []
        self.t_last = 0.0
        self.t_sent = -math.inf
        self.out: list[tuple[str, float, np.ndarray]] = []
        self.dirty = False

    def add(self, t: float, x: float, y: float) -> None:
        seg = int(t // TRAIL_SEGMENT_S)
        if self.seg is not None and seg < self.seg:
            return  # late sample (reordered delivery): the marker shows it, the trail not
        if self.seg is not None and seg != self.seg:
            self._emit()
            self.pts = self.pts[-1:]
        self.seg = seg
        self.pts.append((x, y, 0.0))
        self.t_last = t
        self.dirty = True
        if t - self.t_sent >= TRAIL_RESEND_S:
            self._emit()

    def _emit(self) -> None:
        if self.dirty and len(self.pts) >= 2:
            self.out.append((f"{self.path}/trail/{self.seg:04d}", self.t_last,
                             np.array(self.pts)))
            self.t_sent = self.t_last
            self.dirty = False

    def take(self, final: bool = False) -> list[tuple[str, float, np.ndarray]]:
        """Strips to send; the growing segment only on its ``TRAIL_RESEND_S`` schedule
        (so that the rows depend on the data alone, not on batch timing) or when
        ``final``."""
        if final:
            self._emit()
        out, self.out = self.out, []
        return out


@dataclass
class _Batch:
    """Rows collected since the last flush, per entity."""

    scalars: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)
    poses: dict[str, tuple[list[float], list[tuple[float, float, float]]]] = field(
        default_factory=dict)
    texts: dict[str, tuple[list[float], list[str], list[str]]] = field(default_factory=dict)
    strips: dict[str, tuple[list[float], list[np.ndarray]]] = field(default_factory=dict)

    def scalar(self, path: str, t: float, v: float) -> None:
        ts, vs = self.scalars.setdefault(path, ([], []))
        ts.append(t)
        vs.append(v)

    def pose(self, path: str, t: float, x: float, y: float, yaw: float) -> None:
        ts, ps = self.poses.setdefault(path, ([], []))
        ts.append(t)
        ps.append((x, y, yaw))

    def text(self, path: str, t: float, text: str, level: str) -> None:
        ts, xs, ls = self.texts.setdefault(path, ([], [], []))
        ts.append(t)
        xs.append(text)
        ls.append(level)

    def strip(self, path: str, t: float, pts: np.ndarray) -> None:
        ts, ss = self.strips.setdefault(path, ([], []))
        ts.append(t)
        ss.append(pts)


# --- the bridge -------------------------------------------------------------------------
class RerunBridge:
    """Subscribes to one run on a transport and logs it to a Rerun recording stream.

    ``only``: restrict to the data of these nodes (their telemetry and events, the streams
    they send or receive), e.g. one bridge per host feeding one shared recording.
    """

    def __init__(self, rec: rr.RecordingStream, run_id: str, *, only: tuple[str, ...] = (),
                 flush_period_s: float = 0.5, nmpc_path_rate_hz: float = 10.0,
                 max_pending: int = 1_000_000):
        self.rec = rec
        self.run_id = keys.check_chunk(run_id, "run id")
        self.only = frozenset(only)
        self.flush_period_s = flush_period_s
        self.nmpc_path_period_s = 1.0 / nmpc_path_rate_hz
        self.max_pending = max_pending
        self._pending: deque[tuple[str, bytes]] = deque()
        self._handles: list[Handle] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # one batch at a time (worker or final drain)
        self._batch = _Batch()
        self._trails: dict[str, _Trail] = {}
        self._est_at: dict[int, Pose2] = {}  # estimate by state t_send_us (relative refs)
        self._est_order: deque[int] = deque()
        self._next_path_t = -math.inf
        self._alive: dict[str, set[str]] = {}
        self._alive_lock = threading.Lock()
        self.ended = threading.Event()
        """Set once the vehicle and the operator have both been seen and both are gone."""
        self.messages = 0
        self.bad = 0
        self.rejected_frames = 0
        self.dropped = 0
        self.unplaced_refs = 0
        self.errors = 0
        self.rows = 0
        self.batches = 0
        self.cpu_s = 0.0
        self.t_min = math.inf
        self.t_max = -math.inf
        self.events: dict[str, int] = {}

    # -- wiring ----------------------------------------------------------------------------
    def _wants(self, node: str) -> bool:
        return not self.only or node in self.only

    def attach(self, transport: Transport, watch_alive: bool = False) -> None:
        """Subscribe on ``transport``; ``watch_alive`` also follows the nodes' liveliness."""
        run = self.run_id
        routes = [(keys.stream(run, keys.DOWN, keys.TX, "state"), "tx_state", "vehicle"),
                  (keys.stream(run, keys.DOWN, keys.RX, "state"), "rx_state", "operator"),
                  (keys.stream(run, keys.UP, keys.RX, "ref"), "rx_ref", "vehicle"),
                  (keys.stream(run, keys.UP, keys.RX, "steer"), "rx_steer", "vehicle")]
        nodes = sorted(self.only) if self.only else ["*"]
        routes += [(keys.telemetry(run, n), "telemetry", n) for n in nodes]
        routes += [(keys.event(run, n), "event", n) for n in nodes]
        for key_expr, route, node in routes:
            if node == "*" or self._wants(node):
                self._handles.append(transport.subscribe(key_expr, self._callback(route)))
        if watch_alive:
            self._handles.append(transport.watch_alive(keys.alive(run), self._on_alive))

    def _callback(self, route: str):
        pending, limit = self._pending, self.max_pending

        def on_sample(key: str, payload: bytes) -> None:  # runs in the sender's thread
            if len(pending) < limit:
                pending.append((route, payload))
            else:
                self.dropped += 1
        return on_sample

    def _on_alive(self, key: str, alive: bool) -> None:
        node = keys.alive_node(key)
        if node not in ("vehicle", "operator"):
            return
        with self._alive_lock:
            held = self._alive.setdefault(node, set())
            (held.add if alive else held.discard)(key)
            if len(self._alive) == 2 and not any(self._alive.values()):
                self.ended.set()

    def start(self) -> None:
        """Start the worker thread (logs every ``flush_period_s``)."""
        self._thread = threading.Thread(target=self._work, name="rerun-bridge", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while not self._stop.wait(self.flush_period_s):
            self.process()

    def close(self) -> dict:
        """Unsubscribe, log what is left, finish the sinks; returns :meth:`stats`."""
        for h in self._handles:
            h.close()
        self._handles.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.process(final=True)
        try:
            close_recording(self.rec)
        except Exception as exc:  # never let the view break the run it watches
            self._error("closing the recording", exc)
        return self.stats()

    def _error(self, where: str, exc: Exception) -> None:
        self.errors += 1
        if self.errors <= 3:
            print(f"viz: error {where}: {exc!r}", file=sys.stderr)

    # -- processing ------------------------------------------------------------------------
    def process(self, final: bool = False) -> None:
        """Decode everything queued and send it to Rerun (one batch)."""
        with self._lock:
            c0 = time.thread_time()
            handlers = {"telemetry": self._on_telemetry, "event": self._on_event,
                        "tx_state": self._on_tx_state}
            while self._pending:
                route, payload = self._pending.popleft()
                self.messages += 1
                try:
                    handlers.get(route, self._on_delivery)(route, payload)
                except Exception as exc:  # a bug here must not stop the bridge
                    self._error(f"on {route}", exc)
            try:
                self._flush(final)
            except Exception as exc:
                self._error("sending to Rerun", exc)
            self.cpu_s += time.thread_time() - c0

    def _time(self, t_us: int) -> float:
        t = t_us / 1e6
        self.t_min = min(self.t_min, t)
        self.t_max = max(self.t_max, t)
        return t

    def _decode(self, route: str, payload: bytes, cls: type[Message]):
        try:  # a viewer holds no keys: it shows what it hears, tags taken off unchecked
            msg = decode(untagged(payload, 2 if route.startswith("tx_") else
                                  1 if route.startswith("rx_") else 0))
            if not isinstance(msg, cls):
                raise DecodeError(f"expected {cls.TYPE}, got {msg.TYPE}")
            return msg
        except DecodeError as exc:
            self.bad += 1
            if self.bad <= 20:
                t = self.t_max if math.isfinite(self.t_max) else 0.0
                self._batch.text("events/viz", t, f"undecodable sample on {route}: {exc}",
                                 "WARN")
            return None

    def _pose(self, path: str, t: float, x: float, y: float, yaw: float, trail: bool) -> None:
        self._batch.pose(path, t, x, y, yaw)
        if trail:
            self._trails.setdefault(path, _Trail(path)).add(t, x, y)

    def _on_telemetry(self, route: str, payload: bytes) -> None:
        msg: Telemetry | None = self._decode(route, payload, Telemetry)
        if msg is None or not self._wants(msg.sender):
            return
        t = self._time(msg.t_send_us)
        base = f"telemetry/{safe_name(msg.sender)}/{safe_name(msg.channel)}"
        values = msg.values
        for name, v in values.items():
            if not _PATH_VERTEX.fullmatch(name):
                self._batch.scalar(f"{base}/{safe_name(name)}", t, v)
        for prefix, path, trail in POSE_VALUES.get(msg.channel, ()):
            x, y = values.get(f"{prefix}x_m"), values.get(f"{prefix}y_m")
            if x is not None and y is not None:
                self._pose(path, t, x, y, values.get(f"{prefix}yaw_rad", math.nan), trail)
        if msg.channel == "nmpc" and "px0" in values and t >= self._next_path_t:
            # decimated: 10 Hz by default (1 µs of slack against rounding of the stamps)
            self._next_path_t = t + self.nmpc_path_period_s - 1e-6
            n = sum(1 for k in values if _PATH_VERTEX.fullmatch(k)) // 2
            pts = [(values[f"px{i}"], values[f"py{i}"], 0.0) for i in range(n)
                   if f"px{i}" in values and f"py{i}" in values]
            if len(pts) >= 2:
                self._batch.strip("map/nmpc/predicted", t, np.array(pts))

    def _on_event(self, route: str, payload: bytes) -> None:
        ev: Event | None = self._decode(route, payload, Event)
        if ev is None or not self._wants(ev.sender):
            return
        self.events[ev.kind] = self.events.get(ev.kind, 0) + 1
        self._batch.text(f"events/{safe_name(ev.sender)}", self._time(ev.t_send_us),
                         f"[{ev.kind}] {ev.text}", EVENT_LEVELS.get(ev.kind, "INFO"))

    def _on_tx_state(self, route: str, payload: bytes) -> None:
        st: VehicleState | None = self._decode(route, payload, VehicleState)
        if st is None:
            return
        t = self._time(st.t_send_us)
        self._pose("map/vehicle/estimated", t, st.est_x_m, st.est_y_m, st.est_yaw_rad, True)
        self._est_at[st.t_send_us] = Pose2(st.est_x_m, st.est_y_m, st.est_yaw_rad)
        self._est_order.append(st.t_send_us)
        if len(self._est_order) > 600:  # 20 s at 30 Hz
            self._est_at.pop(self._est_order.popleft(), None)
        c, s = math.cos(st.oracle_yaw_rad), math.sin(st.oracle_yaw_rad)
        dx, dy = st.est_x_m - st.oracle_x_m, st.est_y_m - st.oracle_y_m
        self._batch.scalar("ekf/err_lon_m", t, c * dx + s * dy)
        self._batch.scalar("ekf/err_lat_m", t, -s * dx + c * dy)
        self._batch.scalar("ekf/err_yaw_rad", t, wrap_angle(st.est_yaw_rad - st.oracle_yaw_rad))

    def _on_delivery(self, route: str, payload: bytes) -> None:
        frame: Delivery | None = self._decode(route, payload, Delivery)
        if frame is None:
            return
        down = route == "rx_state"
        receiver = "operator" if down else "vehicle"
        t_del = self._time(frame.t_deliver_us)
        want = {"rx_state": VehicleState, "rx_ref": ReferencePose, "rx_steer": SteerCommand}
        try:
            msg = decode(frame.payload)
            if not isinstance(msg, want[route]):
                raise DecodeError(f"{msg.TYPE} on the {route[3:]} stream")
        except DecodeError as exc:
            self.rejected_frames += 1
            self._batch.text("events/viz", t_del, f"[rejected] the {receiver} will reject a "
                             f"delivered frame: {exc}", "WARN")
            return
        self._batch.scalar(DELAY[keys.DOWN if down else keys.UP], msg.t_send_us / 1e6,
                           frame.delay_us / 1e3)
        if frame.copy:  # a duplicate: its delay counts, the pose is already shown
            return
        if isinstance(msg, VehicleState):
            self._pose("map/operator/view", t_del, msg.oracle_x_m, msg.oracle_y_m,
                       msg.oracle_yaw_rad, False)
        elif isinstance(msg, SteerCommand):
            self._batch.scalar(STEER_RX, t_del, msg.steer_rad)
        else:
            pose = Pose2(msg.x_m, msg.y_m, msg.yaw_rad)
            if msg.frame == "relative":
                basis = self._est_at.get(msg.basis_t_us)
                if basis is None:
                    self.unplaced_refs += 1
                    return
                pose = basis.compose(pose)
            self._pose("map/reference", t_del, pose.x_m, pose.y_m, pose.yaw_rad, True)

    # -- sending -----------------------------------------------------------------------------
    def _send(self, path: str, ts: list[float], columns) -> None:
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(ts))],
                              columns=columns)
        self.rows += len(ts)

    def _flush(self, final: bool = False) -> None:
        b, self._batch = self._batch, _Batch()
        for path, (ts, vs) in b.scalars.items():
            self._send(path, ts, rr.Scalars.columns(scalars=np.asarray(vs)))
        for path, (ts, ps) in b.poses.items():
            p = np.asarray(ps)
            xyz = np.column_stack([p[:, 0], p[:, 1], np.zeros(len(p))])
            self._send(path, ts, rr.Points3D.columns(positions=xyz))
            ok = np.isfinite(p[:, 2])
            if ok.any():
                yaw = p[ok, 2]
                vec = np.column_stack([HEADING_M * np.cos(yaw), HEADING_M * np.sin(yaw),
                                       np.zeros(len(yaw))])
                self._send(f"{path}/heading", list(np.asarray(ts)[ok]),
                           rr.Arrows3D.columns(origins=xyz[ok], vectors=vec))
        for path, (ts, texts, levels) in b.texts.items():
            self._send(path, ts, rr.TextLog.columns(text=texts, level=levels))
        for path, (ts, strips) in b.strips.items():
            self._send(path, ts, rr.LineStrips3D.columns(strips=strips))
        for trail in self._trails.values():
            colour = COLOURS.get(trail.path, (200, 200, 200))
            for path, t, pts in trail.take(final):
                self._send(path, [t], rr.LineStrips3D.columns(strips=[pts], colors=[colour],
                                                              radii=[LINE_UI]))
        self.batches += 1

    def stats(self) -> dict:
        """Counts and the logging cost (worker-thread CPU per simulated second)."""
        span = self.t_max - self.t_min if self.t_max > self.t_min else 0.0
        return {
            "messages": self.messages, "bad": self.bad, "rejected_frames": self.rejected_frames,
            "dropped": self.dropped, "unplaced_references": self.unplaced_refs,
            "errors": self.errors, "rows": self.rows, "batches": self.batches,
            "events": dict(self.events), "sim_span_s": span, "bridge_cpu_s": self.cpu_s,
            "bridge_cpu_ms_per_sim_s": 1e3 * self.cpu_s / span if span > 0 else None,
            "bridge_cpu_us_per_message": 1e6 * self.cpu_s / self.messages
            if self.messages else None,
        }


def format_cost(stats: dict) -> str:
    """One line: what the bridge logged and what it cost."""
    per_s = stats.get("bridge_cpu_ms_per_sim_s")
    cost = f"{per_s:.2f} ms of bridge CPU per simulated second" if per_s is not None else \
        "no simulated time seen"
    extra = "".join(f", {stats[k]} {k.replace('_', ' ')}" for k in
                    ("bad", "rejected_frames", "dropped", "errors") if stats.get(k))
    line = (f"viz: {stats['messages']} messages, {stats['rows']} rows in {stats['batches']} "
            f"batches over {stats['sim_span_s']:.1f} s simulated; {cost}{extra}")
    if stats.get("process_cpu_ms_per_sim_s") is not None:
        line += (f"; whole bridge process {stats['process_cpu_ms_per_sim_s']:.1f} ms CPU per "
                 "simulated second")
    return line


def start_bridge(options: VizOptions, run_id: str, track: Track | None,
                 transport: Transport, **kwargs) -> RerunBridge:
    """Open the recording, subscribe on ``transport`` and start the worker."""
    bridge = RerunBridge(open_recording(run_id, options, track), run_id, **kwargs)
    bridge.attach(transport)
    bridge.start()
    return bridge
