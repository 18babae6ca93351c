"""Eclipse Zenoh implementation of :class:`common.transport.Transport`.

Peer sessions with explicit ``listen``/``connect`` endpoints; multicast scouting is off
unless asked for (tests and CI never scout). Publishers are reliable with blocking
congestion control, so a slow subscriber back-pressures instead of losing samples: the
virtual-clock synchronisation relies on nothing being dropped below the proxy.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from common.transport import AliveCallback, Callback, Handle, Transport
from common.zenoh_security import PROXY, TlsFiles, access_control, session_json5

NODES_NOT_WAITING_IN_OPEN = ("vehicle", "operator")
"""Roles whose session opens with ``scouting/delay`` = 0: ``zenoh.open`` returns at once
instead of waiting up to 0.5 s for its first connection when the proxy is not listening
yet. They send nothing before their peers' liveliness tokens are seen
(:func:`common.runtime.run_node`), so the node is built while the link comes up."""


RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME_DEFAULT = "(rx: (worker_threads: 1))"
"""Zenoh's receive runtime with one worker thread (its default: two), set in the
environment before a process's first session unless ``$ZENOH_RUNTIME`` is set already (Zenoh
reads it once per process). A node has one or two links, and a sample handed between two
receive threads costs more than it gains on a loaded host (PERFORMANCE.md, "A node's
start")."""

CONNECT_POLL_S = 0.005
"""How often :meth:`ZenohTransport.wait_connected` looks at the session's links (a node's
start waits on it: a coarser poll would add its half on average)."""


@dataclass(frozen=True)
class ZenohConfig:
    """How a node's Zenoh session connects (the JSON5 it gets: :func:`session_json5`)."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    extra: dict = field(default_factory=dict)
    """Further Zenoh settings as {json5 path: value}, applied last."""
    tls: TlsFiles | None = None
    """mTLS files; None = plain links."""
    access_control: dict | None = None
    """Zenoh ``access_control`` settings (:func:`common.zenoh_security.access_control`)."""
    json5_file: str = ""
    """A Zenoh JSON5 config file to start from (our settings are inserted over it)."""

    def __post_init__(self):
        self.json5()  # validates mode, endpoints, TLS/ACL and the passthrough

    @classmethod
    def for_role(cls, settings, role: str, run_id: str, listen: tuple[str, ...] | None = None,
                 connect: tuple[str, ...] | None = None) -> ZenohConfig:
        """The session of ``role`` (vehicle, operator, netem/proxy or viewer) as the run
        file's ``[zenoh]`` section (:class:`common.config.ZenohSettings`) says; ``listen``,
        ``connect``: endpoints given on the command line instead. FileNotFoundError naming
        any TLS file that is missing."""
        section = "proxy" if role in ("proxy", PROXY) else role
        name = PROXY if section == "proxy" else section
        ep = getattr(settings, section)
        tls = settings.tls_files(section)
        if tls is not None:
            tls.check(f"zenoh.{section}")
        extra = dict(settings.json5)
        if section in NODES_NOT_WAITING_IN_OPEN:
            extra = {"scouting/delay": 0, **extra}
        return cls(mode=ep.mode, listen=ep.listen if listen is None else tuple(listen),
                   connect=ep.connect if connect is None else tuple(connect),
                   multicast_scouting=settings.multicast_scouting,
                   gossip_scouting=settings.gossip_scouting, extra=extra,
                   tls=tls, json5_file=settings.json5_file,
                   access_control=access_control(run_id, name) if settings.acl else None)

    def json5(self) -> dict:
        """The ``{json5 path: value}`` pairs inserted into the session's config."""
        return session_json5(self.mode, self.listen, self.connect, self.multicast_scouting,
                             self.gossip_scouting, self.tls, self.access_control, self.extra)

    def to_zenoh(self) -> zenoh.Config:
        cfg = zenoh.Config.from_file(self.json5_file) if self.json5_file else zenoh.Config()
        for path, value in self.json5().items():
            cfg.insert_json5(path, json.dumps(value))
        return cfg


_RUST_SITE = re.compile(r"\s+at \S+\.rs:\d+\.?")
_IN_USE = re.compile(r"bound to (\S+?):? \[.*Address already in use", re.S)
_NOT_LOCAL = re.compile(r"bound to (\S+?):? \[.*Cannot assign requested address", re.S)


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's message without the Rust source locations it carries."""
    return _RUST_SITE.sub("", str(exc)).strip()


def open_error(config: ZenohConfig, exc: BaseException) -> ConnectionError:
    """One line for a session that would not open, naming the endpoint when Zenoh says
    which one (a port in use, an address not of this host) and the session's otherwise."""
    text = zenoh_error_text(exc)
    for pattern, what in ((_IN_USE, "is in use (another process listens there)"),
                          (_NOT_LOCAL, "is not an address of this host")):
        m = pattern.search(text)
        if m:
            return ConnectionError(f"cannot listen on {m.group(1)}: it {what}")
    return ConnectionError(f"zenoh {config.mode} session (listen {list(config.listen)}, "
                           f"connect {list(config.connect)}): {text}")


class _Publisher:
    """A declared publisher, its lock, and whether a subscriber matches it now."""

    def __init__(self, pub: zenoh.Publisher):
        self.pub = pub
        self.lock = threading.Lock()
        self._listener = pub.declare_matching_listener(self._on_matching)
        self.matching: bool = pub.matching_status.matching  # after the listener: no gap

    def _on_matching(self, status) -> None:
        self.matching = status.matching

    def close(self) -> None:
        self._listener.undeclare()
        self.pub.undeclare()


class ZenohTransport(Transport):
    """A node's Zenoh session."""

    def __init__(self, config: ZenohConfig):
        self.config = config
        os.environ.setdefault(RUNTIME_ENV, RUNTIME_DEFAULT)
        self._opened = time.monotonic()
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:  # name the endpoint: the Rust message often does not
            raise open_error(config, exc) from None
        # per key: the publisher and a lock, so that close() never undeclares a publisher
        # while another thread (a liveliness or subscriber callback) is putting on it
        self._publishers: dict[str, _Publisher] = {}
        self._lock = threading.Lock()
        self._closed = False

    def connected(self) -> bool:
        """Whether the session has a link to another Zenoh peer or router now."""
        info = self.session.info
        return bool(info.peers_zid() or info.routers_zid())

    def wait_connected(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Wait until the session reaches one of its ``connect`` endpoints (Zenoh retries
        them in the background from the session's open); at once without any.
        ConnectionError naming them ``timeout_s`` after the open; False if ``stop`` was
        set meanwhile."""
        if not self.config.connect:
            return True
        deadline = self._opened + timeout_s
        while not self.connected():
            if stop is not None and stop.is_set():
                return False
            if time.monotonic() > deadline:
                eps = ", ".join(self.config.connect)
                raise ConnectionError(f"nothing answered at {eps} in {timeout_s:g} s "
                                      "(is the proxy running and listening there?)")
            time.sleep(CONNECT_POLL_S)
        return True

    def _publisher(self, key: str) -> _Publisher | None:
        entry = self._publishers.get(key)
        if entry is None:
            with self._lock:
                if self._closed:
                    return None
                entry = self._publishers.get(key)
                if entry is None:
                    entry = self._publishers[key] = _Publisher(self.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE))
        return entry

    def publish(self, key: str, payload: bytes) -> None:
        entry = self._publishers.get(key) or self._publisher(key)
        if entry is None:
            return
        with entry.lock:
            if not self._closed:
                entry.pub.put(payload)

    def has_subscribers(self, key: str) -> bool:
        """Whether a subscriber anywhere matches ``key``: Zenoh's matching status of the
        key's publisher, kept current by a matching listener (so that a node does not
        build, encode and send telemetry nobody reads; a viewer that subscribes later
        turns it on)."""
        entry = self._publishers.get(key) or self._publisher(key)
        return entry is not None and entry.matching

    def subscribe(self, key_expr: str, callback: Callback) -> Handle:
        def on_sample(sample):
            callback(str(sample.key_expr), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return Handle(sub.undeclare)

    def declare_alive(self, key: str) -> Handle:
        token = self.session.liveliness().declare_token(key)
        return Handle(token.undeclare)

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        def on_sample(sample):
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return Handle(sub.undeclare)

    def serve(self, key: str, handler: Callable[[], bytes]) -> Handle:
        def on_query(query):
            query.reply(key, handler())

        q = self.session.declare_queryable(key, on_query)
        return Handle(q.undeclare)

    def query(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        out = []
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
        return out

    def close(self) -> None:
        with self._lock:
            self._closed = True
            entries, self._publishers = list(self._publishers.values()), {}
        for entry in entries:
            with entry.lock:
                entry.close()
        self.session.close()
