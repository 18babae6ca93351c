"""The operator node: decides at 30 Hz on the delayed downlink what to send up.

Mode ``lad`` (conventional teleoperation, SPEC §8): the look-ahead driver steers on the
delayed *actual* pose and direction of motion — the simulation oracle standing for the
operator's video — and sends a steer angle with the speed to hold, V_Ref.

SRPT modes (SPEC §7): the human model finds C on the centre line closest to the delayed
actual pose C′ (the oracle again), D at L_ind ahead, and sends the reference pose — global
X̂_Ref = P̂_O^{C′} ⊕ P_{C′}^{D} onto the delayed *estimated* pose, or the relative
P_{C′}^{D}. The round trip τ in L_ind comes from the message stamps: the state's echo of
the newest uplink message the vehicle applied (before the first echo: the state's age).

The node decides when a newer vehicle state (by send time) has arrived since its last
tick, as an operator reacts to a new video frame; ticks without one send nothing. (With
30 Hz on both sides almost every tick has one.) This also makes the uplink traffic of a
virtual-clock run independent of how far the node runs past the vehicle's end.

The node ends when the vehicle's stream ends (its final clock), or
:data:`common.lifecycle.END_AFTER_LOSS_S` after the vehicle disappeared (killed, or its
host gone) and did not come back.
"""

from __future__ import annotations

import math
from pathlib import Path

from common import jsonio, keys
from common.auth import Auth
from common.clock import make_clock
from common.config import RunConfig
from common.lifecycle import PeerLoss
from common.lookahead import LookaheadParams, lookahead_steer
from common.messages import ReferencePose, SteerCommand, VehicleState
from common.pose import Pose2
from common.runtime import NEVER, Delivered, Node
from common.track import Track
from common.transport import Transport
from operator_side.human_model import (
    HumanModelParams,
    RoundTripFilter,
    decide_reference,
    round_trip_from_echo,
)


class OperatorNode(Node):
    """The remote operator (here the look-ahead driver model)."""

    name = "operator"
    peers = ("netem", "vehicle")
    relays = ("netem",)

    def __init__(self, cfg: RunConfig, transport: Transport, out_dir: Path | None,
                 track: Track, *, auth: Auth):
        super().__init__(transport, cfg.run_id, make_clock(cfg.clock, cfg.wall_origin_unix_us),
                         out_dir / "operator.log" if out_dir else None, auth)
        self.cfg = cfg
        self.out_dir = out_dir
        self.track = track
        oc = cfg.operator
        self.mode = cfg.mode
        self.driver = LookaheadParams(k1_radpm=oc.k1_radpm, k2_s=oc.k2_s)
        self.human = HumanModelParams(horizon_s=oc.horizon_s, frame=oc.reference_frame)
        self.rtt_filter = RoundTripFilter(oc.round_trip_time_constant_s)
        self.rtt = None
        self.rtt_log: list[tuple[int, float]] = []
        self.period_us = 1e6 / oc.rate_hz
        self.v_ref = cfg.vehicle.speed_kph / 3.6
        self.inbox = self.add_inbox(keys.DOWN, (VehicleState,))
        self.up = self.add_outbox(keys.UP)
        self._k = 0
        self._hint: int | None = None
        self.newest: Delivered | None = None
        self._decided_on = -1  # seq of the state of the last decision
        self.processed = 0
        self.stale = 0
        self.decisions = 0
        self.vehicle_loss = PeerLoss("vehicle")

    def next_tick_us(self) -> int | None:
        with self.wake:
            if self.inbox.final and not self.inbox.pending:
                return None
        if self.vehicle_loss.expired():  # nothing more will come: end the run here
            return None
        return round(self._k * self.period_us)

    def next_send_us(self, direction: str) -> int:
        """The operator's promise (virtual clock, :mod:`common.sync`): it sends only at a
        tick that took a state newer than its last decision, so not before the first tick
        after the earliest time such a state can be due — a newer state already pending,
        else the downlink's horizon (every delivery due before it is known; one due at t
        is taken at the first tick after t). A promise beyond the next tick lets the
        vehicle run further ahead before it waits, and spares the clocks of the ticks
        without a decision."""
        nxt = self.next_tick_us()
        if nxt is None:
            return NEVER
        if not self.clock.conservative or self.paced():
            return nxt
        with self.wake:
            newest = None if self.newest is None else self.newest.msg.t_send_us
            due = self.inbox.horizon_us
            for d in self.inbox.pending:
                if d.t_deliver_us < due and (newest is None or d.msg.t_send_us > newest):
                    due = d.t_deliver_us
        if due >= NEVER:
            return NEVER
        k = max(self._k, int(due // self.period_us))
        while round(k * self.period_us) <= due:
            k += 1
        return round(k * self.period_us)

    def _peer_change(self, node: str, alive: bool) -> None:
        super()._peer_change(node, alive)
        self.vehicle_loss.on_change(node, alive)

    def catch_up(self, t_us: int) -> None:
        """Joining a wall-clock run late (a restarted operator): start at the next tick."""
        self._k = max(self._k, math.ceil(t_us / self.period_us))

    def tick(self, t_us: int, delivered: dict[str, list[Delivered]]) -> None:
        self._k += 1
        for d in delivered.get(keys.DOWN, []):
            self.processed += 1
            if self.newest is None or d.msg.t_send_us > self.newest.msg.t_send_us:
                self.newest = d
            else:
                self.stale += 1
        if self.newest is None or self.newest.msg.seq == self._decided_on:
            return
        st: VehicleState = self.newest.msg
        self._decided_on = st.seq
        if self.mode == "lad":
            self._send_steer(t_us, st)
        else:
            self._send_reference(t_us, st)
        self.decisions += 1

    def _send_steer(self, t_us: int, st: VehicleState) -> None:
        # the direction of motion the driver sees: in lad the vehicle runs no EKF and its
        # est_* fields are its actual state (the oracle's sideslip)
        steer, proj = lookahead_steer(self.track, st.oracle_x_m, st.oracle_y_m,
                                      st.oracle_yaw_rad, st.oracle_speed_mps, st.est_beta_rad,
                                      self.driver, self._hint)
        self._hint = proj.index
        self.up.queue(SteerCommand(sender=self.name, seq=self.up.next_seq(), t_send_us=t_us,
                                  steer_rad=steer, speed_mps=self.v_ref, basis_seq=st.seq,
                                  basis_t_us=st.t_send_us))

    def round_trip_s(self, t_us: int, st: VehicleState) -> float:
        """τ for a decision at ``t_us`` on state ``st``: the smoothed echo measurement
        (before the first echo: the state's age); logged for the result."""
        measured = round_trip_from_echo(t_us, st.echo_t_send_us, st.echo_hold_us, math.nan)
        self.rtt = self.rtt_filter.update(self.rtt, measured, t_us)
        tau = RoundTripFilter.value(self.rtt, max(t_us - st.t_send_us, 0) * 1e-6)
        self.rtt_log.append((t_us, tau))
        return tau

    def _send_reference(self, t_us: int, st: VehicleState) -> None:
        tau = self.round_trip_s(t_us, st)
        dec = decide_reference(
            self.track, Pose2(st.oracle_x_m, st.oracle_y_m, st.oracle_yaw_rad),
            Pose2(st.est_x_m, st.est_y_m, st.est_yaw_rad), st.est_speed_mps, tau,
            self.human, self._hint)
        self._hint = dec.c.index
        self.telemetry(t_us, "operator", lambda: {  # built only if someone listens
            "d_x_m": dec.d.x_m, "d_y_m": dec.d.y_m, "tau_s": tau, "l_ind_m": dec.lookahead_m,
            "ref_x_m": dec.pose.x_m, "ref_y_m": dec.pose.y_m,
            "cprime_x_m": dec.c_prime.x_m, "cprime_y_m": dec.c_prime.y_m})
        self.up.queue(ReferencePose(sender=self.name, seq=self.up.next_seq(), t_send_us=t_us,
                                   frame=dec.frame, x_m=dec.pose.x_m, y_m=dec.pose.y_m,
                                   yaw_rad=dec.pose.yaw_rad, speed_mps=self.v_ref,
                                   basis_seq=st.seq, basis_t_us=st.t_send_us))

    def result(self) -> dict:
        taus = [tau for _, tau in self.rtt_log]
        return {"operator_messages": {"sent": self.up.sent, "processed": self.processed,
                                      "stale": self.stale, "rejected": self.inbox.rejected,
                                      "rejections": self.inbox.rejections()},
                "round_trip_s": ({"mean": sum(taus) / len(taus), "min": min(taus),
                                  "max": max(taus)} if taus else None),
                "events": [list(e) for e in self.events], "clock_stats": self.clock_stats()}

    def finish(self) -> None:
        if self.vehicle_loss.expired():
            self.event("info", "the vehicle disappeared; the operator ends")
        super().finish()
        if self.out_dir:
            (self.out_dir / "operator_result.json").write_text(
                jsonio.dumps(self.result(), indent=2) + "\n")
