"""Checks of a run's configuration before any node starts (issue 13, item 6).

``srpt run`` calls :func:`check_run` before it creates the run folder or starts a node, and
each standalone node command (``srpt vehicle/operator/netem``) :func:`check_node` for its
own part before it opens its Zenoh session, so that a user's mistake is one line naming
its cause instead of a node that dies in a child process while the others wait for it:

- the link pair (``delay``): the preset or file parses and both link models build (trace
  files read, a negative delay or an empty window refused), as the proxy will build them;
- the track file: it loads as the vehicle and the operator will load it;
- the TLS files of every node that runs here (``srpt run``: in ``prepare_run``);
- the listen endpoints of the nodes that run here: each can be bound now (a port another
  process listens on, or an address that is not this host's, is named); ``srpt run``: a
  connect endpoint that no node of the run listens on must answer now.

Every problem is a ``ValueError`` or ``FileNotFoundError`` whose message names the setting
and the file or endpoint.
"""

from __future__ import annotations

import errno
import socket
from typing import TYPE_CHECKING

import numpy as np

from common.config import RunConfig

if TYPE_CHECKING:
    from common.track import Track

STREAM_PROTOCOLS = ("tcp", "tls", "ws")
"""Zenoh link protocols that listen on a TCP port."""
DATAGRAM_PROTOCOLS = ("udp", "quic")
"""Zenoh link protocols that listen on a UDP port."""


def check_links(cfg: RunConfig) -> None:
    """The proxy's two link models build from ``cfg.delay`` (preset, bundled name or file)."""
    from netem.models import LinkModel
    from netem.presets import link_pair_config

    down, up = link_pair_config(cfg.delay)  # its errors name the file or the preset
    for name, link in (("downlink", down), ("uplink", up)):
        try:  # reads trace files, checks the delay window
            LinkModel(link, np.random.default_rng(0))
        except ValueError as exc:
            raise ValueError(f"{cfg.delay}: {name}: {exc}") from None


def check_track(cfg: RunConfig) -> Track | None:
    """The track file (if any) loads as the nodes will load it; returns it (None for the
    default course), for a caller in the same process to use (a surveyed CSV track takes
    seconds to fit)."""
    if not cfg.track:
        return None
    from common.track import Track  # (as tools.runner.load_track: scipy, so here)

    return Track.from_file(cfg.track)


def _split(ep: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of an IP endpoint, None for other kinds (unix sockets...)."""
    proto, _, addr = ep.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    if proto not in STREAM_PROTOCOLS + DATAGRAM_PROTOCOLS:
        return None
    host, _, port = addr.rpartition(":")
    return proto, host.strip("[]"), int(port)


def check_listen(endpoints: tuple[str, ...], where: str) -> None:
    """Each listen endpoint can be bound on this host now (ValueError naming it if not).

    Binds with ``SO_REUSEADDR`` as Zenoh does, so a port left in TIME_WAIT by a previous
    run passes; port 0 (any free port) is not probed."""
    for ep in endpoints:
        parts = _split(ep)
        if parts is None or parts[2] == 0:
            continue
        proto, host, port = parts
        kind = socket.SOCK_STREAM if proto in STREAM_PROTOCOLS else socket.SOCK_DGRAM
        try:
            infos = socket.getaddrinfo(host, port, type=kind)
        except socket.gaierror as exc:
            raise ValueError(f"cannot listen on {ep} ({where}): unknown host {host!r} "
                             f"({exc.strerror})") from None
        family, _, _, _, sockaddr = infos[0]
        with socket.socket(family, kind) as s:
            if kind == socket.SOCK_STREAM:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(sockaddr)
            except OSError as exc:
                why = {errno.EADDRINUSE: "it is in use (another process listens there)",
                       errno.EADDRNOTAVAIL: "it is not an address of this host",
                       errno.EACCES: "permission denied (a port below 1024 needs "
                                     "privileges)"}.get(exc.errno, exc.strerror)
                raise ValueError(f"cannot listen on {ep} ({where}): {why}") from None


def _local(ep: str) -> str:
    """A listen endpoint as a local node connects to it (any address → loopback)."""
    return ep.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def check_reachable(endpoints: tuple[str, ...], where: str, timeout_s: float = 1.0) -> None:
    """Something accepts TCP connections at one of ``endpoints`` now (ValueError naming
    them if nothing does); endpoints of other kinds pass."""
    tried = []
    for ep in endpoints:
        parts = _split(ep)
        if parts is None or parts[0] not in STREAM_PROTOCOLS:
            return
        try:
            socket.create_connection(parts[1:], timeout=timeout_s).close()
            return
        except OSError as exc:
            tried.append(f"{ep} ({exc.strerror or exc})")
    if tried:
        raise ValueError(f"{where}: nothing listens at {', '.join(tried)}")


def check_tls(cfg: RunConfig, roles: tuple[str, ...]) -> None:
    """FileNotFoundError naming any TLS file of ``roles`` that is missing."""
    cfg.zenoh.check_files(roles)


def check_run(cfg: RunConfig) -> Track | None:
    """Everything ``srpt run`` needs, before it starts a node (all three run here);
    returns the track file's track (None for the default course)."""
    check_links(cfg)
    track = check_track(cfg)
    if cfg.transport == "zenoh":  # (the TLS files: tools.runner.prepare_run)
        if not cfg.zenoh.default_endpoints():  # the defaults get a fresh free port
            z = cfg.zenoh
            for role in ("proxy", "vehicle", "operator"):
                check_listen(getattr(z, role).listen, f"zenoh.{role}.listen")
            ours = {_local(ep) for role in ("proxy", "vehicle", "operator")
                    for ep in getattr(z, role).listen}
            for role in ("vehicle", "operator"):  # the run's own, or something already up
                connect = getattr(z, role).connect
                if connect and not ours & set(connect):
                    check_reachable(connect, f"zenoh.{role}.connect (none is a listen "
                                             "endpoint of this run)")
    return track


def check_node(cfg: RunConfig, role: str) -> Track | None:
    """What the standalone node ``role`` (vehicle, operator, netem) needs, before it opens
    its session: the links (proxy) or the track (vehicle, operator: returned, None for
    the default course), its TLS files and its listen endpoints."""
    section = "proxy" if role == "netem" else role
    track = None
    if role == "netem":
        check_links(cfg)
    else:
        track = check_track(cfg)
    check_tls(cfg, (section,))
    check_listen(getattr(cfg.zenoh, section).listen, f"--listen or zenoh.{section}.listen")
    return track
