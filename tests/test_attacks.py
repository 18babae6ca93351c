"""Issue 13, items 1-3: the attacks tried on main, each against an authenticated run.

Each lap runs on the virtual clock in one process (in-memory bus) with an attacker on the
same bus: a transport that may publish anything, declare any token and hear every key
(the ``tx`` keys included), but holds none of the run's keys. It acts from a subscription
to the vehicle's telemetry, which the vehicle publishes from its tick, outside any
callback of the proxy. Every injected message must be rejected and counted by reason, and
the attacked lap's trajectory must be byte-identical to the unattacked one.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from common import keys
from common.auth import Auth, AuthError, Keyring, Policy
from common.config import load_config
from common.messages import (
    Clock,
    Delivery,
    Heartbeat,
    SteerCommand,
    VehicleState,
    decode,
    encode,
)
from common.runtime import Inbox, RunLog
from common.transport import InMemoryBus
from tools import runner

SHORT = ["vehicle.s_end_m=30"]  # lad, ~4.8 s simulated


class Attacker:
    """Hears every sample of the run, and at the ``at``-th vehicle telemetry sample (about
    ``at / 10`` s into the lap) publishes what ``act`` returns."""

    def __init__(self, bus: InMemoryBus, run_id: str, act=None, at: int = 12):
        self.t = bus.transport()
        self.run_id = run_id
        self.act, self.at, self.n = act, at, 0
        self.heard: dict[str, list[tuple[str, bytes]]] = {"tx": [], "rx": []}
        self.injected = 0
        for d in (keys.DOWN, keys.UP):
            for side in ("tx", "rx"):
                self.t.subscribe(keys.stream(run_id, d, side),
                                 lambda k, p, side=side: self.heard[side].append((k, p)))
        self.t.subscribe(keys.telemetry(run_id, "vehicle", "vehicle"), self._tick)

    def _tick(self, key: str, payload: bytes) -> None:
        self.n += 1
        if self.act is not None and self.n == self.at:
            for k, p in self.act(self):
                self.t.publish(k, p)
                self.injected += 1

    def key(self, direction: str, side: str, kind: str) -> str:
        return keys.stream(self.run_id, direction, side, kind)

    def last(self, side: str, part: str) -> tuple[str, bytes]:
        """The last sample heard on a ``side`` key containing ``part``."""
        return next((k, p) for k, p in reversed(self.heard[side]) if part in k)


def lap(tmp_path: Path, name: str, act=None, run_id: str = "attack", keyring=None,
        spoof_tokens: tuple[str, ...] = ()) -> tuple[dict, bytes, Attacker]:
    cfg = load_config(None, SHORT + [f"run_id={run_id}"], mode="lad", delay="paper",
                      transport="inprocess", out_dir=str(tmp_path / name))
    cfg, run_dir = runner.prepare_run(cfg)
    bus = InMemoryBus()
    attacker = Attacker(bus, cfg.run_id, act)
    for node in spoof_tokens:  # "relay/x": the proxy's mirror of x's token
        attacker.t.declare_alive(keys.alive(cfg.run_id, node.split("/")[-1],
                                            relay=node.startswith("relay/")))
    t0 = time.perf_counter()
    results = runner.run_inprocess(cfg, run_dir, keyring=keyring or Keyring.generate(), bus=bus)
    summary = runner.summarize(cfg, run_dir, time.perf_counter() - t0, results)
    return summary, (run_dir / "vehicle_traj.csv").read_bytes(), attacker


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    summary, traj, attacker = lap(tmp_path_factory.mktemp("clean"), "clean")
    assert summary["completed"] and summary["messages"]["rejected"] == 0
    assert summary["rejections"] == {"by_reason": {}, "duplicates": 0}
    assert attacker.n >= 12  # the attack moment is inside the lap
    return summary, traj


def steer(seq: int, t_us: int, **kw) -> SteerCommand:
    return SteerCommand(sender="operator", seq=seq, t_send_us=t_us, steer_rad=0.6,
                        speed_mps=12.0, basis_seq=-1, basis_t_us=0, **kw)


OTHER = Keyring.generate()  # keys the attacker made up: not the run's


def forged_reference(a: Attacker):
    """References and steers on the operator's tx keys: no tag, and tags of other keys."""
    body = encode(steer(10**6, 10**6))
    fake = Auth(OTHER, a.run_id)
    sealed = fake.sealer("hop/up").seal(fake.sealer("e2e/up").seal(body))
    return [(a.key(keys.UP, "tx", "steer"), body), (a.key(keys.UP, "tx", "steer"), sealed),
            (a.key(keys.UP, "tx", "steer"), body + bytes(32))]


def future_stamp(a: Attacker):
    """One reference stamped t_send_us = 2^62, to the proxy and straight to the vehicle."""
    body = encode(steer(10**6, 2**62))
    fake = Auth(OTHER, a.run_id)
    tx = fake.sealer("hop/up").seal(fake.sealer("e2e/up").seal(body))
    frame = encode(Delivery(sender="netem", seq=10**6, t_send_us=0, t_deliver_us=2**62,
                            delay_us=0, copy=0, payload=body,
                            payload_tag=fake.sealer("e2e/up").mac(body)))
    return [(a.key(keys.UP, "tx", "steer"), tx),
            (a.key(keys.UP, "rx", "steer"), fake.sealer("proxy/up").seal(frame))]


def forged_final(a: Attacker):
    """``final`` clocks for the downlink: to the proxy and straight to the operator."""
    fake = Auth(OTHER, a.run_id)
    body = encode(Clock(sender="vehicle", seq=10**6, t_send_us=0, next_send_us=2**62,
                        horizon_us=-1, final=True))
    proxy_clock = encode(Clock(sender="netem", seq=10**6, t_send_us=0, next_send_us=2**62,
                               horizon_us=2**62, final=True, payload=body,
                               payload_tag=fake.sealer("e2e/down").mac(body)))
    return [(a.key(keys.DOWN, "tx", "clock"), fake.sealer("hop/down").seal(
                fake.sealer("e2e/down").seal(body))),
            (a.key(keys.DOWN, "rx", "clock"), fake.sealer("proxy/down").seal(proxy_clock)),
            (a.key(keys.DOWN, "rx", "clock"), proxy_clock)]


def skipping_the_proxy(a: Attacker):
    """A real steer (body and end-to-end tag, as heard on up/rx) in a frame of the
    attacker's own, straight onto up/rx: bare, and sealed with a key of its own."""
    _, sample = a.last("rx", "/up/rx/steer")
    real = decode(sample[:-16])
    frame = encode(Delivery(sender="netem", seq=10**6, t_send_us=0,
                            t_deliver_us=real.t_deliver_us, delay_us=0, copy=0,
                            payload=real.payload, payload_tag=real.payload_tag))
    return [(a.key(keys.UP, "rx", "steer"), frame),
            (a.key(keys.UP, "rx", "steer"), Auth(OTHER, a.run_id).sealer("proxy/up")
             .seal(frame))]


def tampered_byte(a: Attacker):
    """A real sample with one byte changed (in the message, in a tag), on tx and on rx;
    and a real rx frame replayed as it is."""
    out = []
    for side, part in (("tx", "/up/tx/steer"), ("rx", "/up/rx/steer")):
        key, sample = a.last(side, part)
        for i in (40, len(sample) - 1):  # a byte of the body, the last byte of the tag
            bad = bytearray(sample)
            bad[i] ^= 0x01
            out.append((key, bytes(bad)))
    out.append(a.last("rx", "/up/rx/steer"))  # a replay: the same frame again
    return out


ATTACKS = {
    # name: (attack, the rejections it must cause in the summary)
    "forged_reference": (forged_reference, {"tag": 3}),
    "future_stamp": (future_stamp, {"tag": 2}),
    "forged_final": (forged_final, {"tag": 3}),
    "skipping_the_proxy": (skipping_the_proxy, {"tag": 2}),
    "tampered_byte": (tampered_byte, {"tag": 4, "replay": 1}),
}


@pytest.mark.parametrize("name", list(ATTACKS))
def test_attack_is_rejected_counted_and_changes_nothing(clean, tmp_path, name):
    act, expected = ATTACKS[name]
    summary, traj, attacker = lap(tmp_path, name, act)
    assert attacker.injected == sum(expected.values())
    assert summary["rejections"]["by_reason"] == expected
    assert summary["messages"]["rejected"] == sum(expected.values())
    assert summary["completed"] and summary["safe_stops"] == clean[0]["safe_stops"] == 0
    assert traj == clean[1]  # byte for byte


def test_cross_run_replay_is_rejected(clean, tmp_path):
    """Every tx and rx sample of one run, replayed into another run under the same key
    file: the keys are the run's own, so every tag fails."""
    ring = Keyring.generate()
    _, _, first = lap(tmp_path, "first", run_id="run-a", keyring=ring)
    recorded = first.heard["tx"] + first.heard["rx"]
    recorded = [(k, p) for k, p in recorded if "/heartbeat" not in k][::25]  # a sample

    def replay(a: Attacker):
        return [(k.replace("/run-a/", f"/{a.run_id}/"), p) for k, p in recorded]

    summary, traj, attacker = lap(tmp_path, "second", replay, run_id="run-b", keyring=ring)
    assert attacker.injected == len(recorded) > 20
    assert summary["rejections"]["by_reason"] == {"tag": len(recorded)}
    assert traj == clean[1]


def test_spoofed_liveliness_tokens_change_nothing(clean, tmp_path):
    summary, traj, _ = lap(tmp_path, "spoofed", spoof_tokens=(
        "operator", "vehicle", "netem", "relay/operator", "relay/vehicle"))
    assert traj == clean[1] and summary["rejections"]["by_reason"] == {}


# --- liveliness: tokens must be confirmed by authenticated heartbeats -------------------------
FAST_BEATS = ["auth.heartbeat_period_s=0.05", "auth.heartbeat_timeout_s=0.3"]


def _nodes(run_id: str, extra=(), with_operator: bool = True):
    cfg = load_config(None, SHORT + FAST_BEATS + [f"run_id={run_id}", *extra], mode="lad",
                      delay="paper", transport="inprocess")
    bus, ring = InMemoryBus(), Keyring.generate()
    proxy = runner.make_proxy(cfg, bus.transport(), None, ring)
    vehicle = runner.make_vehicle(cfg, bus.transport(), None, ring)
    operator = runner.make_operator(cfg, bus.transport(), None, ring) if with_operator else None
    return bus, proxy, vehicle, operator


def _wait(pred, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_a_spoofed_token_does_not_start_a_run():
    bus, proxy, vehicle, _ = _nodes("nostart", with_operator=False)
    attacker = bus.transport()
    attacker.declare_alive(keys.alive("nostart", "operator"))
    attacker.declare_alive(keys.alive("nostart", "operator", relay=True))
    proxy.start()
    vehicle.start()
    try:
        assert _wait(lambda: vehicle.peer_watch.alive("netem"))  # the proxy beats
        time.sleep(0.5)  # well over a heartbeat timeout
        assert not vehicle.peer_watch.alive("operator") and not vehicle.peers_present()
        # a heartbeat the attacker makes up is rejected, not counted as a sign of life
        fake = Auth(OTHER, "nostart")
        hb = encode(Heartbeat(sender="netem", seq=0, t_send_us=0, payload=encode(
            Heartbeat(sender="operator", seq=0, t_send_us=0)), payload_tag=bytes(16)))
        attacker.publish(keys.stream("nostart", keys.UP, keys.RX, "heartbeat"),
                         fake.sealer("proxy/up").seal(hb))
        assert not vehicle.peer_watch.alive("operator")
        assert vehicle.inbox.rejections() == {"tag": 1}
    finally:
        vehicle.close()
        proxy.close()


def test_a_spoofed_token_does_not_hide_a_death():
    """The operator dies while a token under its name stays: its heartbeats stop, so the
    vehicle loses it within the heartbeat timeout (and, on the virtual clock, stops
    waiting for it rather than stalling)."""
    bus, proxy, vehicle, operator = _nodes("nohide")
    attacker = bus.transport()
    attacker.declare_alive(keys.alive("nohide", "operator"))
    proxy.start()
    vehicle.start()
    operator.start()
    try:
        assert _wait(vehicle.peers_present)
        assert not vehicle.paced()
        operator.close()  # its own token goes; the attacker's stays
        t0 = time.monotonic()
        assert _wait(lambda: not vehicle.peer_watch.alive("operator"))
        took = time.monotonic() - t0
        assert vehicle.paced()  # released: the vehicle no longer waits for it
        assert _wait(lambda: any(e[1] == "peer_lost" and e[2].startswith("operator")
                                 for e in vehicle.events))  # at its next heartbeat
        print(f"operator lost {took:.2f} s after its death (timeout 0.3 s)")
    finally:
        vehicle.close()
        proxy.close()


# --- freshness and ownership on one inbox --------------------------------------------------------
class _Frames:
    """The proxy's side, by hand: frames and clocks sealed with the run's proxy key around
    messages sealed with its end-to-end key."""

    def __init__(self, run_id: str = "r"):
        self.auth = Auth.for_tests(run_id)
        self.e2e, self.proxy = self.auth.sealer("e2e/up"), self.auth.sealer("proxy/up")
        self.seq = 0

    def frame(self, msg, copy: int = 0, horizon_us: int = -1, seq: int | None = None) -> bytes:
        body = encode(msg)
        if seq is None:
            seq, self.seq = self.seq, self.seq + 1
        return self.proxy.seal(encode(Delivery(
            sender="netem", seq=seq, t_send_us=0, t_deliver_us=msg.t_send_us + 1000,
            delay_us=1000, copy=copy, payload=body, payload_tag=self.e2e.mac(body),
            horizon_us=horizon_us)))

    def clock(self, origin, **kw) -> bytes:
        body = encode(origin)
        fields = dict(next_send_us=origin.next_send_us, horizon_us=origin.next_send_us,
                      final=getattr(origin, "final", False)) | kw
        seq, self.seq = self.seq, self.seq + 1
        return self.proxy.seal(encode(Clock(sender="netem", seq=seq, t_send_us=0, payload=body,
                                            payload_tag=self.e2e.mac(body), **fields)))


def _inbox(policy: Policy | None = None, by_time_stamp: bool = True, now_us: int = 0) -> Inbox:
    import threading

    policy = policy or Policy()
    return Inbox(keys.UP, RunLog(None), lambda: now_us, threading.Condition(threading.RLock()),
                 (SteerCommand,), Auth.for_tests("r", "vehicle", policy=policy),
                 by_time_stamp=by_time_stamp)


def test_sequence_numbers_once_duplicates_apart_and_out_of_window_rejected():
    f, ib = _Frames(), _inbox(Policy(replay_window=16))
    for seq in (3, 1, 2):  # reordered: fine
        ib.on_sample("k", f.frame(steer(seq, 1000 * seq)))
    ib.on_sample("k", f.frame(steer(2, 2000), copy=1))  # the proxy duplicated it
    assert [d.msg.seq for d in ib.take(10**6)] == [1, 2, 3]
    assert ib.duplicates == 1 and ib.rejected == 0
    sample = f.frame(steer(4, 4000))
    ib.on_sample("k", sample)
    ib.on_sample("k", sample)  # the same frame again: a replay
    ib.on_sample("k", f.frame(steer(40, 40_000)))
    assert [d.msg.seq for d in ib.take(10**6)] == [4, 40]
    ib.on_sample("k", f.frame(steer(5, 5000)))  # now older than the 16-wide window
    assert ib.take(10**6) == []
    assert ib.rejections() == {"replay": 1, "window": 1, "duplicate": 1}


@pytest.mark.parametrize("by_time_stamp", [True, False], ids=["virtual", "wall"])
def test_send_times_within_the_allowed_skew_and_age(by_time_stamp):
    policy = Policy(max_future_us=2_000_000, max_age_us=30_000_000)
    f, ib = _Frames(), _inbox(policy, by_time_stamp, now_us=50_000_000)
    ok = (50_000_000 + 2_000_000, 50_000_000 - 30_000_000)
    bad = (2**62 - 10**6, 50_000_000 + 2_000_001, 50_000_000 - 30_000_001)
    for i, t in enumerate(ok + bad):
        ib.on_sample("k", f.frame(steer(i, t)))
    assert len(ib.pending) == 2
    assert ib.rejections() == {"future": 2, "old": 1}


def test_promises_and_ends_count_only_as_the_owner_says():
    f, ib = _Frames(), _inbox()
    real = Clock(sender="operator", seq=0, t_send_us=0, next_send_us=33_333, horizon_us=-1,
                 final=False)
    ib.on_sample("k", f.clock(real, horizon_us=93_333))
    assert ib.horizon_us == 93_333 and not ib.final
    ib.on_sample("k", f.clock(real, final=True))  # a proxy claiming an end nobody sent
    ib.on_sample("k", f.clock(replace_seq(real, 1), next_send_us=10**9))  # or a promise
    ib.on_sample("k", f.clock(replace_seq(real, 2), horizon_us=0))  # below the promise
    ib.on_sample("k", f.frame(steer(3, 40_000), horizon_us=10**9))  # promise not carried
    lone = Clock(sender="netem", seq=f.seq, t_send_us=0, next_send_us=10**9,
                 horizon_us=10**9, final=True)  # no origin message at all
    f.seq += 1
    ib.on_sample("k", f.proxy.seal(encode(lone)))
    ib.on_sample("k", f.clock(real))  # the same origin clock again: a replay
    assert ib.horizon_us == 93_333 and not ib.final
    assert ib.rejections() == {"owner": 5, "replay": 1}
    end = Clock(sender="operator", seq=9, t_send_us=0, next_send_us=2**62, horizon_us=-1,
                final=True)
    ib.on_sample("k", f.clock(end))
    assert ib.final


def replace_seq(m, seq):
    import msgspec

    return msgspec.structs.replace(m, seq=seq)


def test_a_state_on_the_uplink_is_not_accepted_even_with_good_tags():
    f, ib = _Frames(), _inbox()
    st = VehicleState(**{n: getattr(_STATE, n) for n in _STATE.__struct_fields__})
    ib.on_sample("k", f.frame(st))
    assert ib.rejected == 1 and not ib.pending


def test_tags_fail_for_another_run_stream_or_key():
    ring = Keyring.from_secret(b"s" * 32)
    body = encode(steer(0, 0))
    sealed = ring.sealer("e2e/up", "r1").seal(body)
    assert ring.sealer("e2e/up", "r1").open(sealed) == body
    for other in (ring.sealer("e2e/up", "r2"), ring.sealer("e2e/down", "r1"),
                  Keyring.from_secret(b"t" * 32).sealer("e2e/up", "r1")):
        with pytest.raises(AuthError, match="tag"):
            other.open(sealed)
    for cut in (0, 1, 16, 17):
        with pytest.raises(AuthError):
            ring.sealer("e2e/up", "r1").open(sealed[:cut])


def test_the_proxy_holds_no_end_to_end_key():
    ring = Keyring.generate()
    proxy = ring.for_role("netem")
    assert not any(label.startswith("e2e/") for label in proxy.keys)
    with pytest.raises(ValueError, match="e2e/up"):
        proxy.sealer("e2e/up", "r")
    with pytest.raises(ValueError, match="lack"):
        proxy.for_role("vehicle")


def test_key_files_are_private_and_never_in_the_run_folder(tmp_path, monkeypatch):
    path = tmp_path / "k.json"
    ring = Keyring.generate()
    ring.save(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert Keyring.load(path) == ring
    with pytest.raises(FileExistsError):
        ring.save(path)
    path.chmod(0o640)
    with pytest.raises(ValueError, match="chmod 600"):
        Keyring.load(path)
    path.chmod(0o600)
    cfg = load_config(None, SHORT + [f"auth.key_file={str(path)!r}"], mode="lad",
                      delay="none", transport="inprocess", out_dir=str(tmp_path / "runs"))
    summary = runner.run(cfg)
    assert summary["completed"]
    secret_hex = [k.hex() for k in ring.keys.values()]
    for f in Path(summary["run_dir"]).iterdir():
        data = f.read_bytes()
        assert not any(h.encode() in data or bytes.fromhex(h) in data for h in secret_hex), f


_STATE = VehicleState(
    sender="vehicle", seq=0, t_send_us=0, est_x_m=0.0, est_y_m=0.0, est_yaw_rad=0.0,
    est_speed_mps=0.0, est_beta_rad=0.0, est_yaw_rate_radps=0.0, est_fy_front_n=0.0,
    est_fy_rear_n=0.0, est_steer_rad=0.0, oracle_x_m=0.0, oracle_y_m=0.0, oracle_yaw_rad=0.0,
    oracle_speed_mps=0.0, echo_seq=-1, echo_t_send_us=0, echo_hold_us=0, safe_stop=False)



# --- over real Zenoh on loopback --------------------------------------------------------------
@pytest.mark.slow
def test_attacks_over_zenoh_are_rejected_and_change_nothing(clean, tmp_path):
    """Three processes over Zenoh on 127.0.0.1 and an attacker's own client session on the
    proxy's endpoint: spoofed tokens from the start, then forged steers and finals (to the
    proxy and straight onto rx keys) every 20 ms until the lap ends. All rejected as
    ``tag``; the lap is the unattacked in-process one, byte for byte."""
    import threading

    from tools.viz_process import connectable, open_viewer_transport

    cfg = load_config(None, SHORT + ["run_id=zattack"], mode="lad", delay="paper",
                      transport="zenoh", out_dir=str(tmp_path))
    cfg, run_dir = runner.prepare_run(cfg)
    ep = connectable(cfg.zenoh.proxy.listen[0])
    stop, sent = threading.Event(), [0]
    fake = Auth(OTHER, cfg.run_id)

    def attack():
        t = open_viewer_transport(cfg, (ep,), "client", 30.0)
        try:
            for node in ("operator", "vehicle"):
                t.declare_alive(keys.alive(cfg.run_id, node))
            seq = 10**6
            while not stop.wait(0.02):
                body = encode(steer(seq, 2**62))
                fin = encode(Clock(sender="vehicle", seq=seq, t_send_us=0,
                                   next_send_us=2**62, horizon_us=-1, final=True))
                frame = encode(Delivery(sender="netem", seq=seq, t_send_us=0, t_deliver_us=0,
                                        delay_us=0, copy=0, payload=body,
                                        payload_tag=fake.sealer("e2e/up").mac(body)))
                t.publish(keys.stream(cfg.run_id, keys.UP, keys.TX, "steer"),
                          fake.sealer("hop/up").seal(fake.sealer("e2e/up").seal(body)))
                t.publish(keys.stream(cfg.run_id, keys.DOWN, keys.TX, "clock"),
                          fake.sealer("hop/down").seal(fake.sealer("e2e/down").seal(fin)))
                t.publish(keys.stream(cfg.run_id, keys.UP, keys.RX, "steer"),
                          fake.sealer("proxy/up").seal(frame))
                sent[0] += 3
                seq += 1
        finally:
            t.close()

    th = threading.Thread(target=attack, daemon=True)
    th.start()
    t0 = time.perf_counter()
    try:
        runner.run_processes(cfg, run_dir)
    finally:
        stop.set()
        th.join(timeout=10)
    summary = runner.summarize(cfg, run_dir, time.perf_counter() - t0)
    reasons = summary["rejections"]["by_reason"]
    print(f"attacker published {sent[0]}; rejected {reasons}")
    assert set(reasons) == {"tag"} and 30 < reasons["tag"] <= sent[0]
    assert summary["completed"] and summary["safe_stops"] == 0
    assert (run_dir / "vehicle_traj.csv").read_bytes() == clean[1]


@pytest.mark.parametrize(("override", "match"), [
    ("auth.replay_window=8", "replay_window must be 16..65536"),
    ("auth.max_future_s=0", "max_future_s must be positive"),
    ("auth.max_age_s=-1.0", "max_age_s must be positive"),
    ("auth.heartbeat_timeout_s=0.3", "at least twice"),
    ("auth.key=1", r"unknown setting\(s\) in \[auth\]: key"),
])
def test_auth_settings_are_validated(override, match):
    with pytest.raises(ValueError, match=match):
        load_config(None, [override])


def test_auth_settings_reach_every_node():
    cfg = load_config(None, ["auth.replay_window=64", "auth.max_future_s=0.5"])
    auth = runner.node_auth(cfg, Keyring.generate(), "vehicle")
    assert auth.policy.replay_window == 64 and auth.policy.max_future_us == 500_000


def test_the_proxy_counts_a_node_alive_only_from_its_heartbeats():
    """What ``srpt netem`` ends on (the vehicle gone): its token and its hop-tagged
    heartbeats, so a token anyone may declare does not keep the proxy running."""
    from common.clock import VirtualClock
    from netem.models import LinkConfig
    from netem.proxy import ProxyNode

    proxy = ProxyNode(InMemoryBus().transport(), "pb", VirtualClock(), LinkConfig(),
                      LinkConfig(), 1, auth=Auth.for_tests("pb", "netem"))
    hb = encode(Heartbeat(sender="vehicle", seq=0, t_send_us=0))
    for auth in (Auth(OTHER, "pb"), Auth.for_tests("pb")):
        proxy.on_sample(keys.DOWN, "k", auth.sealer("hop/down").seal(
            auth.sealer("e2e/down").seal(hb)))
        assert proxy.beats.fresh("vehicle") == (auth.keyring is not OTHER)
    assert proxy.stats()["downlink"]["rejected_by_reason"] == {"tag": 1}


def test_a_keyrings_repr_shows_no_key():
    ring = Keyring.generate()
    assert all(k.hex() not in repr(ring) and repr(k) not in repr(ring)
               for k in ring.keys.values())


def test_a_heartbeat_older_than_the_timeout_keeps_no_peer_alive():
    """Wall clock on a shared timeline: a relayed heartbeat (or the proxy's own) older than
    the heartbeat timeout is rejected, so a recorded or held-back beat keeps no dead peer
    alive; a fresh one counts. (The security review's case: a day-old relayed beat.)"""
    import threading

    from common.runtime import Beats

    now = 50_000_000
    day = 86_400_000_000
    op, px = Auth.for_tests("r", "operator"), Auth.for_tests("r", "netem")

    def relayed(t_us: int, seq: int) -> bytes:
        hb = encode(Heartbeat(sender="operator", seq=seq, t_send_us=t_us))
        return px.sealer("proxy/up").seal(encode(Heartbeat(
            sender="netem", seq=seq, t_send_us=now, payload=hb,
            payload_tag=op.sealer("e2e/up").mac(hb))))

    beats = Beats(5.0, relays=("netem",))
    ib = Inbox(keys.UP, RunLog(None), lambda: now, threading.Condition(threading.RLock()),
               (SteerCommand,), Auth.for_tests("r", "vehicle"), by_time_stamp=False,
               beats=beats, time_bounds=True)
    ib.on_sample("k", relayed(now - day, 0))
    ib.on_sample("k", relayed(now - 6_000_000, 1))  # past the 5 s timeout
    assert not beats.fresh("operator") and ib.reject_reasons == {"old": 2}
    ib.on_sample("k", relayed(now - 100_000, 2))
    assert beats.fresh("operator") and ib.rejected == 2
