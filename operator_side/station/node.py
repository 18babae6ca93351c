"""The station node: the operator node with a person deciding, on the wall clock.

It is :class:`operator_side.node.OperatorNode` with the model's decision replaced by the
person's (:mod:`.pilot`): the same inbox and outbox, the same gating (a decision per newer
vehicle state, at most 30 Hz), the same messages, the same round-trip estimate, the same
telemetry and result, so the run folder, ``summary.json``, ``srpt report`` and the Rerun
bridge see an operator like any other. What it adds:

* a web server (:mod:`.server`, its own thread and loop) serving the page the person drives
  from; at each tick the node offers the page the newest view (the delayed state, the
  augmented display, the HUD) and takes the newest input — both through a lock, so a page
  never holds up a tick;
* the dead-man (:func:`.pilot.engaged`): without recent input from a visible page it sends
  nothing, and the vehicle's watchdog stops the car;
* ``station_inputs.csv``: every input sample as it arrived (the page's frame rate), written
  from the server's thread; ``station`` in ``operator_result.json``: input counts,
  dead-man stops, input-to-wire latency, the page's frame rate (the newest input's, once
  per decision at the operator's rate: however fast a page sends, it grows with the run
  only), the process's CPU time.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from common.config import RunConfig
from common.messages import ReferencePose, SteerCommand, VehicleState
from common.pose import Pose2
from common.road import road_edges_xy
from common.track import Track
from common.transport import Transport
from operator_side.human_model import reference_pose
from operator_side.node import OperatorNode
from operator_side.station.config import StationConfig, require_wall_clock
from operator_side.station.pilot import (
    PilotInput,
    arc_points,
    engaged,
    parse_input,
    person_look_ahead,
    speed_cap,
    steer_command,
    usable,
)
from operator_side.station.server import StationServer

INPUT_COLUMNS = ("t_us", "rx_unix_ms", "seq", "page_t_ms", "steer", "throttle", "brake",
                 "active", "visible", "source", "fps", "key_epoch_ms")
"""Columns of ``station_inputs.csv`` (``t_us``: the run's clock at arrival)."""


def _stats(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def track_geometry(track: Track, step_m: float = 0.5) -> dict:
    """What the page draws of the track, in metres (rounded to 1 cm): the centre line per
    region with its μ, the road edges (None without a width), the cones, wind arrows."""
    def pts(xs, ys):
        return np.round(np.column_stack((xs, ys)), 2).tolist()

    s = np.arange(0.0, track.length_m, step_m)
    s = np.append(s, track.length_m)
    x, y, _, _ = track.pose_at(s)
    idx = track.region_index(s)
    regions = []
    for i, r in enumerate(track.regions):
        sel = np.flatnonzero(idx == i)
        if sel.size:
            stop = min(int(sel[-1]) + 2, s.size)
            regions.append({"name": r.name, "mu": r.mu,
                            "points": pts(x[sel[0]:stop], y[sel[0]:stop])})
    edges = road_edges_xy(track)
    edge = None
    if edges is not None:
        step = max(int(step_m / 0.1), 1)
        edge = {"left": pts(edges[0][::step], edges[1][::step]),
                "right": pts(edges[2][::step], edges[3][::step])}
    ws = np.arange(0.0, track.length_m, 4.0)
    wx, wy = track.wind_at(ws)
    wxs, wys, _, _ = track.pose_at(ws)
    strong = np.hypot(wx, wy) > 1.0
    wind = np.round(np.column_stack((wxs, wys, wx, wy))[strong], 2).tolist()
    return {"name": track.name, "length_m": track.length_m, "regions": regions,
            "edges": edge, "cones": np.round(track.cones_xy_m, 2).tolist(), "wind": wind}


class StationNode(OperatorNode):
    """The operator node with a person at a web page deciding (module docstring)."""

    def __init__(self, cfg: RunConfig, transport: Transport, out_dir: Path | None,
                 track: Track, station: StationConfig, **node_kwargs):
        require_wall_clock(cfg.clock)
        super().__init__(cfg, transport, out_dir, track, **node_kwargs)
        self.station = station.resolved()
        if self.station.exposed and not self.station.token:
            raise ValueError("an exposed station needs an access token")
        self.pilot = self.station.pilot
        self._in_lock = threading.Lock()
        self._input: PilotInput | None = None
        self._last_usable_s = -math.inf
        self._was_engaged = False
        self.inputs = self.bad_inputs = self.deadman_stops = self._bad_reported = 0
        self._bad_reason = ""
        self._fps: list[float] = []  # the newest input's page frame rate, once a decision
        self._fps_seq = -1  # (at the operator's rate, however fast a page sends)
        self._latency_ms: list[float] = []
        self._last_key_sent_ms = 0.0
        self._sent_seq = -1
        self._last_steer: tuple[float, float] | None = None
        self._look = None
        self._in_flight: deque[tuple[int, float, float]] = deque(maxlen=64)
        self._geometry = track_geometry(track)
        self._csv = None
        if out_dir is not None:
            self._csv = open(out_dir / "station_inputs.csv", "w", buffering=1 << 16)  # noqa: SIM115
            self._csv.write(",".join(INPUT_COLUMNS) + "\n")
        self._cpu0 = time.process_time()
        self._wall0 = time.monotonic()
        self.server = StationServer(self.station.host, self.station.port, self.station.token,
                                    self._on_input, self._hello)
        self.server.start()

    @property
    def url(self) -> str:
        return self.server.url

    # -- the page's side (server thread) ---------------------------------------------------
    def _hello(self) -> dict:
        return {"mode": self.mode, "run_id": self.run_id, "v_ref_mps": self.v_ref,
                "origin_unix_ms": self.cfg.wall_origin_unix_us / 1e3,
                "track": self._geometry, "deadman_s": self.pilot.deadman_s,
                "gamepad": self.station.gamepad.page(),
                "keyboard": {"steer_rate_per_s": self.station.keyboard.steer_rate_per_s,
                             "centre_rate_per_s": self.station.keyboard.centre_rate_per_s},
                "law": {"k1_radpm": self.driver.k1_radpm, "k2_s": self.driver.k2_s,
                        "steer_max_rad": self.pilot.steer_max_rad,
                        "curvature_max_1pm": self.pilot.curvature_max_1pm}}

    def _on_input(self, obj: dict, t_rx_s: float) -> None:
        try:
            inp = parse_input(obj)
        except ValueError as exc:  # counted here, reported by the node's thread (tick)
            with self._in_lock:
                self.bad_inputs += 1
                self._bad_reason = str(exc)
            return
        with self._in_lock:
            self._input = inp
            self.inputs += 1
            if usable(inp):
                self._last_usable_s = t_rx_s
        if self._csv is not None:
            self._csv.write(f"{self.now_us()},{time.time() * 1e3:.3f},{inp.seq},"
                            f"{inp.page_t_ms:.3f},{inp.steer:.5f},{inp.throttle:.4f},"
                            f"{inp.brake:.4f},{int(inp.active)},{int(inp.visible)},"
                            f"{inp.source},{inp.fps:.2f},{inp.key_epoch_ms:.3f}\n")

    def _engaged_input(self) -> tuple[PilotInput | None, bool]:
        """(newest input, dead-man holds); records the dead-man's changes as events."""
        with self._in_lock:
            inp, last = self._input, self._last_usable_s
        if inp is not None and inp.seq != self._fps_seq and inp.fps > 0:
            self._fps.append(inp.fps)
            self._fps_seq = inp.seq
        on = inp is not None and engaged(time.monotonic(), last, self.pilot)
        if on != self._was_engaged:
            self._was_engaged = on
            if on:
                self.event("info", "station: the person drives: sending")
            else:
                self.deadman_stops += 1
                self.event("info", f"station dead-man: no input from a visible page for "
                                   f"{self.pilot.deadman_s:g} s: not sending")
        return inp, on

    def _sent(self, inp: PilotInput) -> None:
        """After a message left: the key-to-wire latency of a newer key event."""
        if inp.key_epoch_ms > self._last_key_sent_ms:
            if self._last_key_sent_ms > 0:  # the first one may predate the run
                self._latency_ms.append(time.time() * 1e3 - inp.key_epoch_ms)
            self._last_key_sent_ms = inp.key_epoch_ms
        self._sent_seq = inp.seq

    # -- decisions (node thread) -----------------------------------------------------------
    def _send_steer(self, t_us: int, st: VehicleState) -> None:
        self.round_trip_s(t_us, st)  # for the HUD (the model's lad needs none)
        inp, on = self._engaged_input()
        if not on:
            return
        steer, speed = steer_command(inp, self.v_ref, self.pilot)
        self._last_steer = (steer, speed)
        self.up.queue(SteerCommand(sender=self.name, seq=self.up.next_seq(), t_send_us=t_us,
                                   steer_rad=steer, speed_mps=speed, basis_seq=st.seq,
                                   basis_t_us=st.t_send_us))
        self._sent(inp)

    def _send_reference(self, t_us: int, st: VehicleState) -> None:
        tau = self.round_trip_s(t_us, st)
        inp, on = self._engaged_input()
        actual = Pose2(st.oracle_x_m, st.oracle_y_m, st.oracle_yaw_rad)
        look = person_look_ahead(actual, st.est_speed_mps, st.est_yaw_rate_radps, tau,
                                 inp.steer if inp else 0.0, self.human, self.pilot)
        self._look = (look, inp.seq if inp else -1)
        if not on:
            return
        pose = reference_pose(actual, Pose2(st.est_x_m, st.est_y_m, st.est_yaw_rad), look.d,
                              self.human.frame)
        self.telemetry(t_us, "operator", lambda: {  # as the human model's (OperatorNode)
            "d_x_m": look.d.x_m, "d_y_m": look.d.y_m, "tau_s": tau,
            "l_ind_m": st.est_speed_mps * tau + look.lookahead_m,
            "ref_x_m": pose.x_m, "ref_y_m": pose.y_m,
            "cprime_x_m": actual.x_m, "cprime_y_m": actual.y_m})
        self.up.queue(ReferencePose(sender=self.name, seq=self.up.next_seq(), t_send_us=t_us,
                                    frame=self.human.frame, x_m=pose.x_m, y_m=pose.y_m,
                                    yaw_rad=pose.yaw_rad,
                                    speed_mps=speed_cap(inp, self.v_ref),
                                    basis_seq=st.seq, basis_t_us=st.t_send_us))
        self._in_flight.append((t_us, look.d.x_m, look.d.y_m))
        self._sent(inp)

    def tick(self, t_us: int, delivered) -> None:
        super().tick(t_us, delivered)
        with self._in_lock:
            bad, reason = self.bad_inputs, self._bad_reason
        if bad > self._bad_reported and self._bad_reported < 10:
            self.event("info", f"station: {bad} bad input(s) from the page, the last: {reason}")
        self._bad_reported = bad
        self.server.publish(self._view(t_us))

    def _view(self, t_us: int) -> dict:
        """What the page draws now (JSON-able, finite)."""
        pw = self.peer_watch
        view: dict = {"type": "view", "t_s": t_us * 1e-6, "engaged": self._was_engaged,
                      "sent": self.up.sent, "input_seq": self._sent_seq,
                      "peers": {p: bool(pw and pw.alive(p)) for p in self.peers},
                      "deadman_stops": self.deadman_stops}
        d = self.newest
        if d is None:
            return view
        st: VehicleState = d.msg
        view.update({
            "car": {"x": st.oracle_x_m, "y": st.oracle_y_m, "yaw": st.oracle_yaw_rad,
                    "speed": st.oracle_speed_mps,  # and its direction of motion ψ + β
                    "course": st.oracle_yaw_rad + st.est_beta_rad},
            "safe_stop": st.safe_stop, "state_t_s": st.t_send_us * 1e-6,
            "state_age_s": max(t_us - st.t_send_us, 0) * 1e-6,
            "tau_s": (self.rtt_log[-1][1] if self.rtt_log else
                      max(t_us - st.t_send_us, 0) * 1e-6)})
        while self._in_flight and self._in_flight[0][0] <= st.echo_t_send_us:
            self._in_flight.popleft()  # the vehicle has applied it (or a newer one)
        if self._look is not None:
            look, seq = self._look
            view.update({"d_input_seq": seq,
                "pred": {"x": look.predicted.x_m, "y": look.predicted.y_m,
                         "yaw": look.predicted.yaw_rad},
                "d": {"x": look.d.x_m, "y": look.d.y_m, "yaw": look.d.yaw_rad},
                "path": arc_points(look.predicted, look.lookahead_m, look.curvature_1pm),
                "in_flight": [[x, y] for _, x, y in self._in_flight]})
        if self._last_steer is not None:
            view["steer_cmd_rad"], view["speed_demand_mps"] = self._last_steer
        return view

    # -- end -------------------------------------------------------------------------------
    def result(self) -> dict:
        out = super().result()
        wall = time.monotonic() - self._wall0
        cpu = time.process_time() - self._cpu0
        out["station"] = {
            "inputs": self.inputs, "bad_inputs": self.bad_inputs,
            "deadman_stops": self.deadman_stops, "connections": self.server.connections,
            "refused_requests": self.server.refused,
            "input_to_wire_ms": _stats(self._latency_ms), "page_fps": _stats(self._fps),
            "cpu_s": cpu, "wall_s": wall, "cpu_fraction": cpu / wall if wall > 0 else None}
        return out

    def close(self) -> None:
        self.server.close()
        if self._csv is not None:
            self._csv.close()
            self._csv = None
        super().close()
