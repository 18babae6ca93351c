"""The vehicle node: schedules the stack, receives the uplink, sends the state, records.

One base tick every 10 ms (DESIGN.md principle 2: the node owns the schedule, the cores
own the physics, :mod:`vehicle_side.stack`):

1. take the uplink deliveries due; keep the newest by send time, count the others stale;
2. watchdog: no valid uplink message for ``watchdog_timeout_s``, or an NMPC that failed
   repeatedly → safe stop (the stack decelerates at ``safe_stop_decel_mps2`` while its lane
   keeper holds the lane); resume when messages return; an estimator fault
   (:mod:`vehicle_side.safety`) → safe stop for good, and the run ends once the car stands;
3. publish the estimate and the actual pose (oracle) if due (30 Hz: the first tick at or
   after each 1/30 s);
4. one :meth:`~vehicle_side.stack.VehicleStack.step`, recorded by
   :class:`~vehicle_side.recorder.VehicleRecorder` and its ``VehicleTelemetry``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common import jsonio, keys
from common.auth import Auth
from common.clock import make_clock
from common.config import RunConfig
from common.messages import ReferencePose, SteerCommand, VehicleState
from common.runtime import Delivered, Node
from common.track import Track
from common.transport import Transport
from vehicle_side import safety
from vehicle_side.nmpc import Nmpc
from vehicle_side.plant import Plant
from vehicle_side.recorder import VehicleRecorder, VehicleTelemetry
from vehicle_side.stack import TICK_US, VehicleStack
from vehicle_side.watchdog import Watchdog, end_of_run_s, run_end


class VehicleNode(Node):
    """The car: the stack on a 10 ms schedule, the watchdog, the downlink, the recording."""

    name = "vehicle"
    peers = ("netem", "operator")
    relays = ("netem",)

    def __init__(self, cfg: RunConfig, transport: Transport, out_dir: Path | None,
                 track: Track, plant: Plant | None = None, nmpc: Nmpc | None = None, *,
                 auth: Auth):
        super().__init__(transport, cfg.run_id, make_clock(cfg.clock, cfg.wall_origin_unix_us),
                         out_dir / "vehicle.log" if out_dir else None, auth)
        self.cfg, self.vc, self.out_dir, self.track = cfg, cfg.vehicle, out_dir, track
        self.stack = VehicleStack.from_config(cfg, track, plant, nmpc)
        self.watchdog = Watchdog(self.vc.watchdog_timeout_s)
        self.state = self.stack.initial()
        self.rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[2])  # sensors
        self.recorder = VehicleRecorder(out_dir / "vehicle_traj.csv" if out_dir else None,
                                        live=not self.clock.conservative)
        self.inbox = self.add_inbox(keys.UP, (SteerCommand, ReferencePose))
        self.down = self.add_outbox(keys.DOWN)
        self.s_end = end_of_run_s(self.vc.s_end_m, track.length_m)
        self.max_time_us = int(1e6 * (self.vc.max_time_s
                                      or 3.0 * track.length_m / self.stack.v_ref + 10.0))
        self.state_period_us = 1e6 / self.vc.state_rate_hz
        self.telemetry_out = VehicleTelemetry(self.telemetry, self.vc.telemetry_rate_hz)
        self._tick_us = self._pub_k = self._newest_taken_us = self.last_valid_us = 0
        self.done = self.completed = self.off_course = self.safe_stop = False
        self.newest: Delivered | None = None
        self.safe_stops = self.stale = self.processed = 0
        self._pub_due_us = self._next_pub_us()
        self.summary: dict | None = None  # the result, once finished (taken in-process)

    # -- schedule --------------------------------------------------------------------------
    def next_tick_us(self) -> int | None:
        return None if self.done else self._tick_us

    def _next_pub_us(self) -> int:
        """First base tick at or after the next 1/rate instant."""
        due = math.ceil(self._pub_k * self.state_period_us - 1e-6)
        return -(-due // TICK_US) * TICK_US

    def next_send_us(self, direction: str) -> int:
        return self._pub_due_us

    # -- one tick --------------------------------------------------------------------------
    def tick(self, t_us: int, delivered: dict[str, list[Delivered]]) -> None:
        for d in delivered.get(keys.UP, ()):
            self.processed += 1
            if self.newest is None or d.msg.t_send_us > self.newest.msg.t_send_us:
                self.newest, self._newest_taken_us, self.last_valid_us = d, t_us, t_us
            else:
                self.stale += 1
        fault = self.state.safety.monitor.fault
        self.safe_stop, change = self.watchdog.check(self.safe_stop, t_us, self.last_valid_us,
                                                     self.state.nmpc_stop, fault)
        if change is not None:
            self.safe_stops += change[0] == "safe_stop"
            self.event(*change)
        before, newest = self.state, self.newest
        est = self.stack.estimate(before)
        if t_us >= self._pub_due_us:
            self.down.queue(VehicleState(
                sender=self.name, seq=self.down.next_seq(), t_send_us=t_us, **est.message(),
                **self.stack.oracle(before),
                echo_seq=newest.msg.seq if newest else -1,
                echo_t_send_us=newest.msg.t_send_us if newest else 0,
                echo_hold_us=t_us - self._newest_taken_us if newest else 0,
                safe_stop=self.safe_stop))
            self._pub_k += 1
            self._pub_due_us = self._next_pub_us()
        self.state, out = self.stack.step(before, t_us, est, newest and newest.msg,
                                          self.safe_stop, self.rng)
        for event in out.events:
            self.event(*event)
        row = self.recorder.record(t_us, before, self.state, est, out, self.safe_stop)
        self.telemetry_out.tick(t_us, row, out, self.state)
        self._tick_us = t_us + TICK_US
        held = bool(fault) and self.safe_stop and safety.stopped(self.state.safety.guard)
        end = run_end(out.proj.s_m, out.proj.dy_m, self.s_end, self.vc.off_course_m,
                      self._tick_us > self.max_time_us, held)
        if end is not None:
            self.done = True
            self.completed, self.off_course, text = end
            if text:
                self.event("info", text)

    def result(self) -> dict:
        """The vehicle's part of the run summary (the machine-dependent fields are those in
        ``tools.runner.WALL_FIELDS``: loop time, NMPC solve times, ``compute_s``)."""
        return {"completed": self.completed, "off_course": self.off_course,
                "sim_time_s": float(self._tick_us / 1e6),
                **self.recorder.summary(self.track, self.cfg), "safe_stops": self.safe_stops,
                "safety": safety.safety_summary(self.state.safety, self.stack.safety),
                "vehicle_messages": {"sent": self.down.sent, "processed": self.processed,
                                     "stale": self.stale, "rejected": self.inbox.rejected,
                                     "rejections": self.inbox.rejections()},
                "events": [list(e) for e in self.events],
                "loop_wall_time_s": self.loop_wall_time_s, "clock_stats": self.clock_stats()}

    def close(self) -> None:  # also after an exception: the rows so far reach the file
        self.recorder.close()
        super().close()

    def finish(self) -> None:
        super().finish()
        self.recorder.close()
        self.summary = self.result()
        if self.out_dir:  # for a launcher in another process (tools.runner.summarize)
            (self.out_dir / "vehicle_result.json").write_text(
                jsonio.dumps(self.summary, indent=2) + "\n")
