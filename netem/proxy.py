"""The delay proxy node: reads ``tx`` keys, delays, drops or duplicates, writes ``rx`` keys.

Per direction it owns a seeded :class:`~netem.models.LinkModel` (its own random stream,
spawned from the run seed) and processes that direction's messages in arrival order,
which is the sender's order; the two directions never share state, so the result does not
depend on how their callbacks interleave.

* Virtual clock: a message sent at ``t_send_us`` is forwarded at once inside a
  :class:`~common.messages.Delivery` frame with ``t_deliver_us = t_send_us + delay``; a
  sender's promise is forwarded with ``horizon_us = next_send_us + min_delay_us`` (the
  conservative-synchronisation lookahead, :class:`common.sync.LinkHorizon`): a
  :class:`~common.messages.Clock`'s as a clock, one a data message carries in the frame
  of its last copy, or as a clock when no copy is forwarded.
* Wall clock: the frame is published when its delay has elapsed after arrival, by a
  scheduler thread.

Authentication (:mod:`common.auth`): the proxy holds the ``hop`` keys, by which it checks
what the vehicle and the operator send it (and takes their hop tag off), and the ``proxy``
keys, with which it seals what it forwards; it has none of the end-to-end keys, so it can
delay, drop or duplicate messages but not make one. A forwarded message keeps its
sender's end-to-end tag (``payload_tag``); every clock carries the sender's message that
made its promise. It relays the nodes' heartbeats and sends its own.

It mirrors the vehicle's and the operator's liveliness tokens (``alive/relay/<node>``) so
that each side sees the other even when they have no direct link, answers statistics
queries on ``srpt/<run>/netem/stats`` (JSON), and ends when both directions have ended.
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from pathlib import Path

import numpy as np

from common import jsonio, keys
from common.auth import TAG_BYTES, Auth, AuthError, ReplayWindow
from common.clock import RunClock, WallClock
from common.messages import Clock, DecodeError, Delivery, Heartbeat, decode, encode
from common.runtime import Beats, Endpoint, first_seq_now
from common.sync import LinkHorizon
from common.transport import Handle, Transport
from netem.models import LinkConfig, LinkModel

RELAYED = ("vehicle", "operator")


class _Direction:
    def __init__(self, name: str, direction: str, cfg: LinkConfig, rng: np.random.Generator,
                 auth: Auth):
        self.name = name
        self.hop = auth.sealer(f"hop/{direction}")
        self.seal = auth.sealer(f"proxy/{direction}").seal
        self.window_size = auth.policy.replay_window
        self.windows: dict[tuple[str, str], ReplayWindow] = {}  # per (sender, stream kind)
        self.reasons: dict[str, int] = {}
        self.heartbeat_seq = first_seq_now()
        self.heartbeat_key = ""
        self.model = LinkModel(cfg, rng)
        self.min_delay_us = int(np.floor(self.model.min_delay_s * 1e6))
        self.link = LinkHorizon(self.min_delay_us)
        self.lock = threading.Lock()
        self.seq = 0
        self.final = False
        self.rejected = 0
        self.clocks = 0
        self.promises_alone = 0  # promises carried by a message no copy of was forwarded


class ProxyNode(Endpoint):
    """The netem proxy between the vehicle and the operator.

    On a conservative clock (virtual) the timeline is the senders' stamps and the proxy's
    own clock only stamps its log (real time since its start); on the wall clock it is
    the run's clock (``run_proxy`` flushes a batched log every 0.1 s)."""

    name = "netem"

    def __init__(self, transport: Transport, run_id: str, clock: RunClock,
                 downlink: LinkConfig, uplink: LinkConfig, seed: int,
                 log_path: Path | None = None, *, auth: Auth):
        super().__init__(transport, run_id, clock, log_path, auth)
        stamps = WallClock() if clock.conservative else clock
        stamps.start()
        self.now_us = stamps.now_us
        """Real time from the run's wall origin (wall clock) or the proxy's start, µs."""
        self._by_stamp = clock.conservative
        rng_down, rng_up = (np.random.default_rng(s)
                            for s in np.random.SeedSequence(seed).spawn(2))
        self.dirs = {keys.DOWN: _Direction("downlink", keys.DOWN, downlink, rng_down, auth),
                     keys.UP: _Direction("uplink", keys.UP, uplink, rng_up, auth)}
        for direction, d in self.dirs.items():
            d.heartbeat_key = keys.stream(run_id, direction, keys.RX, Heartbeat.TYPE)
            if not self._by_stamp:  # wall clock: a restarted proxy's frames number on
                d.seq = first_seq_now()
        self._beat_lock = threading.Lock()
        self.beats = Beats(auth.policy.heartbeat_timeout_s)
        """The nodes' heartbeats the proxy relayed (hop tag checked), by sender."""
        self.done = threading.Event()
        self._relays: dict[str, Handle] = {}
        self._relay_lock = threading.Lock()
        self._heap: list[tuple[int, int, str, bytes, bytes]] = []
        self._heap_cv = threading.Condition()
        self._heap_n = 0
        self._scheduler: threading.Thread | None = None
        self.lateness_us: list[int] = []  # wall mode: actual − intended publish time
        self._rx_keys: dict[tuple[str, str], str] = {}  # (direction, type) → rx key

    def _rx_key(self, direction: str, mtype: str) -> str:
        key = self._rx_keys.get((direction, mtype))
        if key is None:
            key = self._rx_keys[direction, mtype] = keys.stream(self.run_id, direction,
                                                                keys.RX, mtype)
        return key

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        for d in self.dirs:
            key = keys.stream(self.run_id, d, keys.TX)
            self._handles.append(self.transport.subscribe(
                key, lambda k, p, d=d: self.on_sample(d, k, p)))
        self._handles.append(self.transport.serve(keys.netem_stats(self.run_id),
                                                  lambda: jsonio.dumps(self.stats()).encode()))
        self._handles.append(self.transport.watch_alive(keys.alive(self.run_id), self._relay))
        if not self._by_stamp:
            self._scheduler = threading.Thread(target=self._run_scheduler, daemon=True,
                                               name="netem-scheduler")
            self._scheduler.start()
        self._handles.append(self.transport.declare_alive(keys.alive(self.run_id, self.name)))
        self.heartbeat()
        threading.Thread(target=self._beat_loop, daemon=True, name="netem-heartbeat").start()

    def heartbeat(self, relayed: tuple[str, bytes, bytes] | None = None) -> None:
        """The proxy's own heartbeat on both ``rx`` directions, or (``relayed``: the
        direction, a node's heartbeat and its end-to-end tag) that node's, relayed."""
        with self._beat_lock:
            for direction, d in self.dirs.items():
                body, tag = b"", b""
                if relayed is not None:
                    if relayed[0] != direction:
                        continue
                    body, tag = relayed[1], relayed[2]
                frame = encode(Heartbeat(sender=self.name, seq=d.heartbeat_seq,
                                         t_send_us=self.now_us(), payload=body,
                                         payload_tag=tag))
                d.heartbeat_seq += 1
                self.transport.publish(d.heartbeat_key, d.seal(frame))

    def _beat_loop(self) -> None:
        while not self.done.wait(self.auth.policy.heartbeat_period_s):
            try:
                self.heartbeat()
            except Exception:  # noqa: BLE001 (the transport closed under us)
                return

    def close(self) -> None:
        self.done.set()
        with self._heap_cv:
            self._heap_cv.notify_all()
        if self._scheduler is not None:
            self._scheduler.join(timeout=2.0)
        with self._relay_lock:
            for h in self._relays.values():
                h.close()
            self._relays.clear()
        super().close()

    def _relay(self, key: str, alive: bool) -> None:
        node = keys.alive_node(key)
        if node not in RELAYED or key != keys.alive(self.run_id, node):
            return
        with self._relay_lock:
            if alive and node not in self._relays:
                self._relays[node] = self.transport.declare_alive(
                    keys.alive(self.run_id, node, relay=True))
            elif not alive and node in self._relays:
                self._relays.pop(node).close()

    # -- forwarding ------------------------------------------------------------------------
    def _reject(self, d: _Direction, t_recv: int, exc: Exception, payload: bytes) -> None:
        short = exc.reason if isinstance(exc, AuthError) else str(exc).split(":")[0][:60]
        with d.lock:
            d.rejected += 1
            d.reasons[short] = d.reasons.get(short, 0) + 1
        self.log.write(t_recv, "rej", str(exc)[:200], payload[:256])

    def on_sample(self, direction: str, key: str, payload: bytes) -> None:
        """Transport callback for one ``tx`` sample (never raises)."""
        d = self.dirs[direction]
        t_recv = self.now_us()
        try:
            sealed = d.hop.open(payload)  # body || end-to-end tag, as it goes on
            body, tag = sealed[:-TAG_BYTES], sealed[-TAG_BYTES:]
            msg = decode(body)
            kind = "heartbeat" if type(msg) is Heartbeat else "stream"
            w = d.windows.get((msg.sender, kind))
            if w is None:
                w = d.windows[msg.sender, kind] = ReplayWindow(d.window_size)
            with d.lock:
                seen = w.check(msg.seq)
            if seen is not None:
                raise AuthError(seen, f"{msg.TYPE} seq {msg.seq} of {msg.sender}")
            if kind == "heartbeat":
                if msg.payload:
                    raise DecodeError("heartbeat: a node's heartbeat has no payload")
                self.beats.beat(msg.sender, e2e=True)  # its hop tag: the node itself
                self.heartbeat((direction, body, tag))
                return
        except (DecodeError, AuthError) as exc:
            self._reject(d, t_recv, exc, payload)
            return
        self.log.write(t_recv, "rx", key, body)
        with d.lock:
            if isinstance(msg, Clock):
                d.clocks += 1
                self._forward_promise(direction, d, t_recv, msg.next_send_us, msg.final,
                                      body, tag)
                if msg.final:
                    d.final = True
                    if all(x.final for x in self.dirs.values()):
                        self.done.set()
                return
            # Virtual: the sender's time stamp is the timeline; wall: the proxy's arrival.
            by_stamp = self._by_stamp
            t_base = msg.t_send_us if by_stamp else t_recv
            delays = d.model.transmit(t_base / 1e6, len(payload))
            rx_key = self._rx_key(direction, msg.TYPE)
            horizon = d.link.carried(msg)  # of a promise carried (virtual clock), or -1
            carried = False  # the promise went out in a frame
            for copy, delay_s in enumerate(delays):
                delay_us = max(int(round(delay_s * 1e6)), d.min_delay_us)
                last = copy == len(delays) - 1  # the promise goes with the last copy
                try:  # a valid message may still not fit a frame (time near the limit, size)
                    frame = encode(Delivery(sender=self.name, seq=d.seq, t_send_us=t_recv,
                                            t_deliver_us=t_base + delay_us, delay_us=delay_us,
                                            copy=copy, payload=body, payload_tag=tag,
                                            horizon_us=horizon if last else -1))
                except DecodeError as exc:
                    d.rejected += 1
                    d.reasons["cannot forward"] = d.reasons.get("cannot forward", 0) + 1
                    self.log.write(t_recv, "rej", f"cannot forward: {exc}"[:200], payload[:256])
                    break
                d.seq += 1
                due = None if by_stamp else t_recv + delay_us
                self._publish(d, rx_key, frame, due)
                carried = last and horizon >= 0
            if horizon >= 0 and not carried:  # lost, dropped or not forwardable: send it on
                d.promises_alone += 1
                self._forward_promise(direction, d, t_recv, msg.next_send_us, False, body, tag)

    def _forward_promise(self, direction: str, d: _Direction, t_recv: int,
                         next_send_us: int, final: bool, origin: bytes,
                         origin_tag: bytes) -> None:
        """A clock with the horizon of a promise, carrying the origin's message that made
        it (the caller holds ``d.lock``)."""
        out = d.link.clock(self.name, d.seq, t_recv, next_send_us, final, origin, origin_tag)
        d.seq += 1
        try:
            frame = encode(out)
        except DecodeError as exc:  # only a maximal data message's promise does not fit
            d.rejected += 1
            d.reasons["cannot forward"] = d.reasons.get("cannot forward", 0) + 1
            self.log.write(t_recv, "rej", f"cannot forward: {exc}"[:200], origin[:256])
            return
        self._publish(d, self._rx_key(direction, "clock"), frame, None)

    def _publish(self, d: _Direction, key: str, data: bytes, due_us: int | None) -> None:
        """Log ``data`` (a frame or clock), seal it with this direction's proxy key and
        publish it now or (wall clock) when due."""
        sealed = d.seal(data)
        if due_us is None:
            self.log.write(self.now_us(), "tx", key, data)
            self.transport.publish(key, sealed)
            return
        with self._heap_cv:
            heapq.heappush(self._heap, (due_us, self._heap_n, key, data, sealed))
            self._heap_n += 1
            self._heap_cv.notify()

    def _run_scheduler(self) -> None:
        """Wall clock: publish each frame when it is due (sleeps on the earliest)."""
        while True:
            with self._heap_cv:
                while not self._heap and not self.done.is_set():
                    self._heap_cv.wait(0.1)
                if not self._heap:
                    return
                due = self._heap[0][0]
                wait = (due - self.now_us()) / 1e6
                if wait > 0:
                    self._heap_cv.wait(min(wait, 0.1))
                    continue
                due, _, key, data, sealed = heapq.heappop(self._heap)
            now = self.now_us()
            self.lateness_us.append(now - due)
            self.log.write(now, "tx", key, data)
            self.transport.publish(key, sealed)

    # -- statistics ------------------------------------------------------------------------
    def stats(self) -> dict:
        """Per-direction counts and delay quantiles; strict JSON (NaN → null)."""
        return _json_safe(self._stats())

    def _stats(self) -> dict:
        out = {}
        for d in self.dirs.values():
            with d.lock:
                s = d.model.stats()
                s.update(rejected=d.rejected, rejected_by_reason=dict(d.reasons),
                         clocks=d.clocks, promises_alone=d.promises_alone,
                         min_delay_s=d.model.min_delay_s)
            out[d.name] = s
        if self.lateness_us:
            late = np.array(self.lateness_us) / 1e3
            out["scheduler_lateness_ms"] = {"n": int(late.size), "min": float(late.min()),
                                            "p50": float(np.percentile(late, 50)),
                                            "p99": float(np.percentile(late, 99)),
                                            "max": float(late.max())}
        return out


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run_proxy(proxy: ProxyNode, stop: threading.Event | None = None,
              timeout_s: float | None = None) -> dict:
    """Start the proxy and block until both directions end (or ``stop``/timeout)."""
    proxy.start()
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    while not proxy.done.is_set():
        if stop is not None and stop.is_set():
            break
        if t_end is not None and time.monotonic() > t_end:
            break
        proxy.done.wait(0.1)
        proxy.log.flush()  # records of a quiet spell reach the file, so a kill loses none
    if not proxy.clock.conservative:  # let frames still in flight go out
        end = time.monotonic() + 2.0
        while proxy._heap and time.monotonic() < end:
            time.sleep(0.01)
    return proxy.stats()
