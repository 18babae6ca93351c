"""Node runtime: streams, inboxes, the node base and the run loops.

A *node* (vehicle, operator) is a schedule of ticks; at each tick it receives the
deliveries due and may send messages. The delay proxy is not a ticking node: it reacts
to each message (``netem/proxy.py``).

Time is integer microseconds. A node is given its clock (:mod:`common.clock`): on the
virtual clock (conservative) a tick at t runs once every delivery due before t is known
and takes those deliveries by time stamp — the protocol of promises, horizons and
readiness is :mod:`common.sync`; on the wall clock a tick runs at its real time and takes
what has arrived. The runtime knows no node names: a node lists its :attr:`Node.peers`,
and each inbox the peers it depends on.

A node whose peer disappears (liveliness) stops waiting for it and paces itself at real
time until the peer is back, so a vehicle keeps running (and stops safely) when its
operator dies.

Every message is authenticated (:mod:`common.auth`): an :class:`Outbox` seals what it
sends for the receiving end and for the proxy; an :class:`Inbox` applies only what the
proxy sealed around a message its sender sealed, each once and within the time bounds,
and takes promises and ends only from the stream's owner; a peer is alive while its token
is there and its authenticated heartbeats arrive (:class:`Beats`, :class:`PeerWatch`).
"""

from __future__ import annotations

import threading
import time
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import msgspec

from common import keys
from common.auth import Auth, AuthError, ReplayWindow
from common.clock import RunClock
from common.messages import (
    Clock,
    DecodeError,
    Delivery,
    Event,
    Heartbeat,
    Message,
    Telemetry,
    decode,
    encode,
)
from common.sync import NEVER, Horizon, Promise, due, ready, released
from common.transport import Handle, Transport

__all__ = ["NEVER", "Beats", "Delivered", "Endpoint", "Inbox", "Node", "Outbox", "PeerWatch",
           "RunLog", "read_log", "run_node", "run_virtual_inprocess"]


@dataclass(order=True)
class Delivered:
    """A message delivered to a node (sorted by delivery time, then copy, then seq)."""

    t_deliver_us: int
    copy: int
    seq: int
    msg: Message = field(compare=False)
    delay_us: int = field(compare=False)
    t_arrive_us: int = field(compare=False, default=0)
    """When the node took it (its own clock)."""


class RunLog:
    """Append-only msgpack log of what a node sent and received.

    Each record is ``[t_us, direction, key, payload_bytes]`` (direction "tx", "rx",
    "rej" for a rejected payload with the reason as key, "evt" for node events).

    Records are gathered in memory (packed when they are written) and written to the
    file, whole records at a time, at
    the first record after ``flush_interval_s`` of wall time since the last write (0: at
    every record), when 64 KiB are pending, on :meth:`flush` (the node loop calls it before
    it waits for its peers) and on :meth:`close` (also at garbage collection and interpreter
    exit). A normal end or an exception therefore loses nothing; a killed process (SIGKILL)
    loses at most the records of its last ``flush_interval_s`` of wall time; every record
    in the file is complete except perhaps a last one cut by the kill, which
    :func:`read_log` ignores.
    """

    FLUSH_INTERVAL_S = 0.1
    """Default for ``flush_interval_s``, s of wall time."""
    _MAX_PENDING = 1 << 16

    def __init__(self, path: Path | None, flush_interval_s: float = FLUSH_INTERVAL_S):
        self._f = open(path, "ab", buffering=0) if path else None  # noqa: SIM115 (kept open)
        self._lock = threading.Lock()
        self._recs: list[tuple[int, str, str, bytes]] = []
        self._pending_bytes = 0
        self._interval = flush_interval_s
        self._next_flush = time.monotonic() + flush_interval_s
        if self._f is not None:
            self._finalizer = weakref.finalize(self, _flush_file, self._f, self._recs)

    def write(self, t_us: int, direction: str, key: str, payload: bytes) -> None:
        if self._f is None:
            return
        with self._lock:
            self._recs.append((int(t_us), direction, key, payload))
            self._pending_bytes += len(payload) + len(key)
            if self._pending_bytes >= self._MAX_PENDING or time.monotonic() >= self._next_flush:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._f is not None and self._recs:
            _write_records(self._f, self._recs)
        self._pending_bytes = 0
        self._next_flush = time.monotonic() + self._interval

    def flush(self) -> None:
        """Write the pending records to the file now."""
        with self._lock:
            self._flush_locked()

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                self._flush_locked()
                self._finalizer.detach()
                self._f.close()
                self._f = None


_LOG_ENCODER = msgspec.msgpack.Encoder()


def _write_records(f, recs: list) -> None:
    """Pack ``recs`` (emptied) and write them whole to the unbuffered file ``f``."""
    buf = bytearray()
    append = _LOG_ENCODER.encode_into
    for rec in recs:  # one msgpack array per record, one after the other
        append(rec, buf, -1)
    view = memoryview(buf)
    recs.clear()
    while view:
        n = f.write(view)
        view = view[n:]
    view.release()


def _flush_file(f, recs: list) -> None:
    """Finaliser of a :class:`RunLog` that was not closed: write what is pending."""
    if not f.closed:
        if recs:
            _write_records(f, recs)
        f.close()


def read_log(path: Path) -> list[tuple[int, str, str, bytes]]:
    """Records of a :class:`RunLog` file; a truncated last record is ignored."""
    out = []
    unpacker = msgpack.Unpacker(raw=False, use_list=True)
    unpacker.feed(Path(path).read_bytes())
    try:
        for rec in unpacker:
            out.append(tuple(rec))
    except (msgpack.OutOfData, ValueError):
        pass
    return out


def first_seq_now() -> int:
    """First sequence number of a stream that follows wall time: the Unix time in µs, so
    that a restarted sender's numbers continue above its last incarnation's (which the
    receivers' replay windows remember) while it sends less than one message a µs."""
    return time.time_ns() // 1000


class Outbox:
    """One outgoing stream (e.g. the vehicle's downlink): seq numbers, promises, the log.

    A node hands its data messages to :meth:`queue`. On a conservative clock (virtual) a
    data message waits there for the end of the node's step (:meth:`end_step`) and goes
    with the step's promise in its ``next_send_us`` (:mod:`common.sync`), instead of a
    :class:`Clock` after it: one message instead of two; a second data message in one step
    sends the first as it is. On the wall clock :meth:`queue` publishes at once.
    """

    def __init__(self, transport: Transport, run_id: str, direction: str, sender: str,
                 log: RunLog, auth: Auth, hold_for_promise: bool = False, first_seq: int = 0):
        self.hold_for_promise = hold_for_promise
        self._e2e = auth.sealer(f"e2e/{direction}")
        self._hop = auth.sealer(f"hop/{direction}")
        self._heartbeat_key = keys.stream(run_id, direction, keys.TX, Heartbeat.TYPE)
        self._heartbeat_seq = first_seq_now()
        self._held: Message | None = None
        self.transport = transport
        self.run_id = run_id
        self.direction = direction
        self.sender = sender
        self.log = log
        self.promise = Promise()
        self._seq = first_seq
        self.sent = 0
        self.clocks = 0
        self._keys: dict[str, str] = {}  # per message type: its key on this stream

    def next_seq(self) -> int:
        s = self._seq
        self._seq += 1
        return s

    def queue(self, msg: Message) -> None:
        """A data message of this step: held for the step's promise (conservative clock)
        or published now (wall clock)."""
        if self.hold_for_promise:
            if self._held is not None:
                self.publish(self._held)
            self._held = msg
        else:
            self.publish(msg)

    def end_step(self, t_us: int, promise_us: int) -> None:
        """Conservative clock, after each step: the held message with the promise, or a
        clock if the promise says more than the last one."""
        held = self._held
        if held is not None:
            self._held = None
            self.publish(self.promise.carried_by(held, promise_us))
        elif self.promise.moved_on(promise_us):  # a null message only when it says more
            self.clock(t_us, promise_us)

    def flush(self) -> None:
        """Publish a held message as it is (no promise)."""
        held, self._held = self._held, None
        if held is not None:
            self.publish(held)

    def seal(self, body: bytes) -> bytes:
        """``body || end-to-end tag || hop tag`` (:mod:`common.auth`)."""
        e2e, hop = self._e2e, self._hop
        return hop.seal(e2e.seal(body))

    def publish(self, msg: Message) -> None:
        """Encode, log, seal and publish ``msg`` now (the log holds the body)."""
        mtype = msg.TYPE
        key = self._keys.get(mtype)
        if key is None:
            key = self._keys[mtype] = keys.stream(self.run_id, self.direction, keys.TX, mtype)
        data = encode(msg)
        self.log.write(msg.t_send_us, "tx", key, data)
        self.transport.publish(key, self._hop.seal(self._e2e.seal(data)))
        if mtype == "clock":
            self.clocks += 1
        else:
            self.sent += 1

    def clock(self, t_us: int, next_send_us: int, final: bool = False) -> None:
        """Publish a clock with a promise (``final``: the stream ends)."""
        self.publish(self.promise.clock(self.sender, self.next_seq(), t_us, next_send_us,
                                        final))

    def heartbeat(self, t_us: int) -> None:
        """Publish a heartbeat (its own sequence, not logged: it follows wall time)."""
        seq = self._heartbeat_seq
        self._heartbeat_seq += 1
        body = encode(Heartbeat(sender=self.sender, seq=seq, t_send_us=t_us))
        self.transport.publish(self._heartbeat_key, self.seal(body))


class Inbox:
    """Deliveries arriving from the proxy on one direction, and its horizon.

    ``depends_on``: the peers whose loss releases a wait on this inbox (the sending node
    and the proxy between), given by the node; ``by_time_stamp``: a conservative clock,
    whose ticks take only the deliveries due before them.

    Every sample must be sealed by the proxy (``proxy/<direction>`` key) and carry an
    original message with its sender's end-to-end tag (``e2e/<direction>``), fresh by
    ``auth.policy`` (``time_bounds``: the send times too, on a timeline the nodes share):
    each proxy frame once (its ``seq`` in a replay window), each origin
    message's ``seq`` once per sender (checked when taken, in delivery order, so that the
    first-delivered copy of a duplicated message is the one applied and the others are
    counted in :attr:`duplicates`), its ``t_send_us`` within the time bounds. A clock's
    promise and end count only as the origin's message inside it says (ownership).
    Anything else is rejected, counted by reason and logged, never applied.
    """

    def __init__(self, direction: str, log: RunLog, now_us: Callable[[], int],
                 wake: threading.Condition, accept: tuple[type[Message], ...], auth: Auth,
                 depends_on: tuple[str, ...] = (), by_time_stamp: bool = True,
                 beats: Beats | None = None, time_bounds: bool = True):
        self.direction = direction
        self.log = log
        self.now_us = now_us
        self.wake = wake
        self.accept = accept
        self.depends_on = depends_on
        self.by_time_stamp = by_time_stamp
        self.time_bounds = time_bounds
        self._lock = wake._lock  # holding it is holding ``wake`` (one call, not two)
        self.pending: list[Delivered] = []
        self.horizon = Horizon()
        self.delivered = 0
        self.rejected = 0
        self.duplicates = 0
        self.reject_reasons: dict[str, int] = {}
        self.on_reject: Callable[[str], None] | None = None
        """Called with a reason for the first rejections (then every 100th)."""
        self.beats = beats
        self._proxy = auth.sealer(f"proxy/{direction}")
        self._e2e = auth.sealer(f"e2e/{direction}")
        self.policy = policy = auth.policy
        self._window_size = policy.replay_window
        self._frames = ReplayWindow(policy.replay_window)  # the proxy's frames and clocks
        self._origins: dict[str, ReplayWindow] = {}  # per origin sender: its messages
        self._beat_windows: dict[str, ReplayWindow] = {}  # per sender: heartbeats

    @property
    def final(self) -> bool:
        """The stream has ended (its last clock arrived)."""
        return self.horizon.final

    @property
    def horizon_us(self) -> int:
        return self.horizon.horizon_us

    def _window(self, table: dict[str, ReplayWindow], sender: str) -> ReplayWindow:
        w = table.get(sender)
        if w is None:
            w = table[sender] = ReplayWindow(self._window_size)
        return w

    def _fresh(self, msg: Message, t_us: int) -> None:
        """Time bounds of an origin message: the receiver's clock (wall) or, virtual,
        how far its inputs are known (its tick or its horizon, the later); none without a
        shared timeline (a wall clock whose origin is each node's own start)."""
        if not self.time_bounds:
            return
        now = t_us
        if self.by_time_stamp and self.horizon.horizon_us > now:
            now = self.horizon.horizon_us
        self.policy.check_time(msg.t_send_us, now)

    def on_sample(self, key: str, payload: bytes) -> None:
        """Transport callback: open, decode, verify, queue (never raises)."""
        t = self.now_us()
        try:
            body = self._proxy.open(payload)
            frame = decode(body)
            cls = type(frame)
            if cls is Heartbeat:
                self._on_heartbeat(frame)
                return
            seen = self._frames.check(frame.seq)
            if seen is not None:
                raise AuthError(seen, f"{frame.TYPE} frame seq {frame.seq} of {frame.sender}")
            if cls is Clock:
                self._on_clock(t, key, body, frame)
                return
            if cls is not Delivery:
                raise DecodeError(f"expected a delivery frame on {key}, got {frame.TYPE}")
            self._e2e.check(frame.payload, frame.payload_tag)
            msg = decode(frame.payload)
            if not isinstance(msg, self.accept):
                raise DecodeError(f"{msg.TYPE} not accepted on the {self.direction}link")
            self._fresh(msg, t)
            if frame.horizon_us >= 0 and not 0 <= msg.next_send_us <= frame.horizon_us:
                raise AuthError("owner", f"frame horizon {frame.horizon_us} for a promise "
                                f"{msg.next_send_us} of {msg.sender}")
        except (DecodeError, AuthError) as exc:
            self._reject(t, exc, payload)
            return
        self.log.write(t, "rx", key, body)
        with self._lock:
            self.pending.append(Delivered(frame.t_deliver_us, frame.copy, msg.seq, msg,
                                          frame.delay_us, t))
            self.delivered += 1
            self.horizon.on_delivery(frame)
            self.wake.notify_all()

    def _on_clock(self, t: int, key: str, body: bytes, frame: Clock) -> None:
        """The proxy's clock: its promise and end count only as the origin's message says."""
        if not frame.payload:
            raise AuthError("owner", f"clock of {frame.sender} without the origin's message")
        self._e2e.check(frame.payload, frame.payload_tag)
        origin = decode(frame.payload)
        is_clock = isinstance(origin, Clock)
        if not is_clock and not isinstance(origin, self.accept):
            raise DecodeError(f"{origin.TYPE} not accepted on the {self.direction}link")
        final = is_clock and origin.final  # a message carrying a promise is never final
        if frame.next_send_us != origin.next_send_us or frame.final != final or (
                frame.horizon_us < origin.next_send_us):
            raise AuthError("owner", f"clock of {frame.sender} does not say what "
                            f"{origin.sender}'s message says")
        if not final:
            self._fresh(origin, t)
        if is_clock:  # (a lone promise's message is windowed if a copy of it is taken)
            seen = self._window(self._origins, origin.sender).check(origin.seq)
            if seen is not None:
                raise AuthError(seen, f"clock seq {origin.seq} of {origin.sender}")
        self.log.write(t, "rx", key, body)
        with self.wake:
            self.horizon.on_clock(frame)
            self.wake.notify_all()

    def _on_heartbeat(self, frame: Heartbeat) -> None:
        """A heartbeat of the proxy (empty payload) or one it relays (the sender's, with
        its end-to-end tag): each sender's in order, once, and (wall clock on a shared
        timeline) younger than the heartbeat timeout."""
        beat_bounds = self.time_bounds and not self.by_time_stamp  # beats run on wall time
        if beat_bounds:
            self.policy.check_beat_time(frame.t_send_us, self.now_us())
        seen = self._window(self._beat_windows, "/" + frame.sender).check(frame.seq)
        if seen is not None:
            raise AuthError(seen, f"heartbeat seq {frame.seq} of {frame.sender}")
        if not frame.payload:
            if self.beats is not None:
                self.beats.beat(frame.sender, e2e=False)
            return
        self._e2e.check(frame.payload, frame.payload_tag)
        hb = decode(frame.payload)
        if type(hb) is not Heartbeat or hb.payload:
            raise DecodeError(f"a relayed heartbeat must be a bare heartbeat, got {hb.TYPE}")
        if beat_bounds:  # (the proxy, trusted with timing only, may not hold it back)
            self.policy.check_beat_time(hb.t_send_us, self.now_us())
        seen = self._window(self._beat_windows, hb.sender).check(hb.seq)
        if seen is not None:
            raise AuthError(seen, f"heartbeat seq {hb.seq} of {hb.sender}")
        if self.beats is not None:
            self.beats.beat(frame.sender, e2e=False)
            self.beats.beat(hb.sender, e2e=True)

    def _reject(self, t_us: int, exc: Exception, payload: bytes) -> None:
        reason = str(exc)
        self.log.write(t_us, "rej", reason[:200], payload[:256])
        short = exc.reason if isinstance(exc, AuthError) else reason.split(":")[0][:60]
        with self.wake:
            self.rejected += 1
            n = self.rejected
            self.reject_reasons[short] = self.reject_reasons.get(short, 0) + 1
        if self.on_reject is not None and (n <= 10 or n % 100 == 0):  # no event flood
            self.on_reject(f"rejected #{n} on the {self.direction}link: {reason}")

    def take(self, t_us: int) -> list[Delivered]:
        """Deliveries for a tick at ``t_us``, sorted (the caller holds ``wake``): those due
        before it (by time stamp), or all that have arrived; each origin message once."""
        pending = self.pending
        if not pending:
            return []
        if self.by_time_stamp:
            now, self.pending = due(pending, t_us)
        else:
            now, self.pending = pending, []
        now.sort()
        out = []
        origins = self._origins
        for d in now:
            msg = d.msg
            w = origins.get(msg.sender) or self._window(origins, msg.sender)
            seen = w.check(msg.seq)
            if seen is None:
                out.append(d)
            elif seen == "replay":  # a second frame of it, which only the proxy can make
                self.duplicates += 1
            else:
                self._reject(d.t_arrive_us, AuthError(seen, f"{msg.TYPE} seq {msg.seq} of "
                                                      f"{msg.sender}"), encode(msg))
        return out

    def rejections(self) -> dict[str, int]:
        """Rejections by reason, and ``duplicate``: copies the proxy made, not applied."""
        out = dict(self.reject_reasons)
        if self.duplicates:
            out["duplicate"] = self.duplicates
        return out


class Beats:
    """When each peer's last authenticated heartbeat arrived (wall time).

    ``relays``: the peers that relay (the proxy), whose heartbeats carry the proxy's tag;
    every other peer's must carry its end-to-end tag. A beat of the wrong kind is ignored.
    """

    def __init__(self, timeout_s: float, relays: tuple[str, ...] = ()):
        self.timeout_s = timeout_s
        self.relays = relays
        self.last: dict[str, float] = {}
        self.on_beat: Callable[[str], None] | None = None

    def beat(self, name: str, e2e: bool) -> None:
        if (name in self.relays) == e2e:
            return
        first = name not in self.last or not self.fresh(name)
        self.last[name] = time.monotonic()
        if first and self.on_beat is not None:
            self.on_beat(name)

    def fresh(self, name: str) -> bool:
        t = self.last.get(name)
        return t is not None and time.monotonic() - t <= self.timeout_s


class PeerWatch:
    """Which peers are alive: a peer is alive while its liveliness token (or the proxy's
    relay of it) is there *and* its authenticated heartbeats keep arriving (:class:`Beats`),
    so that a spoofed token neither makes a peer appear nor hides its death."""

    def __init__(self, transport: Transport, run_id: str, wake: threading.Condition,
                 on_change: Callable[[str, bool], None] | None = None,
                 beats: Beats | None = None):
        self._keys: dict[str, str] = {}  # liveliness key → its node
        self._with_token: frozenset[str] = frozenset()  # the nodes with a token now
        self.wake = wake
        self.seen: set[str] = set()
        self.on_change = on_change
        self.beats = beats
        self._state: dict[str, bool] = {}
        if beats is not None:
            beats.on_beat = lambda name: self.refresh()
        self._handle = transport.watch_alive(keys.alive(run_id), self._cb)

    def _cb(self, key: str, alive: bool) -> None:
        with self.wake:
            if alive:
                self._keys[key] = keys.alive_node(key)
            else:
                self._keys.pop(key, None)
            self._with_token = frozenset(self._keys.values())
        self.refresh()

    def refresh(self) -> None:
        """Re-evaluate every known peer (after a token, a first beat, or periodically:
        heartbeats that stop are noticed here); report changes."""
        changes = []
        with self.wake:
            names = self._with_token | set(self._state)
            if self.beats is not None:
                names |= set(self.beats.last)
            for node in names:
                now = self.alive(node)
                if now:
                    self.seen.add(node)
                if self._state.get(node, False) != now:
                    self._state[node] = now
                    changes.append((node, now))
            if changes:
                self.wake.notify_all()
        if self.on_change is not None:
            for node, now in changes:
                self.on_change(node, now)

    def alive(self, node: str) -> bool:
        if self.beats is not None and not self.beats.fresh(node):
            return False
        return node in self._with_token

    def close(self) -> None:
        self._handle.close()


class Endpoint:
    """What every node of a run has, the proxy included: a name, the transport, the run's
    clock, a message log, and the transport handles closed at the end."""

    name: str = "node"

    def __init__(self, transport: Transport, run_id: str, clock: RunClock,
                 log_path: Path | None, auth: Auth):
        if not isinstance(clock, RunClock):
            raise TypeError(f"clock must be a RunClock (common.clock), not {clock!r}")
        if not isinstance(auth, Auth) or auth.run_id != run_id:
            raise TypeError(f"auth must be the run's common.auth.Auth, not {auth!r}")
        self.auth = auth
        self.transport = transport
        self.run_id = run_id
        self.clock = clock
        self.log = RunLog(log_path, clock.log_flush_interval_s)
        self._handles: list[Handle] = []
        self.now_us = clock.now_us  # called per message and tick: the clock's own method

    def now_us(self) -> int:
        """The node's time on its clock, µs."""
        return self.clock.now_us()

    def clock_stats(self) -> dict:
        """The clock's tick lateness: ``{"overruns": n, "worst_late_ms": x}``."""
        return self.clock.stats()

    def close(self) -> None:
        for h in self._handles:
            h.close()
        self._handles.clear()
        self.log.close()


class Node(Endpoint, ABC):
    """A ticking node. Subclasses define the schedule and what a tick does."""

    peers: tuple[str, ...] = ()
    """Nodes that must be alive before the first tick, and whose loss is handled."""
    relays: tuple[str, ...] = ()
    """Those of :attr:`peers` that relay (the proxy): their heartbeats carry the proxy's
    tag; the others' carry their end-to-end tag."""

    def __init__(self, transport: Transport, run_id: str, clock: RunClock,
                 log_path: Path | None, auth: Auth):
        super().__init__(transport, run_id, clock, log_path, auth)
        self.beats = Beats(auth.policy.heartbeat_timeout_s, self.relays)
        self._beating = threading.Event()
        self._beat_thread: threading.Thread | None = None
        self._lock = threading.RLock()
        self.wake = threading.Condition(self._lock)
        self.inboxes: dict[str, Inbox] = {}
        self.outboxes: dict[str, Outbox] = {}
        self.t_us = 0
        self.events: list[tuple[int, str, str]] = []
        self.peer_watch: PeerWatch | None = None
        self._event_seq = 0
        self._telemetry_seq = 0
        self._telemetry_keys: dict[str, str] = {}
        self._loop_start_ns: int | None = None
        self._loop_end_ns: int | None = None
        self.wait_s = 0.0  # virtual clock: wall time spent waiting for the inputs
        self.waits = 0

    @property
    def loop_wall_time_s(self) -> float:
        """Wall time from the first tick until now (or until :meth:`finish`), s."""
        if self._loop_start_ns is None:
            return 0.0
        end = self._loop_end_ns or time.perf_counter_ns()
        return (end - self._loop_start_ns) / 1e9

    # -- wiring ----------------------------------------------------------------------------
    def add_inbox(self, direction: str, accept: tuple[type[Message], ...],
                  depends_on: tuple[str, ...] | None = None) -> Inbox:
        """Subscribe to ``direction``'s deliveries. ``depends_on``: the peers whose loss
        releases a wait on it (default: all of :attr:`peers`)."""
        clock = self.clock  # a wall clock of origin 0 starts at this node's own start:
        shared = clock.conservative or getattr(clock, "origin_unix_us", 0) != 0  # no bounds
        inbox = Inbox(direction, self.log, self.now_us, self.wake, accept, self.auth,
                      self.peers if depends_on is None else depends_on,
                      by_time_stamp=clock.conservative, beats=self.beats, time_bounds=shared)
        inbox.on_reject = lambda reason: self.event("rejected", reason)
        self.inboxes[direction] = inbox
        key = keys.stream(self.run_id, direction, keys.RX)
        self._handles.append(self.transport.subscribe(key, inbox.on_sample))
        return inbox

    def add_outbox(self, direction: str) -> Outbox:
        conservative = self.clock.conservative  # virtual: deterministic numbers from 0
        box = Outbox(self.transport, self.run_id, direction, self.name, self.log, self.auth,
                     hold_for_promise=conservative,
                     first_seq=0 if conservative else first_seq_now())
        self.outboxes[direction] = box
        return box

    def start(self) -> None:
        """Declare liveliness (after the subscriptions), watch the peers and beat."""
        self.peer_watch = PeerWatch(self.transport, self.run_id, self.wake, self._peer_change,
                                    self.beats)
        self._handles.append(self.transport.declare_alive(keys.alive(self.run_id, self.name)))
        self._heartbeat()
        self._beat_thread = threading.Thread(target=self._beat_loop, daemon=True,
                                             name=f"{self.name}-heartbeat")
        self._beat_thread.start()

    def _heartbeat(self) -> None:
        t = self.now_us()
        for box in list(self.outboxes.values()):
            box.heartbeat(t)

    def _beat_loop(self) -> None:
        """Heartbeats every ``heartbeat_period_s`` of wall time; notices peers whose
        heartbeats stopped."""
        period = self.auth.policy.heartbeat_period_s
        while not self._beating.wait(period):
            try:
                self._heartbeat()
                if self.peer_watch is not None:
                    self.peer_watch.refresh()
            except Exception:  # noqa: BLE001 (a transport closing under us: stop beating)
                return

    def close(self) -> None:
        self._beating.set()
        if self._beat_thread is not None:
            self._beat_thread.join(timeout=2.0)
        if self.peer_watch:
            self.peer_watch.close()
        super().close()

    # -- time ------------------------------------------------------------------------------
    def catch_up(self, t_us: int) -> None:  # noqa: B027 (optional hook, no-op by default)
        """Wall clock, joining a running timeline at ``t_us``: skip the past ticks.

        The vehicle never skips (its ticks are physics); the operator does.
        """

    # -- events ----------------------------------------------------------------------------
    def event(self, kind: str, text: str) -> None:
        """Record an event in the log and publish it on the event key (side channel)."""
        t = self.now_us()
        self.events.append((t, kind, text))
        msg = Event(sender=self.name, seq=self._event_seq, t_send_us=t, kind=kind,
                    text=text[:512])
        self._event_seq += 1
        data = encode(msg)
        self.log.write(t, "evt", kind, data)
        self.transport.publish(keys.event(self.run_id, self.name), data)

    def _telemetry_key(self, channel: str) -> str:
        key = self._telemetry_keys.get(channel)
        if key is None:
            key = self._telemetry_keys[channel] = keys.telemetry(self.run_id, self.name,
                                                                 channel)
        return key

    def wants_telemetry(self, channel: str) -> bool:
        """Whether a telemetry sample on ``channel`` may reach anyone now (always over
        Zenoh; in one process only when a subscriber such as the Rerun bridge is there),
        so that a caller can skip gathering its values."""
        return self.transport.has_subscribers(self._telemetry_key(channel))

    def telemetry(self, t_us: int, channel: str,
                  values: dict[str, float] | Callable[[], dict[str, float]]) -> None:
        """Publish named scalars on the telemetry side channel (not logged, never waited
        for; ``tools/viz.py`` lists the channels it draws).

        ``values`` may be a function returning them: it is called only when someone
        listens (:meth:`wants_telemetry`). The sequence number counts every call."""
        seq = self._telemetry_seq
        self._telemetry_seq += 1
        key = self._telemetry_key(channel)
        if not self.transport.has_subscribers(key):
            return
        if callable(values):
            values = values()
        msg = Telemetry(sender=self.name, seq=seq, t_send_us=t_us,
                        channel=channel, values={k: float(v) for k, v in values.items()})
        self.transport.publish(key, encode(msg))

    def _peer_change(self, node: str, alive: bool) -> None:
        if node in self.peers:
            self.event("peer_back" if alive else "peer_lost", f"{node} "
                       + ("is alive" if alive else "disappeared"))

    # -- the schedule ----------------------------------------------------------------------
    @abstractmethod
    def next_tick_us(self) -> int | None:
        """Time of the next tick, or None when the node has finished."""

    @abstractmethod
    def tick(self, t_us: int, delivered: dict[str, list[Delivered]]) -> None:
        """Run one tick at ``t_us`` with the deliveries due, per inbox direction."""

    def next_send_us(self, direction: str) -> int:
        """Earliest time the node may send next on ``direction`` (default: next tick)."""
        nxt = self.next_tick_us()
        return NEVER if nxt is None else nxt

    def announce(self) -> None:
        """Conservative clock: the first promises, sent once the peers are present."""
        if self.clock.conservative:
            for direction, box in self.outboxes.items():
                box.clock(self.t_us, self.next_send_us(direction))

    def finish(self) -> None:
        """Called once after the last tick (send final clocks, write results)."""
        self._loop_end_ns = time.perf_counter_ns()
        t = self.now_us()
        for box in self.outboxes.values():
            box.flush()
            box.clock(t, NEVER, final=True)

    # -- readiness -------------------------------------------------------------------------
    def ready(self, t_us: int) -> bool:
        """Conservative clock: every delivery due before ``t_us`` is known on each inbox,
        or a peer it depends on is lost (caller holds wake)."""
        return ready(self.inboxes.values(), t_us, self.peer_watch)

    def peers_present(self) -> bool:
        pw = self.peer_watch
        return pw is not None and all(pw.alive(p) for p in self.peers)

    def paced(self) -> bool:
        """A peer went away: pace at real time so that it can come back."""
        return released(self.peer_watch, self.peers)

    # -- one step --------------------------------------------------------------------------
    def step(self, t_us: int) -> None:
        """Take the due deliveries and run the tick at ``t_us``; on a conservative clock
        the outboxes then send the step's promises."""
        if self._loop_start_ns is None:
            self._loop_start_ns = time.perf_counter_ns()
        delivered = {}
        with self._lock:  # = holding self.wake
            for direction, inbox in self.inboxes.items():
                delivered[direction] = inbox.take(t_us)
        self.t_us = t_us
        clock = self.clock
        clock.advance(t_us)
        self.tick(t_us, delivered)
        if clock.conservative:
            for direction, box in self.outboxes.items():
                box.end_step(t_us, self.next_send_us(direction))


def run_node(node: Node, timeout_s: float = 20.0, stop: threading.Event | None = None) -> None:
    """Run one node to its end in this thread (its own process, or a thread in wall mode).

    Waits up to ``timeout_s`` for the peers to appear, then ticks: on the wall clock at
    each tick's real time (:meth:`~common.clock.RunClock.wait_until`), on a conservative
    clock as soon as the inputs allow (:meth:`Node.ready`).
    """
    node.start()
    deadline = time.monotonic() + timeout_s
    with node.wake:
        while not node.peers_present():
            if stop is not None and stop.is_set():
                return
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [p for p in node.peers if not node.peer_watch.alive(p)]
                raise TimeoutError(f"{node.name}: peers {missing} did not appear in "
                                   f"{timeout_s:g} s")
            node.wake.wait(min(left, 0.1))
    clock = node.clock
    clock.start()
    if not clock.conservative:
        node.catch_up(node.now_us())
    node.announce()
    anchor: tuple[int, int] | None = None  # (wall µs, sim µs) where real-time pacing began
    while stop is None or not stop.is_set():
        t = node.next_tick_us()
        if t is None:
            break
        if clock.conservative:
            with node.wake:
                if not node.ready(t):
                    node.log.flush()  # a kill while waiting loses no record
                    w0 = time.perf_counter()
                    while not node.ready(t):
                        if stop is not None and stop.is_set():
                            return
                        node.wake.wait(0.05)
                    node.wait_s += time.perf_counter() - w0
                    node.waits += 1
            if node.paced():
                now = time.monotonic_ns() // 1000
                anchor = anchor or (now, t)
                delay = (anchor[0] + (t - anchor[1]) - now) / 1e6
                if delay > 0:
                    time.sleep(delay)
            else:
                anchor = None
        clock.wait_until(t)
        node.step(t)
    node.finish()


def run_virtual_inprocess(nodes: list[Node], stop: threading.Event | None = None) -> None:
    """Run nodes sharing one in-memory bus to their ends, cooperatively, in this thread.

    Deterministic: the in-memory transport delivers synchronously, and a node ticks only
    when :meth:`Node.ready`; the node order of the round-robin does not matter. ``stop``
    set: return before the next step, the nodes not finished.
    """
    for n in nodes:
        n.start()
    for n in nodes:
        if not n.peers_present():
            raise RuntimeError(f"{n.name}: peers missing in process: {n.peers}")
    for n in nodes:
        n.announce()
    active = list(nodes)
    while active:
        if stop is not None and stop.is_set():
            return
        progressed = False
        for n in list(active):
            t = n.next_tick_us()
            if t is None:
                n.finish()
                active.remove(n)
                progressed = True
                continue
            while t is not None and n.ready(t):
                if stop is not None and stop.is_set():  # a node may run far ahead alone
                    return
                n.step(t)
                progressed = True
                t = n.next_tick_us()
        if not progressed:
            raise RuntimeError("virtual-time deadlock: no node can advance "
                               + ", ".join(f"{n.name}@{n.next_tick_us()}" for n in active))
