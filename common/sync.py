"""Conservative synchronisation (virtual clock): promises, horizons, readiness.

A node may run its tick at t only when every delivery due before t is known. Each sender
promises, after each tick, to send nothing before ``next_send_us`` (its *promise*); the
proxy turns a promise into the receiver's *horizon* by adding the link's minimum delay;
a receiver is *ready* for t when the horizon of each of its inboxes is ≥ t, and then
takes every delivery with ``t_deliver_us < t`` (strictly: a delivery due at t waits for
the next tick, which makes a zero-delay link deadlock-free)::

    sender (tick t)              proxy (link min delay d)           receiver
    ---------------              ------------------------           --------
    data msg, promise P ------> Delivery(t_deliver = t + delay) --> pending
                                 last copy: horizon = P + d ------> horizon
    no data, P moved on:
    Clock(P) ----------------> Clock(horizon = P + d) ------------> horizon
    data msg, no copy goes ---> Clock(horizon = P + d)  (lone) ---> horizon
    end: Clock(NEVER, final) -> Clock(NEVER, final) --------------> final
    (every clock the proxy sends carries the origin's message that made its promise,
    with the origin's end-to-end tag: promises and ends count only from the owner)
                                                 ready(t') <=> horizon >= t' or final
                                                               or a depended peer lost

A data message carries its step's promise (one message instead of a message and a clock);
a step without data sends a clock only when the promise moved on. Because what a node
sees depends only on time stamps, any interleaving of the nodes — one process, or three
over Zenoh — gives the same run. A peer that disappears (after having been seen) no longer
holds its receivers back (:func:`released`).

The wall clock uses none of this: deliveries are taken as they arrive.
"""

from __future__ import annotations

from collections.abc import Iterable

import msgspec

from common.messages import Clock, Delivery, Message

NEVER = 2**62
"""A time beyond every run, µs."""


class Promise:
    """A sender's side of one stream: what it last promised, and the messages saying it."""

    __slots__ = ("promised_us",)

    def __init__(self) -> None:
        self.promised_us = -NEVER

    def carried_by(self, msg: Message, promise_us: int) -> Message:
        """``msg`` carrying the step's promise in its ``next_send_us``."""
        self.promised_us = promise_us
        return msgspec.structs.replace(msg, next_send_us=promise_us)

    def moved_on(self, promise_us: int) -> bool:
        """A step without data: whether a clock must say the promise (it says more)."""
        return promise_us != self.promised_us

    def clock(self, sender: str, seq: int, t_us: int, promise_us: int,
              final: bool = False) -> Clock:
        """A clock message with the promise (``final``: the stream ends, NEVER)."""
        self.promised_us = promise_us
        return Clock(sender=sender, seq=seq, t_send_us=t_us, next_send_us=promise_us,
                     horizon_us=-1, final=final)


class Horizon:
    """A receiver's side of one stream: how far every delivery is known."""

    __slots__ = ("horizon_us", "final")

    def __init__(self) -> None:
        self.horizon_us = -NEVER
        self.final = False

    def on_clock(self, frame: Clock) -> None:
        if frame.horizon_us > self.horizon_us:
            self.horizon_us = frame.horizon_us
        self.final = self.final or frame.final

    def on_delivery(self, frame: Delivery) -> None:
        if frame.horizon_us > self.horizon_us:  # the promise the message carried
            self.horizon_us = frame.horizon_us

    def reached(self, t_us: int) -> bool:
        return self.final or self.horizon_us >= t_us


def due(pending: list, t_us: int) -> tuple[list, list]:
    """(deliveries due before ``t_us``, the later ones): strictly before, see the module."""
    now, later = [], []
    for d in pending:
        (now if d.t_deliver_us < t_us else later).append(d)
    return now, later


def released(peer_watch, depends_on: Iterable[str]) -> bool:
    """A peer the stream depends on has gone after having been seen: stop waiting."""
    return peer_watch is not None and any(
        p in peer_watch.seen and not peer_watch.alive(p) for p in depends_on)


def ready(inboxes: Iterable, t_us: int, peer_watch) -> bool:
    """A tick at ``t_us`` may run: on each inbox (``.horizon``, ``.depends_on``) every
    delivery before it is known, or a peer the inbox depends on is lost."""
    for ib in inboxes:
        if not (ib.horizon.reached(t_us) or released(peer_watch, ib.depends_on)):
            return False
    return True


class LinkHorizon:
    """The proxy's side of one direction: promises become horizons (+ the link's minimum
    delay). A data message's promise goes in the frame of its last copy; when no copy is
    forwarded (lost, dropped, not forwardable) the proxy sends it alone in a clock."""

    __slots__ = ("min_delay_us",)

    def __init__(self, min_delay_us: int):
        self.min_delay_us = min_delay_us

    def horizon(self, next_send_us: int) -> int:
        """The receiver's horizon for a sender's promise."""
        return NEVER if next_send_us >= NEVER else min(next_send_us + self.min_delay_us,
                                                       NEVER)

    def carried(self, msg: Message) -> int:
        """Horizon of the promise a data message carries, -1 if none."""
        promise = getattr(msg, "next_send_us", -1)
        return self.horizon(promise) if promise >= 0 else -1

    def clock(self, sender: str, seq: int, t_us: int, next_send_us: int,
              final: bool, origin: bytes = b"", origin_tag: bytes = b"") -> Clock:
        """A clock forwarding a promise (a sender's clock, or a lone carried promise);
        ``origin``, ``origin_tag``: the sender's message that made it, with its end-to-end
        tag, by which the receiver checks that the promise is the sender's."""
        return Clock(sender=sender, seq=seq, t_send_us=t_us, next_send_us=next_send_us,
                     horizon_us=self.horizon(next_send_us), final=final, payload=origin,
                     payload_tag=origin_tag)
