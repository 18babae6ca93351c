"""The delay proxy (netem/proxy.py): frames, clocks, determinism, rejection, loss, relays.

All but the last test drive a :class:`ProxyNode` on the in-memory bus, where delivery is
synchronous, so every frame is there as soon as ``publish`` returns. The last one runs the
proxy on the wall clock over Zenoh on loopback and measures how late it delivers against
the delay it applied (the one wall-clock figure asserted, with a wide margin).
"""

from __future__ import annotations

import json
import math

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys
from common.auth import Auth
from common.clock import VirtualClock
from common.messages import (
    MAX_MESSAGE_BYTES,
    Clock,
    DecodeError,
    Delivery,
    Heartbeat,
    ReferencePose,
    SteerCommand,
    VehicleState,
    decode,
    encode,
)
from common.runtime import NEVER, read_log
from common.transport import InMemoryBus
from netem.models import LinkConfig
from netem.presets import link_pair_config
from netem.proxy import ProxyNode

RUN = "proxy-test"
PAPER_MIN_US, PAPER_MAX_US = 169_000, 300_000  # SPEC §1: GEV truncated to [0.169, 0.300] s
UPLINK_US = 60_000
STATE_PERIOD_US = 33_333  # 30 Hz


def state(seq: int, t_us: int, x_m: float = 0.0) -> VehicleState:
    return VehicleState(
        sender="vehicle", seq=seq, t_send_us=t_us, est_x_m=x_m + 0.1, est_y_m=-1.5,
        est_yaw_rad=0.3, est_speed_mps=6.1, est_beta_rad=0.01, est_yaw_rate_radps=0.2,
        est_fy_front_n=1800.0, est_fy_rear_n=1300.0, est_steer_rad=0.04, oracle_x_m=x_m,
        oracle_y_m=-1.4, oracle_yaw_rad=0.31, oracle_speed_mps=6.2, echo_seq=seq - 1,
        echo_t_send_us=max(t_us - 60_000, 0), echo_hold_us=1000, safe_stop=False)


def steer(seq: int, t_us: int) -> SteerCommand:
    return SteerCommand(sender="operator", seq=seq, t_send_us=t_us, steer_rad=0.01 * (seq % 7),
                        speed_mps=6.1, basis_seq=seq, basis_t_us=max(t_us - 200_000, 0))


def ref(seq: int, t_us: int) -> ReferencePose:
    return ReferencePose(sender="operator", seq=seq, t_send_us=t_us, frame="global",
                         x_m=float(seq), y_m=0.5, yaw_rad=0.1, speed_mps=6.0, basis_seq=seq,
                         basis_t_us=t_us)


def clock(seq: int, t_us: int, next_send_us: int, final: bool = False) -> Clock:
    return Clock(sender="vehicle", seq=seq, t_send_us=t_us, next_send_us=next_send_us,
                 horizon_us=-1, final=final)


class Harness:
    """A proxy on an in-memory bus, a sending transport and a recording receiver."""

    def __init__(self, delay="paper", seed: int = 1, log_path=None, run: str = RUN):
        self.bus = InMemoryBus()
        self.run = run
        down, up = delay if isinstance(delay, tuple) else link_pair_config(delay)
        self.auth = Auth.for_tests(run)  # every key: the senders' and the receivers'
        self.proxy = ProxyNode(self.bus.transport(), run, VirtualClock(), down, up, seed,
                               log_path, auth=Auth.for_tests(run, "netem"))
        self.proxy.start()
        self.tx = self.bus.transport()
        self.rx = self.bus.transport()
        self.frames: dict[str, list[tuple[str, object]]] = {keys.DOWN: [], keys.UP: []}
        for d in (keys.DOWN, keys.UP):
            opener = self.auth.sealer(f"proxy/{d}")
            self.rx.subscribe(keys.stream(run, d, keys.RX),
                              lambda k, p, d=d, o=opener: self._got(d, k, decode(o.open(p))))

    def _got(self, direction: str, key: str, frame) -> None:
        if not isinstance(frame, Heartbeat):
            self.frames[direction].append((key, frame))

    def seal(self, direction: str, data: bytes) -> bytes:
        """``data`` as a node publishes it: end-to-end and hop tags."""
        e2e = self.auth.sealer(f"e2e/{direction}")
        return self.auth.sealer(f"hop/{direction}").seal(e2e.seal(data))

    def send(self, direction: str, msg) -> bytes:
        data = encode(msg)
        self.tx.publish(keys.stream(self.run, direction, keys.TX, msg.TYPE),
                        self.seal(direction, data))
        return data

    def send_raw(self, direction: str, kind: str, data: bytes) -> None:
        self.tx.publish(keys.stream(self.run, direction, keys.TX, kind), data)

    def deliveries(self, direction: str) -> list[Delivery]:
        return [f for _, f in self.frames[direction] if isinstance(f, Delivery)]

    def clocks(self, direction: str) -> list[Clock]:
        return [f for _, f in self.frames[direction] if isinstance(f, Clock)]

    def close(self) -> None:
        self.proxy.close()


def essence(f: Delivery) -> tuple:
    """A frame without its forwarding time stamp (the proxy's wall clock, even when the
    timeline is virtual; see the Delivery docstring)."""
    return f.seq, f.t_deliver_us, f.delay_us, f.copy, f.payload


# --- virtual clock: frames and clocks ----------------------------------------------------
def test_virtual_frames_wrap_the_original_bytes_with_the_delay(tmp_path):
    h = Harness("paper", seed=4, log_path=tmp_path / "netem.log")
    seen_tx = []
    h.rx.subscribe(keys.stream(RUN, keys.DOWN, keys.TX), lambda k, p: seen_tx.append(k))
    n = 300
    sent = [h.send(keys.DOWN, state(i, 1_000_000 + i * STATE_PERIOD_US, i * 0.2))
            for i in range(n)]
    assert [k for k, _ in h.frames[keys.DOWN]] == [keys.stream(RUN, keys.DOWN, keys.RX,
                                                               "state")] * n
    frames = h.deliveries(keys.DOWN)
    assert len(frames) == n and len(seen_tx) == n  # the proxy never writes on a tx key
    for i, (f, data) in enumerate(zip(frames, sent, strict=True)):
        t_send = 1_000_000 + i * STATE_PERIOD_US
        assert f.payload == data  # byte-identical, never re-encoded
        assert decode(f.payload) == state(i, t_send, i * 0.2)
        assert f.t_deliver_us == t_send + f.delay_us
        assert PAPER_MIN_US <= f.delay_us <= PAPER_MAX_US
        assert (f.sender, f.seq, f.copy) == ("netem", i, 0)
    delays = np.array([f.delay_us for f in frames])
    assert len(set(delays)) > n // 2  # a distribution, not a constant
    # GEV(0.29, 0.200, 0.009) median: mu + sigma((ln 2)^-xi - 1)/xi = 0.2035 s
    assert np.median(delays) == pytest.approx(203_500, abs=3_000)
    s = h.proxy.stats()["downlink"]
    assert (s["sent"], s["delivered"], s["rejected"]) == (n, n, 0)
    assert s["min_delay_s"] == pytest.approx(0.169)
    assert h.frames[keys.UP] == []
    h.close()
    log = read_log(tmp_path / "netem.log")
    assert [r[1] for r in log].count("rx") == n and [r[1] for r in log].count("tx") == n
    assert [r[3] for r in log if r[1] == "rx"] == sent


def test_constant_uplink_delays_every_message_exactly():
    h = Harness("paper")
    sent = []
    for i in range(200):
        msg = steer(i, 50_000 + i * 33_333) if i % 3 else ref(i, 50_000 + i * 33_333)
        sent.append((msg, h.send(keys.UP, msg)))
    frames = h.deliveries(keys.UP)
    assert [f.delay_us for f in frames] == [UPLINK_US] * 200
    for f, (msg, data) in zip(frames, sent, strict=True):
        assert f.t_deliver_us == msg.t_send_us + UPLINK_US and f.payload == data
    assert [k.rsplit("/", 1)[1] for k, _ in h.frames[keys.UP]] == [m.TYPE for m, _ in sent]
    h.close()


@pytest.mark.parametrize("direction, min_us", [(keys.DOWN, PAPER_MIN_US), (keys.UP, UPLINK_US)])
def test_clock_promise_becomes_horizon_plus_min_delay(direction, min_us):
    h = Harness("paper")
    min_delay_s = 0.169 if direction == keys.DOWN else 0.060
    assert min_us == math.floor(min_delay_s * 1e6)
    for i, n in enumerate((0, 33_333, 1_234_567, -5, NEVER - 1, NEVER)):
        h.send(direction, clock(i, max(n, 0) if n < NEVER else 7, n))
    got = h.clocks(direction)
    assert [c.next_send_us for c in got] == [0, 33_333, 1_234_567, -5, NEVER - 1, NEVER]
    assert [c.horizon_us for c in got] == [min_us, 33_333 + min_us, 1_234_567 + min_us,
                                           min_us - 5, NEVER, NEVER]
    assert all(c.sender == "netem" and not c.final for c in got)
    assert h.proxy.stats()["downlink" if direction == keys.DOWN else "uplink"]["clocks"] == 6
    assert not h.proxy.done.is_set()
    h.close()


def test_final_clocks_on_both_directions_end_the_proxy():
    h = Harness("paper")
    h.send(keys.DOWN, state(0, 0))
    h.send(keys.DOWN, clock(1, 10, NEVER, final=True))
    assert h.clocks(keys.DOWN)[-1].final and h.clocks(keys.DOWN)[-1].horizon_us == NEVER
    assert not h.proxy.done.is_set()  # the uplink is still open
    h.send(keys.UP, steer(0, 0))
    h.send(keys.UP, clock(1, 10, NEVER, final=True))
    assert h.proxy.done.is_set()
    h.close()


# --- determinism -------------------------------------------------------------------------
def _downlink_sequence(n: int = 400) -> list:
    out = []
    for i in range(n):
        out.append(state(i, i * STATE_PERIOD_US))
        if i % 10 == 9:
            out.append(clock(i, i * STATE_PERIOD_US, (i + 1) * STATE_PERIOD_US))
    return out


def test_same_seed_same_frames_and_seed_matters():
    """The lossy preset exercises every random draw: loss, delay and duplication."""
    runs = []
    for seed in (21, 21, 22):
        h = Harness("lossy", seed=seed)
        for m in _downlink_sequence(1200):  # ~6 duplicates expected; none: p = 0.0025
            h.send(keys.DOWN, m)
        for i in range(300):
            h.send(keys.UP, steer(i, i * 33_333))
        runs.append({d: [essence(f) for f in h.deliveries(d)] for d in (keys.DOWN, keys.UP)})
        dup = [f for f in h.deliveries(keys.DOWN) if f.copy == 1]
        assert dup, "the lossy preset duplicates 0.5 % of the downlink messages"
        originals = {f.payload: f for f in h.deliveries(keys.DOWN) if f.copy == 0}
        for f in dup:
            assert f.t_deliver_us >= originals[f.payload].t_deliver_us
        h.close()
    assert runs[0] == runs[1]
    assert runs[0][keys.DOWN] != runs[2][keys.DOWN]
    assert runs[0][keys.UP] != runs[2][keys.UP]  # 1 % Bernoulli loss lands elsewhere


@pytest.mark.parametrize("pattern", ["none", "every", "bursts"])
def test_downlink_delays_do_not_depend_on_uplink_interleaving(pattern):
    """Each direction draws from its own random stream spawned from the seed."""
    reference = Harness("lossy", seed=5)
    for m in _downlink_sequence():
        reference.send(keys.DOWN, m)
    expected = [essence(f) for f in reference.deliveries(keys.DOWN)]
    reference.close()

    h = Harness("lossy", seed=5)
    up = 0
    for i, m in enumerate(_downlink_sequence()):
        k = {"none": 0, "every": 1, "bursts": 25 if i % 40 == 0 else 0}[pattern]
        for _ in range(k):
            h.send(keys.UP, steer(up, up * 10_000))
            up += 1
        h.send(keys.DOWN, m)
    assert [essence(f) for f in h.deliveries(keys.DOWN)] == expected
    h.close()


# --- bad input ---------------------------------------------------------------------------
def _garbage(rng: np.random.Generator) -> list[bytes]:
    good = encode(state(1, 1000))
    d = msgpack.unpackb(good)
    no_field = {k: v for k, v in d.items() if k != "est_x_m"}
    out = [bytes(rng.integers(0, 256, size=int(n), dtype=np.uint8))
           for n in rng.integers(0, 400, size=40)]
    out += [good[:k] for k in (0, 1, 5, len(good) // 2, len(good) - 1)]  # truncated
    out += [msgpack.packb(x) for x in (
        [1, 2, 3], None, {"v": 2, "type": "nope"}, {**d, "v": 1}, no_field,
        {**d, "est_x_m": float("nan")}, {**d, "surplus": 1}, {**d, "seq": -1})]
    out.append(b"\x00" * (MAX_MESSAGE_BYTES + 2000))  # oversized
    return out


def test_garbage_is_rejected_counted_and_does_not_stop_the_flow(tmp_path):
    h = Harness("paper", seed=3, log_path=tmp_path / "netem.log")
    garbage = _garbage(np.random.default_rng(8))
    for data in garbage:  # bare (the hop tag fails) and sealed (the decoder rejects it)
        for kind in ("state", "clock"):
            h.send_raw(keys.DOWN, kind, data)  # publish() would raise if on_sample did
            h.send_raw(keys.DOWN, kind, h.seal(keys.DOWN, data))
        h.send_raw(keys.UP, "ref", data)
        h.send_raw(keys.UP, "ref", h.seal(keys.UP, data))
    s = h.proxy.stats()
    assert s["downlink"]["rejected"] == 4 * len(garbage)
    assert s["uplink"]["rejected"] == 2 * len(garbage)
    assert s["uplink"]["rejected_by_reason"]["tag"] == len(garbage)
    assert s["downlink"]["sent"] == s["uplink"]["sent"] == 0  # no random draw consumed
    assert h.frames == {keys.DOWN: [], keys.UP: []}
    data = h.send(keys.DOWN, state(0, 0))
    h.send(keys.UP, steer(0, 0))
    assert [f.payload for f in h.deliveries(keys.DOWN)] == [data]
    assert len(h.deliveries(keys.UP)) == 1
    # and the first valid message draws the same delay as on a proxy that saw no garbage
    clean = Harness("paper", seed=3)
    clean.send(keys.DOWN, state(0, 0))
    assert essence(clean.deliveries(keys.DOWN)[0]) == essence(h.deliveries(keys.DOWN)[0])
    h.close()
    rejected = [r for r in read_log(tmp_path / "netem.log") if r[1] == "rej"]
    assert len(rejected) == 6 * len(garbage) and all(r[2] for r in rejected)  # with a reason


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_arbitrary_bytes_never_raise(data):
    h = Harness((LinkConfig(), LinkConfig()))
    h.send_raw(keys.DOWN, "state", data)  # without tags: always rejected
    assert h.proxy.stats()["downlink"]["rejected_by_reason"] == {"tag": 1}
    h.send_raw(keys.DOWN, "state", h.seal(keys.DOWN, data))  # sealed: the decoder decides
    try:
        msg = decode(data)
        valid = not isinstance(msg, Heartbeat) or not msg.payload
        framed = valid and not isinstance(msg, Heartbeat)
    except DecodeError:
        valid = framed = False
    s = h.proxy.stats()["downlink"]
    assert s["rejected"] == (1 if valid else 2)
    assert len(h.frames[keys.DOWN]) == (1 if framed else 0)


def test_valid_message_at_the_end_of_time_does_not_raise():
    h = Harness("paper")
    h.send(keys.UP, steer(0, 2**62))  # the largest t_send_us decode() accepts
    s = h.proxy.stats()["uplink"]
    assert s["rejected"] == 1 and not h.deliveries(keys.UP)  # counted, not forwarded
    h.send(keys.UP, steer(1, 0))
    assert h.deliveries(keys.UP)[-1].t_deliver_us == UPLINK_US
    h.close()


def test_oversized_frame_on_a_tx_key_is_rejected():
    h = Harness("paper")
    inner = Delivery(sender="x", seq=0, t_send_us=0, t_deliver_us=0, delay_us=0, copy=0,
                     payload=b"\0" * MAX_MESSAGE_BYTES, payload_tag=bytes(16))
    data = encode(inner)
    assert len(data) > MAX_MESSAGE_BYTES  # accepted by decode(): the frame limit is larger
    h.send_raw(keys.DOWN, "delivery", h.seal(keys.DOWN, data))
    assert h.proxy.stats()["downlink"]["rejected"] == 1
    h.close()


# --- loss --------------------------------------------------------------------------------
def test_bernoulli_loss_matches_the_drop_count():
    down = LinkConfig.from_dict({"delay": {"model": "constant", "value_s": 0.2},
                                 "loss": {"model": "bernoulli", "p": 0.25}})
    h = Harness((down, LinkConfig()), seed=9)
    n = 400
    for i in range(n):
        h.send(keys.DOWN, state(i, i * STATE_PERIOD_US))
    got = {decode(f.payload).seq for f in h.deliveries(keys.DOWN)}
    missing = set(range(n)) - got
    s = h.proxy.stats()["downlink"]
    assert s["dropped_loss"] == len(missing) and s["delivered"] == len(got)
    assert s["sent"] == n and s["dropped_queue"] == 0
    assert 60 <= len(missing) <= 140  # 100 expected, sd 8.7
    assert [f.seq for f in h.deliveries(keys.DOWN)] == list(range(len(got)))  # frames count on
    h.close()


# --- liveliness relay and statistics -------------------------------------------------------
def test_liveliness_relay_follows_the_original():
    h = Harness("paper")
    seen = []
    h.rx.watch_alive(keys.alive(RUN), lambda k, alive: seen.append((k, alive)))
    assert seen == [(keys.alive(RUN, "netem"), True)]  # the proxy's own token
    operator = h.bus.transport()
    tok = operator.declare_alive(keys.alive(RUN, "operator"))
    assert set(seen[-2:]) == {(keys.alive(RUN, "operator"), True),
                              (keys.alive(RUN, "operator", relay=True), True)}
    viz = operator.declare_alive(keys.alive(RUN, "viz"))  # not a relayed node
    other = operator.declare_alive(keys.alive("other-run", "operator"))  # not this run
    assert (keys.alive(RUN, "viz", relay=True), True) not in seen
    assert all("other-run" not in k for k, _ in seen)
    tok.close()
    assert set(seen[-2:]) == {(keys.alive(RUN, "operator"), False),
                              (keys.alive(RUN, "operator", relay=True), False)}
    vehicle = h.bus.transport().declare_alive(keys.alive(RUN, "vehicle"))
    assert (keys.alive(RUN, "vehicle", relay=True), True) in seen[-2:]
    h.close()
    assert (keys.alive(RUN, "vehicle", relay=True), False) in seen
    assert seen[-1][1] is False and (keys.alive(RUN, "netem"), False) in seen
    for t in (viz, other, vehicle):
        t.close()


def test_stats_are_queryable_as_json():
    h = Harness("paper")
    q = h.bus.transport()
    (empty,) = q.query(keys.netem_stats(RUN))
    s0 = json.loads(empty)
    assert s0["downlink"]["sent"] == 0
    assert s0["downlink"]["delay_s"]["p50"] is None  # no statistics before traffic: null
    for i in range(30):
        h.send(keys.DOWN, state(i, i * STATE_PERIOD_US))
    for i in range(12):
        h.send(keys.UP, steer(i, i * 33_333))
    h.send(keys.UP, clock(12, 0, 33_333))
    h.send_raw(keys.UP, "steer", b"\xc1")
    (reply,) = q.query(keys.netem_stats(RUN))
    s = json.loads(reply)
    assert (s["downlink"]["sent"], s["downlink"]["delivered"]) == (30, 30)
    assert (s["uplink"]["sent"], s["uplink"]["rejected"], s["uplink"]["clocks"]) == (12, 1, 1)
    assert s["uplink"]["delay_s"]["max"] == pytest.approx(0.060)
    assert PAPER_MIN_US / 1e6 <= s["downlink"]["delay_s"]["min"] <= PAPER_MAX_US / 1e6
    assert q.query(keys.netem_stats("other-run")) == []
    h.close()
    assert q.query(keys.netem_stats(RUN)) == []


# --- wall clock over Zenoh ------------------------------------------------------------------
@pytest.mark.slow
def test_wall_clock_delivery_over_zenoh_is_complete_and_never_early():
    """400 states at 100 Hz through the paper downlink on loopback, wall clock: every frame
    arrives, intact, with a delay in the link's range, and none before its send time plus
    that delay. How late they are depends on the machine's load: ``srpt bench proxy``
    measures it (here: p50 0.3-0.4 ms, p99 0.6-2 ms on an idle machine; 14 ms p99 once with
    three test runs on two cores), and this test only prints it."""
    from tools.proxy_accuracy import measure_wall_delivery

    res = measure_wall_delivery("paper", n=400, rate_hz=100.0)
    assert res.arrived == list(range(400)) and res.intact
    assert np.all((PAPER_MIN_US / 1e3 <= res.delay_ms) & (res.delay_ms <= PAPER_MAX_US / 1e3))
    s = res.summary()
    print(f"\nwall-clock proxy lateness over Zenoh loopback, N=400: p50 {s['late_ms_p50']:.3f} "
          f"ms, p99 {s['late_ms_p99']:.3f} ms, max {s['late_ms_max']:.3f} ms, min "
          f"{s['late_ms_min']:.3f} ms")
    assert res.late_ms.min() > -0.5  # never early (the send stamp precedes the proxy's)
    sched = res.scheduler_late_ms
    assert sched["n"] == 400 and sched["min"] >= 0.0  # the scheduler never publishes early


# --- promises carried by data messages (virtual clock) ------------------------------------
def test_a_carried_promise_goes_with_the_last_copy_or_alone_when_none_arrives():
    """A data message's ``next_send_us`` reaches the receiver as the ``horizon_us`` of the
    frame of its last copy (+ the link's minimum delay; the other copies carry -1); when no
    copy is forwarded (lost) it goes on in a clock of its own; without a promise (-1) no
    horizon is sent at all."""
    base = {"delay": {"model": "constant", "value_s": 0.2}}
    dup = LinkConfig.from_dict(base | {"duplicate": {"prob": 1.0, "extra_delay_s": 0.01}})
    lost = LinkConfig.from_dict(base | {"loss": {"model": "bernoulli", "p": 1.0}})
    h = Harness((dup, lost), seed=2)
    promised = msgspec.structs.replace(state(0, 0), next_send_us=40_000)
    h.send(keys.DOWN, promised)
    frames = h.deliveries(keys.DOWN)
    assert [f.copy for f in frames] == [0, 1]
    assert [f.horizon_us for f in frames] == [-1, 40_000 + 200_000]
    assert decode(frames[1].payload) == promised  # the message itself is not rewritten
    h.send(keys.DOWN, state(1, 40_000))  # no promise: no horizon
    assert [f.horizon_us for f in h.deliveries(keys.DOWN)[2:]] == [-1, -1]
    assert h.clocks(keys.DOWN) == []
    h.send(keys.UP, msgspec.structs.replace(ref(0, 0), next_send_us=33_333))
    assert h.deliveries(keys.UP) == []
    (c,) = h.clocks(keys.UP)
    assert (c.next_send_us, c.horizon_us, c.final) == (33_333, 33_333 + 200_000, False)
    s = h.proxy.stats()
    assert s["uplink"]["promises_alone"] == 1 and s["downlink"]["promises_alone"] == 0
    assert s["uplink"]["clocks"] == 0  # none was received: the promise came with the ref
    h.close()
