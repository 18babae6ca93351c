"""How a run ends when a node it cannot go on without disappears (issue 13, item 7).

The vehicle is the run: the operator and the proxy have nothing to do without it, so each
ends :data:`END_AFTER_LOSS_S` after it has disappeared (its liveliness, as the node's peer
watch reports it) and not come back. The grace lets frames still in flight arrive (a
vehicle that ended normally sends its final clocks before its token goes) and rides out a
token that flickers. The vehicle itself never ends for a lost peer: it stops safely and
waits, so that a restarted operator resumes the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable

END_AFTER_LOSS_S = 0.5
"""Wall seconds a node waits after the vehicle's disappearance before it ends."""


class PeerLoss:
    """Whether ``peer`` has been gone for ``grace_s`` of wall time.

    Fed by a peer watch's ``on_change(node, alive)`` (any thread); :meth:`expired` is
    polled by the node's loop. Armed only by a loss: a peer never seen never expires."""

    def __init__(self, peer: str, grace_s: float = END_AFTER_LOSS_S,
                 clock: Callable[[], float] = time.monotonic):
        self.peer = peer
        self.grace_s = grace_s
        self._clock = clock
        self._lost_at: float | None = None
        self.losses = 0

    def on_change(self, node: str, alive: bool) -> None:
        if node != self.peer:
            return
        if alive:
            self._lost_at = None
        elif self._lost_at is None:
            self._lost_at = self._clock()
            self.losses += 1

    @property
    def lost(self) -> bool:
        """The peer is gone now (perhaps still within the grace)."""
        return self._lost_at is not None

    def expired(self) -> bool:
        """The peer has been gone for at least ``grace_s``."""
        t = self._lost_at
        return t is not None and self._clock() - t >= self.grace_s
