"""Node runtime: streams, inboxes, the two clocks and conservative synchronisation.

A *node* (vehicle, operator) is a schedule of ticks; at each tick it receives the
deliveries due and may send messages. The delay proxy is not a ticking node: it reacts
to each message (``netem/proxy.py``).

Time is integer microseconds. Two clocks (DESIGN.md principle 4):

* **virtual** — simulated time, as fast as the CPU allows, deterministic. A node may run
  its tick at t only when every delivery due before t is known: each sender promises
  after each tick to send nothing before ``next_send_us`` — in the ``next_send_us`` of
  the last data message it sent in that tick, or else in a
  :class:`~common.messages.Clock` message when the promise has moved on; the proxy
  forwards the promise as ``horizon_us = next_send_us + the link's minimum delay`` (in
  the frame of the message's last copy, or in a clock if no copy arrives); a receiver at
  tick t needs ``horizon ≥ t`` on every input and
  then processes every delivery with ``t_deliver_us < t`` (strictly: a delivery due at
  t is processed at the next tick, which is what makes a zero-delay link deadlock-free).
  Because what a node sees depends only on time stamps, any interleaving of the nodes —
  one process with the in-memory transport, or three over Zenoh — gives the same run.
* **wall** — real time since the run's start; deliveries are processed when they arrive.

A node whose peer disappears (liveliness) stops waiting for it and paces itself at real
time until the peer is back, so a vehicle keeps running (and stops safely) when its
operator dies.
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
from common.messages import (
    Clock,
    DecodeError,
    Delivery,
    Event,
    Message,
    Telemetry,
    decode,
    encode,
)
from common.transport import Handle, Transport

NEVER = 2**62
"""A time beyond every run, µs."""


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

    Records are gathered in memory and written to the file, whole records at a time, at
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
        self._buf = bytearray()
        self._interval = flush_interval_s
        self._next_flush = time.monotonic() + flush_interval_s
        self._pack = msgpack.Packer(use_bin_type=True).pack  # used under the lock only
        if self._f is not None:
            self._finalizer = weakref.finalize(self, _flush_file, self._f, self._buf)

    def write(self, t_us: int, direction: str, key: str, payload: bytes) -> None:
        if self._f is None:
            return
        with self._lock:
            buf = self._buf
            buf += self._pack([int(t_us), direction, key, payload])
            if len(buf) >= self._MAX_PENDING or time.monotonic() >= self._next_flush:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._f is not None and self._buf:
            _write_all(self._f, self._buf)
            self._buf.clear()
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


def _write_all(f, data: bytearray) -> None:
    view = memoryview(data)
    while view:
        n = f.write(view)
        view = view[n:]
    view.release()


def _flush_file(f, buf: bytearray) -> None:
    """Finaliser of a :class:`RunLog` that was not closed: write what is pending."""
    if not f.closed:
        if buf:
            _write_all(f, buf)
            buf.clear()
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


class Outbox:
    """One outgoing stream (e.g. the vehicle's downlink): seq numbers, clocks, the log.

    With ``carry_promise`` (the virtual clock) a data message is held until the end of the
    node's step (:meth:`end_step`) and sent with the step's promise in its
    ``next_send_us``, instead of a :class:`Clock` after it: one message instead of two. A
    second data message in one step sends the first as it is.
    """

    def __init__(self, transport: Transport, run_id: str, direction: str, sender: str,
                 log: RunLog, carry_promise: bool = False):
        self.carry_promise = carry_promise
        self._held: Message | None = None
        self.transport = transport
        self.run_id = run_id
        self.direction = direction
        self.sender = sender
        self.log = log
        self._seq = 0
        self.sent = 0
        self.clocks = 0
        self.promised_us = -NEVER
        self._keys: dict[str, str] = {}  # per message type: its key on this stream

    def next_seq(self) -> int:
        s = self._seq
        self._seq += 1
        return s

    def send(self, msg: Message) -> None:
        """Send ``msg`` (a data message is held to the end of the step, see the class)."""
        if self.carry_promise and not isinstance(msg, Clock) and hasattr(msg, "next_send_us"):
            if self._held is not None:
                self._publish(self._held)
            self._held = msg
            return
        self._publish(msg)

    def end_step(self, t_us: int, promise_us: int) -> None:
        """Virtual clock, after each tick: the held message with the promise, or a clock
        if the promise says more than the last one."""
        held, self._held = self._held, None
        if held is not None:
            self.promised_us = promise_us
            self._publish(msgspec.structs.replace(held, next_send_us=promise_us))
        elif promise_us != self.promised_us:  # a null message only when it says more
            self.clock(t_us, promise_us)

    def flush(self) -> None:
        """Send a held message as it is (no promise)."""
        held, self._held = self._held, None
        if held is not None:
            self._publish(held)

    def _publish(self, msg: Message) -> None:
        key = self._keys.get(msg.TYPE)
        if key is None:
            key = self._keys[msg.TYPE] = keys.stream(self.run_id, self.direction, keys.TX,
                                                     msg.TYPE)
        data = encode(msg)
        self.log.write(msg.t_send_us, "tx", key, data)
        self.transport.publish(key, data)
        if isinstance(msg, Clock):
            self.clocks += 1
        else:
            self.sent += 1

    def clock(self, t_us: int, next_send_us: int, final: bool = False) -> None:
        self.promised_us = next_send_us
        self._publish(Clock(sender=self.sender, seq=self.next_seq(), t_send_us=t_us,
                            next_send_us=next_send_us, horizon_us=-1, final=final))


class Inbox:
    """Deliveries arriving from the proxy on one direction, and its horizon."""

    def __init__(self, direction: str, log: RunLog, now_us: Callable[[], int],
                 wake: threading.Condition, accept: tuple[type[Message], ...]):
        self.direction = direction
        self.log = log
        self.now_us = now_us
        self.wake = wake
        self.accept = accept
        self.pending: list[Delivered] = []
        self.horizon_us = -NEVER
        self.final = False
        self.delivered = 0
        self.rejected = 0
        self.reject_reasons: dict[str, int] = {}
        self.on_reject: Callable[[str], None] | None = None
        """Called with a reason for the first rejections (then every 100th)."""

    def on_sample(self, key: str, payload: bytes) -> None:
        """Transport callback: decode, validate, queue (never raises)."""
        t = self.now_us()
        try:
            frame = decode(payload)
            if isinstance(frame, Clock):
                self.log.write(t, "rx", key, payload)
                with self.wake:
                    self.horizon_us = max(self.horizon_us, frame.horizon_us)
                    self.final = self.final or frame.final
                    self.wake.notify_all()
                return
            if not isinstance(frame, Delivery):
                raise DecodeError(f"expected a delivery frame on {key}, got {frame.TYPE}")
            msg = decode(frame.payload)
            if not isinstance(msg, self.accept):
                raise DecodeError(f"{msg.TYPE} not accepted on the {self.direction}link")
        except DecodeError as exc:
            self._reject(t, str(exc), payload)
            return
        self.log.write(t, "rx", key, payload)
        with self.wake:
            self.pending.append(Delivered(frame.t_deliver_us, frame.copy, msg.seq, msg,
                                          frame.delay_us, t))
            self.delivered += 1
            if frame.horizon_us > self.horizon_us:  # the promise the message carried
                self.horizon_us = frame.horizon_us
            self.wake.notify_all()

    def _reject(self, t_us: int, reason: str, payload: bytes) -> None:
        self.log.write(t_us, "rej", reason[:200], payload[:256])
        with self.wake:
            self.rejected += 1
            n = self.rejected
            short = reason.split(":")[0][:60]
            self.reject_reasons[short] = self.reject_reasons.get(short, 0) + 1
        if self.on_reject is not None and (n <= 10 or n % 100 == 0):  # no event flood
            self.on_reject(f"rejected #{n} on the {self.direction}link: {reason}")

    def take(self, t_us: int | None) -> list[Delivered]:
        """Deliveries due before ``t_us`` (all if None), sorted; the caller holds ``wake``."""
        pending = self.pending
        if not pending:
            return []
        if t_us is None:
            due, self.pending = pending, []
        else:
            due, later = [], []
            for d in pending:
                (due if d.t_deliver_us < t_us else later).append(d)
            self.pending = later
        due.sort()
        return due


class PeerWatch:
    """Which peers are alive, from their liveliness tokens or the proxy's relays."""

    def __init__(self, transport: Transport, run_id: str, wake: threading.Condition,
                 on_change: Callable[[str, bool], None] | None = None):
        self._keys: set[str] = set()
        self.wake = wake
        self.seen: set[str] = set()
        self.on_change = on_change
        self._handle = transport.watch_alive(keys.alive(run_id), self._cb)

    def _cb(self, key: str, alive: bool) -> None:
        node = keys.alive_node(key)
        with self.wake:
            was = self.alive(node)
            (self._keys.add if alive else self._keys.discard)(key)
            now = self.alive(node)
            if now:
                self.seen.add(node)
            self.wake.notify_all()
        if was != now and self.on_change is not None:
            self.on_change(node, now)

    def alive(self, node: str) -> bool:
        return any(keys.alive_node(k) == node for k in self._keys)

    def close(self) -> None:
        self._handle.close()


class Node(ABC):
    """A ticking node. Subclasses define the schedule and what a tick does."""

    name: str = "node"
    peers: tuple[str, ...] = ()
    """Nodes that must be alive before the first tick, and whose loss is handled."""

    def __init__(self, transport: Transport, run_id: str, clock: str, log_path: Path | None,
                 wall_origin_unix_us: int = 0):
        if clock not in ("virtual", "wall"):
            raise ValueError(f"clock must be virtual or wall, not {clock!r}")
        self.transport = transport
        self.run_id = run_id
        self.clock = clock
        # wall clock: every record at once (real time, few records); virtual: batched
        self.log = RunLog(log_path, 0.0 if clock == "wall" else RunLog.FLUSH_INTERVAL_S)
        self.wake = threading.Condition(threading.RLock())
        self.inboxes: dict[str, Inbox] = {}
        self.outboxes: dict[str, Outbox] = {}
        self._handles: list[Handle] = []
        self.wall_origin_unix_us = wall_origin_unix_us
        """Wall clock: Unix time (µs) of t = 0; 0 = this node's start. Nodes sharing an
        origin share one timeline, so a restarted node's stamps stay comparable."""
        self.t_us = 0
        self.events: list[tuple[int, str, str]] = []
        self.peer_watch: PeerWatch | None = None
        self._event_seq = 0
        self._telemetry_seq = 0
        self._telemetry_keys: dict[str, str] = {}
        self._loop_start_ns: int | None = None
        self.wait_s = 0.0  # virtual clock: wall time spent waiting for the inputs
        self.waits = 0

    @property
    def loop_wall_time_s(self) -> float:
        """Wall time from the first tick until now (or until :meth:`finish`), s."""
        if self._loop_start_ns is None:
            return 0.0
        end = getattr(self, "_loop_end_ns", None) or time.perf_counter_ns()
        return (end - self._loop_start_ns) / 1e9

    # -- wiring ----------------------------------------------------------------------------
    def add_inbox(self, direction: str, accept: tuple[type[Message], ...]) -> Inbox:
        inbox = Inbox(direction, self.log, self.now_us, self.wake, accept)
        inbox.on_reject = lambda reason: self.event("rejected", reason)
        self.inboxes[direction] = inbox
        key = keys.stream(self.run_id, direction, keys.RX)
        self._handles.append(self.transport.subscribe(key, inbox.on_sample))
        return inbox

    def add_outbox(self, direction: str) -> Outbox:
        box = Outbox(self.transport, self.run_id, direction, self.name, self.log,
                     carry_promise=self.clock == "virtual")
        self.outboxes[direction] = box
        return box

    def start(self) -> None:
        """Declare liveliness (after the subscriptions) and watch the peers."""
        self.peer_watch = PeerWatch(self.transport, self.run_id, self.wake, self._peer_change)
        self._handles.append(self.transport.declare_alive(keys.alive(self.run_id, self.name)))

    def close(self) -> None:
        for h in self._handles:
            h.close()
        if self.peer_watch:
            self.peer_watch.close()
        self.log.close()

    # -- time ------------------------------------------------------------------------------
    def now_us(self) -> int:
        """The node's clock: simulated time (virtual) or real time since start (wall)."""
        if self.clock == "virtual":
            return self.t_us
        return time.time_ns() // 1000 - self.wall_origin_unix_us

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
        """Virtual clock: the first promises, sent once the peers are present."""
        if self.clock == "virtual":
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
    def _inbox_ready(self, inbox: Inbox, t_us: int) -> bool:
        if inbox.final or inbox.horizon_us >= t_us:
            return True
        # A peer that has gone (after having been seen) no longer holds us back.
        src = self.source_of(inbox.direction)
        pw = self.peer_watch
        return pw is not None and src in pw.seen and not (pw.alive(src) and pw.alive("netem"))

    def source_of(self, direction: str) -> str:
        """Name of the node whose stream arrives on ``direction``."""
        return "operator" if direction == keys.UP else "vehicle"

    def ready(self, t_us: int) -> bool:
        """Virtual clock: every delivery due before ``t_us`` is known (caller holds wake)."""
        for ib in self.inboxes.values():
            if not (ib.final or ib.horizon_us >= t_us or self._inbox_ready(ib, t_us)):
                return False
        return True

    def peers_present(self) -> bool:
        pw = self.peer_watch
        return pw is not None and all(pw.alive(p) for p in self.peers)

    def paced(self) -> bool:
        """A peer went away: pace at real time so that it can come back."""
        pw = self.peer_watch
        return pw is not None and any(p in pw.seen and not pw.alive(p) for p in self.peers)

    # -- one step --------------------------------------------------------------------------
    def step(self, t_us: int) -> None:
        """Take the due deliveries and run the tick at ``t_us`` (virtual or wall)."""
        if self._loop_start_ns is None:
            self._loop_start_ns = time.perf_counter_ns()
        with self.wake:
            limit = t_us if self.clock == "virtual" else None
            delivered = {d: ib.take(limit) for d, ib in self.inboxes.items()}
        self.t_us = t_us
        self.tick(t_us, delivered)
        if self.clock == "virtual":
            for direction, box in self.outboxes.items():
                box.end_step(t_us, self.next_send_us(direction))


def run_node(node: Node, timeout_s: float = 20.0, stop: threading.Event | None = None) -> None:
    """Run one node to its end in this thread (its own process, or a thread in wall mode).

    Waits up to ``timeout_s`` for the peers to appear, then ticks: in virtual time as soon
    as the inputs allow, in wall time at the tick's real time.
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
    if node.clock == "wall":
        if node.wall_origin_unix_us == 0:
            node.wall_origin_unix_us = time.time_ns() // 1000
        node.catch_up(node.now_us())
    node.announce()
    anchor: tuple[int, int] | None = None  # (wall µs, sim µs) where real-time pacing began
    while stop is None or not stop.is_set():
        t = node.next_tick_us()
        if t is None:
            break
        if node.clock == "wall":
            delay = (t - node.now_us()) / 1e6
            if delay > 0:
                time.sleep(delay)
        else:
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
        node.step(t)
    node.finish()


def run_virtual_inprocess(nodes: list[Node]) -> None:
    """Run nodes sharing one in-memory bus to their ends, cooperatively, in this thread.

    Deterministic: the in-memory transport delivers synchronously, and a node ticks only
    when :meth:`Node.ready`; the node order of the round-robin does not matter.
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
        progressed = False
        for n in list(active):
            t = n.next_tick_us()
            if t is None:
                n.finish()
                active.remove(n)
                progressed = True
                continue
            while t is not None and n.ready(t):
                n.step(t)
                progressed = True
                t = n.next_tick_us()
        if not progressed:
            raise RuntimeError("virtual-time deadlock: no node can advance "
                               + ", ".join(f"{n.name}@{n.next_tick_us()}" for n in active))
