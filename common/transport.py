"""The transport interface and its in-memory implementation (DESIGN.md principle 3).

Nodes talk through :class:`Transport` only: publish bytes on a key, subscribe to a key
expression, declare and watch liveliness, serve and send queries. The Zenoh
implementation is :class:`common.zenoh_transport.ZenohTransport` (the only module that
imports zenoh); :class:`InMemoryBus` connects any number of :class:`InMemoryTransport`
in one process. In-memory delivery is synchronous (the callback runs inside
``publish``), which makes single-process runs deterministic by construction.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable

from common.keys import matches

Callback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]


class Handle:
    """Something declared on a transport; ``close()`` undeclares it (idempotent)."""

    def __init__(self, undeclare: Callable[[], None]):
        self._undeclare = undeclare
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._undeclare()


class Transport(ABC):
    """What a node may do on the network."""

    @abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key`` (reliable, in order per key expression subscriber)."""

    def has_subscribers(self, key: str) -> bool:
        """Whether a sample published on ``key`` now may reach a subscriber (a hint to skip
        building side-channel samples nobody reads; True when the transport cannot tell)."""
        return True

    @abstractmethod
    def subscribe(self, key_expr: str, callback: Callback) -> Handle:
        """Call ``callback(key, payload)`` for every sample matching ``key_expr``.

        Callbacks of one subscription run one at a time, in arrival order.
        """

    @abstractmethod
    def declare_alive(self, key: str) -> Handle:
        """Declare a liveliness token (it disappears when closed or the process dies)."""

    @abstractmethod
    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        """``callback(key, alive)`` for tokens matching ``key_expr``, current ones included."""

    @abstractmethod
    def serve(self, key: str, handler: Callable[[], bytes]) -> Handle:
        """Answer queries on ``key`` with ``handler()``."""

    @abstractmethod
    def query(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        """Replies to a query on ``key`` (empty if nobody answers in time)."""

    @abstractmethod
    def close(self) -> None:
        """Release the transport."""


class InMemoryBus:
    """A process-local network: transports attached to one bus see each other."""

    def __init__(self):
        self._lock = threading.RLock()
        self._subs: list[tuple[str, Callback, object]] = []
        self._tokens: dict[str, int] = {}
        self._watchers: list[tuple[str, AliveCallback, object]] = []
        self._servers: dict[str, Callable[[], bytes]] = {}
        self._sub_locks: dict[int, threading.Lock] = {}
        self._routes: dict[str, tuple[tuple[Callback, object], ...]] = {}
        """Per published key: (callback, tag) of the matching subscriptions; emptied
        whenever a subscription comes or goes."""

    def _targets(self, key: str) -> tuple[tuple[Callback, object], ...]:
        targets = self._routes.get(key)
        if targets is None:
            with self._lock:
                targets = tuple((cb, tag) for expr, cb, tag in self._subs
                                if matches(expr, key))
                self._routes[key] = targets
        return targets

    def transport(self) -> InMemoryTransport:
        return InMemoryTransport(self)


class InMemoryTransport(Transport):
    """One node's view of an :class:`InMemoryBus`."""

    def __init__(self, bus: InMemoryBus):
        self.bus = bus

    def publish(self, key: str, payload: bytes) -> None:
        bus = self.bus
        targets = bus._targets(key)
        if targets and type(payload) is not bytes:
            payload = bytes(payload)
        locks = bus._sub_locks
        for cb, tag in targets:
            lock = locks.get(id(tag))
            if lock is None:  # unsubscribed meanwhile
                continue
            with lock:  # one callback at a time per subscription
                cb(key, payload)

    def has_subscribers(self, key: str) -> bool:
        return bool(self.bus._targets(key))

    def subscribe(self, key_expr: str, callback: Callback) -> Handle:
        tag = object()
        entry = (key_expr, callback, tag)
        with self.bus._lock:
            self.bus._subs.append(entry)
            self.bus._sub_locks[id(tag)] = threading.RLock()
            self.bus._routes.clear()

        def undeclare():
            with self.bus._lock:
                self.bus._subs.remove(entry)
                del self.bus._sub_locks[id(tag)]
                self.bus._routes.clear()

        return Handle(undeclare)

    def declare_alive(self, key: str) -> Handle:
        with self.bus._lock:
            count = self.bus._tokens.get(key, 0)
            self.bus._tokens[key] = count + 1
            watchers = [cb for expr, cb, _ in self.bus._watchers if matches(expr, key)]
        if count == 0:
            for cb in watchers:
                cb(key, True)

        def undeclare():
            with self.bus._lock:
                self.bus._tokens[key] -= 1
                gone = self.bus._tokens[key] == 0
                if gone:
                    del self.bus._tokens[key]
                targets = [cb for expr, cb, _ in self.bus._watchers if matches(expr, key)]
            if gone:
                for cb in targets:
                    cb(key, False)

        return Handle(undeclare)

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        entry = (key_expr, callback, object())
        with self.bus._lock:
            self.bus._watchers.append(entry)
            present = [k for k in self.bus._tokens if matches(key_expr, k)]
        for k in present:
            callback(k, True)

        def undeclare():
            with self.bus._lock:
                self.bus._watchers.remove(entry)

        return Handle(undeclare)

    def serve(self, key: str, handler: Callable[[], bytes]) -> Handle:
        with self.bus._lock:
            self.bus._servers[key] = handler

        def undeclare():
            with self.bus._lock:
                self.bus._servers.pop(key, None)

        return Handle(undeclare)

    def query(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        with self.bus._lock:
            handlers = [h for k, h in self.bus._servers.items() if matches(key, k)]
        return [h() for h in handlers]

    def close(self) -> None:
        """Nothing to release: the bus lives as long as its transports are referenced."""
