"""How punctually the delay proxy delivers on the wall clock, over Zenoh on loopback.

:func:`measure_wall_delivery` starts a proxy (wall clock) and two Zenoh peers on
``127.0.0.1``, sends ``n`` vehicle states at ``rate_hz`` through the downlink of a link
preset and records when each delivery frame arrives. Lateness = arrival − (send + the delay
the proxy applied): what the network emulation adds to the delay it means to apply (the
scheduler's wake-up, two Zenoh hops, decoding). ``srpt bench proxy`` prints its
percentiles; the test suite checks the properties that do not depend on the machine's load
(every frame arrives, intact, with a delay in the link's range, and none early).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from common import keys
from common.auth import Auth, Keyring
from common.clock import WallClock
from common.messages import Clock, Delivery, Heartbeat, VehicleState, decode, encode

RUN_ID = "wall-accuracy"


def _state(seq: int, t_us: int) -> VehicleState:
    return VehicleState(
        sender="vehicle", seq=seq, t_send_us=t_us, est_x_m=0.1, est_y_m=-1.5, est_yaw_rad=0.3,
        est_speed_mps=6.1, est_beta_rad=0.01, est_yaw_rate_radps=0.2, est_fy_front_n=1800.0,
        est_fy_rear_n=1300.0, est_steer_rad=0.04, oracle_x_m=0.0, oracle_y_m=-1.4,
        oracle_yaw_rad=0.31, oracle_speed_mps=6.2, echo_seq=max(seq - 1, 0),
        echo_t_send_us=max(t_us - 60_000, 0), echo_hold_us=1000, safe_stop=False)


@dataclass(frozen=True)
class WallDelivery:
    """What :func:`measure_wall_delivery` observed (times in ms, per message in seq order)."""

    n: int
    arrived: list[int]
    """Sequence numbers that arrived, sorted."""
    intact: bool
    """Every arrived frame carries the bytes that were sent."""
    delay_ms: np.ndarray
    """The delay the proxy applied to each message."""
    late_ms: np.ndarray
    """Arrival − (send + applied delay) per message."""
    scheduler_late_ms: dict
    """The proxy's own scheduler lateness (publish − due), its stats() figures."""

    def summary(self) -> dict:
        p50, p99 = np.percentile(self.late_ms, [50, 99]) if self.late_ms.size else (None,) * 2
        return {"n": self.n, "arrived": len(self.arrived), "intact": self.intact,
                "late_ms_p50": float(p50), "late_ms_p99": float(p99),
                "late_ms_max": float(self.late_ms.max()),
                "late_ms_min": float(self.late_ms.min()),
                "scheduler_late_ms": self.scheduler_late_ms}


def measure_wall_delivery(delay: str = "paper", n: int = 400, rate_hz: float = 100.0,
                          seed: int = 11, timeout_s: float = 10.0) -> WallDelivery:
    """Send ``n`` states at ``rate_hz`` through a wall-clock proxy with ``delay``'s downlink.

    All sessions are on loopback with a fresh port. Raises TimeoutError when the route does
    not come up or the frames do not all arrive within ``timeout_s`` after the last send.
    """
    from common.zenoh_transport import ZenohConfig, ZenohTransport
    from netem.presets import link_pair_config
    from netem.proxy import ProxyNode
    from tools.runner import free_port

    if n < 1 or rate_hz <= 0:
        raise ValueError("n must be ≥ 1 and rate_hz > 0")
    ep = f"tcp/127.0.0.1:{free_port()}"
    down, up = link_pair_config(delay)
    opened: list = []
    proxy = None
    lock = threading.Lock()
    arrivals: dict[int, tuple[int, Delivery]] = {}
    clocks: list[Clock] = []
    sent: dict[int, tuple[int, bytes]] = {}
    try:
        opened.append(ZenohTransport(ZenohConfig(listen=(ep,))))
        sender = ZenohTransport(ZenohConfig(connect=(ep,)))
        opened.append(sender)
        receiver = ZenohTransport(ZenohConfig(connect=(ep,)))
        opened.append(receiver)
        ring = Keyring.generate()  # the proxy gets its part, the ends seal and open
        proxy = ProxyNode(opened[0], RUN_ID, WallClock(), down, up, seed=seed,
                          auth=Auth(ring.for_role("netem"), RUN_ID))
        proxy.start()
        e2e, hop = ring.sealer("e2e/down", RUN_ID), ring.sealer("hop/down", RUN_ID)
        opener = ring.sealer("proxy/down", RUN_ID)

        def on_rx(key: str, payload: bytes) -> None:
            t_ns = time.monotonic_ns()
            frame = decode(opener.open(payload))
            with lock:
                if isinstance(frame, Heartbeat):
                    return
                if isinstance(frame, Clock):
                    clocks.append(frame)
                else:
                    arrivals[decode(frame.payload).seq - first[0]] = (t_ns, frame)

        first = [2**62]  # the states' seqs follow the clocks' (one sequence per stream)
        receiver.subscribe(keys.stream(RUN_ID, keys.DOWN, keys.RX), on_rx)
        # Clocks are forwarded at once: one coming through proves both routes exist.
        deadline = time.monotonic() + timeout_s
        i = 0
        while True:
            sender.publish(keys.stream(RUN_ID, keys.DOWN, keys.TX, "clock"),
                           hop.seal(e2e.seal(encode(Clock(
                               sender="vehicle", seq=i, t_send_us=0, next_send_us=0,
                               horizon_us=-1, final=False)))))
            i += 1
            time.sleep(0.02)
            with lock:
                if clocks:
                    break
            if time.monotonic() > deadline:
                raise TimeoutError("no route sender -> proxy -> receiver")
        first[0] = i
        period_ns = int(round(1e9 / rate_hz))
        t0 = time.monotonic_ns() + period_ns
        for seq in range(n):
            target = t0 + seq * period_ns
            left = target - time.monotonic_ns()
            if left > 0:
                time.sleep(left / 1e9)
            data = encode(_state(i + seq, (target - t0) // 1000))  # seq after the clocks'
            t_send = time.monotonic_ns()
            sender.publish(keys.stream(RUN_ID, keys.DOWN, keys.TX, "state"),
                           hop.seal(e2e.seal(data)))
            sent[seq] = (t_send, data)
        deadline = time.monotonic() + timeout_s
        while True:
            with lock:
                if len(arrivals) >= n:
                    break
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(arrivals)} of {n} frames arrived")
            time.sleep(0.01)
        sched = proxy.stats().get("scheduler_lateness_ms", {})
    finally:
        if proxy is not None:
            proxy.close()
        for t in reversed(opened):
            t.close()
    seqs = sorted(arrivals)
    delay_ms = np.array([arrivals[s][1].delay_us / 1e3 for s in seqs])
    late_ms = np.array([(arrivals[s][0] - (sent[s][0] + arrivals[s][1].delay_us * 1000)) / 1e6
                        for s in seqs])
    intact = all(arrivals[s][1].payload == sent[s][1] for s in seqs)
    return WallDelivery(n, seqs, intact, delay_ms, late_ms, sched)
