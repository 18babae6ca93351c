"""Benchmarks of message authentication (``srpt bench auth``, ``srpt bench fuzz``).

:func:`tag_costs` times, per message, what each hop of a run does to a representative
``state`` message: the sender's two tags, the proxy's check and its own tag, the
receiver's two checks, each alone and as the full :class:`~common.runtime.Outbox` /
:class:`~netem.proxy.ProxyNode` / :class:`~common.runtime.Inbox` paths; beside them the
candidates not chosen (HMAC-SHA256, Ed25519 with the ``cryptography`` package).

:func:`fuzz` feeds mutated samples to the proxy's and a receiver's ``on_sample`` (the
decoder behind the verifier): valid sealed samples of every kind, mutated (bit flips,
byte changes, insertions, deletions, truncation, junk), half of them sealed again with the
right key after the mutation so that the decoder and the freshness and ownership checks
behind the tag are reached too. It counts the outcomes; an exception escaping
``on_sample`` is a bug and is counted as such.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from common import keys
from common.auth import TAG_BYTES, Auth
from common.clock import VirtualClock
from common.messages import (
    Clock,
    Delivery,
    Heartbeat,
    ReferencePose,
    SteerCommand,
    VehicleState,
    encode,
)
from common.runtime import Inbox, RunLog
from common.transport import InMemoryBus
from netem.models import LinkConfig
from tools.cli_common import best_per_call_s

RUN = "bench"


def _state(seq: int, t_us: int) -> VehicleState:
    return VehicleState(
        sender="vehicle", seq=seq, t_send_us=t_us, est_x_m=152.40173, est_y_m=-3.28715,
        est_yaw_rad=1.572104, est_speed_mps=6.10834, est_beta_rad=-0.012317,
        est_yaw_rate_radps=0.301224, est_fy_front_n=1834.25, est_fy_rear_n=1290.71,
        est_steer_rad=0.043112, oracle_x_m=152.38811, oracle_y_m=-3.30102,
        oracle_yaw_rad=1.57163, oracle_speed_mps=6.11107, echo_seq=2399,
        echo_t_send_us=119_966_667, echo_hold_us=13_333, safe_stop=False,
        next_send_us=t_us + 33_333)


def _best_us(fn, n: int, repeat: int = 5) -> float:
    return best_per_call_s(fn, n, repeat) * 1e6


def _inbox(direction: str, accept, auth: Auth) -> Inbox:
    return Inbox(direction, RunLog(None), lambda: 0, threading.Condition(threading.RLock()),
                 accept, auth, by_time_stamp=True)


def tag_costs(n: int = 20000) -> dict:
    """µs per message of each step (best of 5 × ``n``)."""
    import hashlib
    import hmac

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from common.runtime import Outbox
    from netem.proxy import ProxyNode

    auth = Auth.for_tests(RUN)
    body = encode(_state(1, 1_000_000))
    e2e, hop, prox = (auth.sealer(f"{k}/down") for k in ("e2e", "hop", "proxy"))
    sealed = hop.seal(e2e.seal(body))
    out: dict = {"message_bytes": len(body)}
    out["tag_blake2b_us"] = _best_us(lambda: e2e.mac(body), n)
    out["check_blake2b_us"] = _best_us(lambda: e2e.check(body, e2e.mac(body)), n) - out[
        "tag_blake2b_us"]
    key = bytes(32)
    out["tag_hmac_sha256_us"] = _best_us(lambda: hmac.digest(key, body, "sha256"), n)
    out["tag_blake2b_hashlib_us"] = _best_us(
        lambda: hashlib.blake2b(body, key=key, digest_size=16).digest(), n)
    sk = Ed25519PrivateKey.generate()
    pk, sig = sk.public_key(), sk.sign(body)
    m = max(n // 20, 100)
    out["sign_ed25519_us"] = _best_us(lambda: sk.sign(body), m)
    out["verify_ed25519_us"] = _best_us(lambda: pk.verify(sig, body), m)
    out["sender_seal_us"] = _best_us(lambda: hop.seal(e2e.seal(body)), n)  # both tags
    out["proxy_open_us"] = _best_us(lambda: hop.open(sealed), n)
    frame = encode(Delivery(sender="netem", seq=0, t_send_us=0, t_deliver_us=1_100_000,
                            delay_us=100_000, copy=0, payload=body,
                            payload_tag=sealed[-2 * TAG_BYTES:-TAG_BYTES]))
    out["proxy_seal_us"] = _best_us(lambda: prox.seal(frame), n)
    rx, tag = prox.seal(frame), e2e.mac(body)
    out["receiver_open_us"] = _best_us(lambda: (prox.open(rx), e2e.check(body, tag)), n)
    # the whole paths, as a run takes them: Outbox.publish, ProxyNode.on_sample, Inbox
    bus = InMemoryBus()
    box = Outbox(bus.transport(), RUN, keys.DOWN, "vehicle", RunLog(None), auth)
    msg = _state(1, 1_000_000)
    out["outbox_publish_us"] = _best_us(lambda: box.publish(msg), n)  # no subscriber
    proxy = ProxyNode(bus.transport(), RUN, VirtualClock(), LinkConfig(), LinkConfig(), 1,
                      auth=Auth.for_tests(RUN, "netem"))
    seq = iter(range(10**9))
    samples = [hop.seal(e2e.seal(encode(_state(next(seq), i)))) for i in range(n)]
    it = iter(samples * 5)
    out["proxy_on_sample_us"] = _best_us(
        lambda: proxy.on_sample(keys.DOWN, "k", next(it)), n, repeat=1)
    ib = _inbox(keys.DOWN, (VehicleState,), Auth.for_tests(RUN, "operator"))
    frames = [prox.seal(encode(Delivery(
        sender="netem", seq=i, t_send_us=0, t_deliver_us=1000 * i, delay_us=0, copy=0,
        payload=b[:-2 * TAG_BYTES], payload_tag=b[-2 * TAG_BYTES:-TAG_BYTES])))
        for i, b in enumerate(samples)]
    it2 = iter(frames)
    out["inbox_on_sample_us"] = _best_us(lambda: ib.on_sample("k", next(it2)), n, repeat=1)
    assert ib.rejected == 0, ib.reject_reasons
    return out


# --- fuzzing -----------------------------------------------------------------------------------
def _corpus(auth: Auth) -> list[tuple[str, str, bytes]]:
    """(where, direction, body) of valid messages: "tx" to the proxy, "rx" to a receiver."""
    st = _state(5, 1_000_000)
    ref = ReferencePose(sender="operator", seq=5, t_send_us=1_000_000, frame="global",
                        x_m=1.0, y_m=2.0, yaw_rad=0.1, speed_mps=6.0, basis_seq=4,
                        basis_t_us=966_667, next_send_us=1_033_333)
    steer = SteerCommand(sender="operator", seq=6, t_send_us=1_000_000, steer_rad=0.01,
                         speed_mps=6.0, basis_seq=4, basis_t_us=966_667)
    clock = Clock(sender="vehicle", seq=7, t_send_us=1_000_000, next_send_us=1_033_333,
                  horizon_us=-1, final=False)
    hb = Heartbeat(sender="vehicle", seq=3, t_send_us=0)
    out = []
    for m, d in ((st, keys.DOWN), (ref, keys.UP), (steer, keys.UP), (clock, keys.DOWN),
                 (hb, keys.DOWN)):
        body = encode(m)
        tag = auth.sealer(f"e2e/{d}").mac(body)
        if isinstance(m, Heartbeat):
            frame = Heartbeat(sender="netem", seq=9, t_send_us=0, payload=body, payload_tag=tag)
        elif isinstance(m, Clock):
            frame = Clock(sender="netem", seq=9, t_send_us=0, next_send_us=m.next_send_us,
                          horizon_us=m.next_send_us + 100_000, final=False, payload=body,
                          payload_tag=tag)
        else:
            frame = Delivery(sender="netem", seq=9, t_send_us=0, t_deliver_us=1_100_000,
                             delay_us=100_000, copy=0, payload=body, payload_tag=tag,
                             horizon_us=m.next_send_us + 100_000 if m.next_send_us >= 0
                             else -1)
        out += [("tx", d, body), ("rx", d, encode(frame))]
    return out


def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 7))
        i = int(rng.integers(0, len(b))) if b else 0
        if op == 0 and b:
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and b:
            b[i] = int(rng.integers(0, 256))
        elif op == 2:
            b[i:i] = rng.bytes(int(rng.integers(1, 9)))
        elif op == 3 and b:
            del b[i:i + int(rng.integers(1, 9))]
        elif op == 4:
            b = b[:i]
        elif op == 5:
            b += rng.bytes(int(rng.integers(1, 40)))
        else:
            j = int(rng.integers(0, len(b) + 1))
            b[min(i, j):max(i, j)] = rng.bytes(int(rng.integers(0, 12)))
    return bytes(b)


def fuzz(n: int, seed: int = 0, report_every: int = 0) -> dict:
    """Feed ``n`` mutated samples to a proxy's and receivers' ``on_sample``; counts by
    outcome (``accepted``, ``rejected: <reason>``, ``exception: <type>``)."""
    from netem.proxy import ProxyNode

    rng = np.random.default_rng(seed)
    auth = Auth.for_tests(RUN)
    corpus = _corpus(auth)
    hop = {d: auth.sealer(f"hop/{d}") for d in (keys.DOWN, keys.UP)}
    e2e = {d: auth.sealer(f"e2e/{d}") for d in (keys.DOWN, keys.UP)}
    prox = {d: auth.sealer(f"proxy/{d}") for d in (keys.DOWN, keys.UP)}
    counts: Counter = Counter()
    bus = InMemoryBus()

    def fresh():
        proxy = ProxyNode(bus.transport(), RUN, VirtualClock(), LinkConfig(), LinkConfig(), 1,
                          auth=Auth.for_tests(RUN, "netem"))
        inboxes = {keys.DOWN: _inbox(keys.DOWN, (VehicleState,), Auth.for_tests(RUN, "operator")),
                   keys.UP: _inbox(keys.UP, (ReferencePose, SteerCommand),
                                   Auth.for_tests(RUN, "vehicle"))}
        return proxy, inboxes

    proxy, inboxes = fresh()
    t0 = time.perf_counter()
    for i in range(n):
        if i % 1000 == 0:  # fresh windows now and then, so valid bodies are not all replays
            proxy, inboxes = fresh()
        where, d, body = corpus[int(rng.integers(0, len(corpus)))]
        reseal = rng.random() < 0.5
        if where == "tx":
            sample = hop[d].seal(e2e[d].seal(body))
            sample = hop[d].seal(_mutate(sample[:-TAG_BYTES], rng)) if reseal else _mutate(
                sample, rng)
            before = (proxy.dirs[d].rejected, proxy.dirs[d].seq, proxy.dirs[d].heartbeat_seq)
            try:
                proxy.on_sample(d, "k", sample)
            except Exception as exc:  # noqa: BLE001 (what the fuzzer looks for)
                counts[f"exception: {type(exc).__name__}"] += 1
                continue
            dd = proxy.dirs[d]
            if dd.rejected > before[0]:
                counts["proxy rejected"] += 1
            else:
                counts["proxy forwarded"] += 1
        else:
            sample = prox[d].seal(_mutate(body, rng)) if reseal else _mutate(prox[d].seal(body),
                                                                              rng)
            ib = inboxes[d]
            before = ib.rejected, len(ib.pending), ib.horizon_us
            try:
                ib.on_sample("k", sample)
            except Exception as exc:  # noqa: BLE001
                counts[f"exception: {type(exc).__name__}"] += 1
                continue
            if ib.rejected > before[0]:
                counts["receiver rejected"] += 1
            else:
                counts["receiver accepted"] += 1
        if report_every and (i + 1) % report_every == 0:
            print(f"{i + 1} inputs, {time.perf_counter() - t0:.0f} s: {dict(counts)}",
                  flush=True)
    return {"inputs": n, "seconds": time.perf_counter() - t0, "outcomes": dict(counts),
            "exceptions": sum(v for k, v in counts.items() if k.startswith("exception"))}
