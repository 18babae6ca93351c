"""Zenoh key expressions, in one place, namespaced by run id (DESIGN.md).

The delay proxy reads ``tx`` keys and writes ``rx`` keys, so no subscriber ever listens to
undelayed traffic; what goes on the tx and rx keys is authenticated (``common/auth.py``)::

    srpt/<run>/down/tx/<type>   vehicle  → proxy     (state, clock, heartbeat)
    srpt/<run>/down/rx/<type>   proxy    → operator  (delivery, clock, heartbeat)
    srpt/<run>/up/tx/<type>     operator → proxy     (ref, steer, clock, heartbeat)
    srpt/<run>/up/rx/<type>     proxy    → vehicle   (delivery, clock, heartbeat)
    srpt/<run>/telemetry/<node>/<channel>
    srpt/<run>/event/<node>
    srpt/<run>/alive/<node>             liveliness token of a node
    srpt/<run>/alive/relay/<node>       the proxy's mirror of a token it sees
    srpt/<run>/netem/stats              queryable: the proxy's statistics (JSON)
"""

from __future__ import annotations

import functools
import re

ROOT = "srpt"
DOWN, UP = "down", "up"
TX, RX = "tx", "rx"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(name: str, what: str = "name") -> str:
    """``name`` if it is a valid single key chunk (letters, digits, ``_.-``), else ValueError."""
    if not isinstance(name, str) or not _CHUNK.fullmatch(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_', '.' or '-'")
    return name


def stream(run: str, direction: str, side: str, kind: str | None = None) -> str:
    """Key of one stream; ``kind=None`` gives the wildcard over its message types."""
    if direction not in (DOWN, UP) or side not in (TX, RX):
        raise ValueError(f"bad stream {direction}/{side}")
    base = f"{ROOT}/{check_chunk(run, 'run id')}/{direction}/{side}"
    return f"{base}/*" if kind is None else f"{base}/{check_chunk(kind)}"


def telemetry(run: str, node: str = "*", channel: str = "**") -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/telemetry/{node}/{channel}"


def event(run: str, node: str = "*") -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/event/{node}"


def alive(run: str, node: str | None = None, relay: bool = False) -> str:
    """Liveliness key of ``node`` (or the wildcard over all, relays included)."""
    base = f"{ROOT}/{check_chunk(run, 'run id')}/alive"
    if node is None:
        return f"{base}/**"
    return f"{base}/relay/{check_chunk(node)}" if relay else f"{base}/{check_chunk(node)}"


def alive_node(key: str) -> str:
    """Node name of a liveliness key (relay or direct)."""
    return key.rsplit("/", 1)[-1]


def netem_stats(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/netem/stats"


@functools.lru_cache(maxsize=4096)
def matches(key_expr: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``key_expr`` (``*`` one chunk, ``**`` any number)."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(pat[1:], key[1:])
