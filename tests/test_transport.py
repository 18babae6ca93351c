"""Transports: key expressions, the in-memory bus, and Zenoh sessions on loopback.

The Zenoh tests open real peer sessions in this process on explicit ``127.0.0.1``
endpoints with scouting off (DESIGN.md, "Zenoh facts"); they wait on conditions with
bounded polls, never on fixed sleeps, and assert no wall-clock durations.
"""

from __future__ import annotations

import re
import threading
import time
import uuid

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from common import keys
from common.transport import InMemoryBus
from common.zenoh_transport import ZenohConfig, ZenohTransport
from tools.runner import free_port

WAIT_S = 10.0  # bound of every wait on the network; generous, the cases take milliseconds


def wait_until(cond, timeout_s: float = WAIT_S, what: str = "condition") -> None:
    """Poll ``cond()`` every 5 ms until true; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.005)


# --- key expressions ----------------------------------------------------------------------
@pytest.mark.parametrize("expr, key, expected", [
    ("a/b", "a/b", True),
    ("a/b", "a/c", False),
    ("a/b", "a/b/c", False),
    ("a/*", "a/b", True),
    ("a/*", "a", False),  # * is exactly one chunk
    ("a/*", "a/b/c", False),
    ("*/b", "a/b", True),
    ("a/*/c", "a/b/c", True),
    ("a/*/c", "a/c", False),
    ("a/**", "a", True),  # ** is zero chunks ...
    ("a/**", "a/b/c/d", True),  # ... or more
    ("a/**", "b/a", False),
    ("**", "a/b", True),
    ("a/**/c", "a/c", True),
    ("a/**/c", "a/b/x/c", True),
    ("a/**/c", "a/b/x/d", False),
    ("**/c", "c", True),
    ("**/c", "a/c/d", False),
    ("srpt/r1/down/rx/*", "srpt/r1/down/rx/state", True),
    ("srpt/r1/down/rx/*", "srpt/r1/up/rx/state", False),
    ("srpt/r1/down/rx/*", "srpt/r2/down/rx/state", False),
    ("srpt/r1/alive/**", "srpt/r1/alive/operator", True),
    ("srpt/r1/alive/**", "srpt/r1/alive/relay/operator", True),
    ("srpt/r1/telemetry/*/**", "srpt/r1/telemetry/vehicle/ekf/p", True),
])
def test_matches_examples(expr, key, expected):
    assert keys.matches(expr, key) is expected


def _regex(expr: str) -> re.Pattern:
    """Reference translation: every chunk is written ``/chunk``; ``*`` is one chunk,
    ``**`` any number of them."""
    parts = []
    for chunk in expr.split("/"):
        if chunk == "**":
            parts.append(r"(?:/[^/]+)*")
        elif chunk == "*":
            parts.append(r"/[^/]+")
        else:
            parts.append("/" + re.escape(chunk))
    return re.compile("".join(parts))


CHUNKS = st.sampled_from(["a", "b", "c.d", "e-f"])
PATTERNS = st.lists(st.one_of(CHUNKS, st.sampled_from(["*", "**"])), min_size=1, max_size=6)
KEYS = st.lists(CHUNKS, min_size=1, max_size=6)


@settings(max_examples=300, deadline=None)
@given(PATTERNS, KEYS)
def test_matches_agrees_with_regex_and_zenoh(pattern, key):
    expr, concrete = "/".join(pattern), "/".join(key)
    expected = _regex(expr).fullmatch("/" + concrete) is not None
    assert keys.matches(expr, concrete) is expected
    # and with Zenoh itself, whose semantics the in-memory bus stands in for
    zexpr = zenoh.KeyExpr.autocanonize(expr)
    assert zexpr.includes(zenoh.KeyExpr(concrete)) is expected


def test_stream_keys():
    assert keys.stream("r-1", "down", "tx", "state") == "srpt/r-1/down/tx/state"
    assert keys.stream("r-1", "up", "rx") == "srpt/r-1/up/rx/*"
    assert keys.matches(keys.stream("r", "up", "rx"), keys.stream("r", "up", "rx", "clock"))
    assert keys.alive("r", "operator", relay=True) == "srpt/r/alive/relay/operator"
    assert keys.alive_node(keys.alive("r", "operator", relay=True)) == "operator"
    assert keys.matches(keys.alive("r"), keys.alive("r", "vehicle", relay=True))


@pytest.mark.parametrize("run_id", ["", "a/b", "a*", "**", "a b", "$x", "a#b", "a?b", "é",
                                    None, 7])
def test_stream_rejects_bad_run_ids(run_id):
    with pytest.raises(ValueError, match="run id"):
        keys.stream(run_id, "down", "tx", "state")


@pytest.mark.parametrize("run_id", ["run\n"])
def test_stream_rejects_run_id_with_trailing_newline(run_id):
    with pytest.raises(ValueError, match="run id"):
        keys.stream(run_id, "down", "tx", "state")


@pytest.mark.parametrize("direction, side, kind", [
    ("sideways", "tx", "state"), ("down", "both", "state"), ("down", "tx", "a/b"),
    ("down", "tx", "*"),
])
def test_stream_rejects_bad_parts(direction, side, kind):
    with pytest.raises(ValueError):
        keys.stream("r", direction, side, kind)


# --- in-memory bus ------------------------------------------------------------------------
def test_inmemory_pubsub_is_synchronous_filtered_and_ordered():
    bus = InMemoryBus()
    pub, sub = bus.transport(), bus.transport()
    got: dict[str, list] = {"star": [], "exact": [], "deep": [], "other": []}
    sub.subscribe("a/*", lambda k, p: got["star"].append((k, p)))
    sub.subscribe("a/b", lambda k, p: got["exact"].append((k, p)))
    pub.subscribe("**", lambda k, p: got["deep"].append((k, p)))  # same transport as publisher
    sub.subscribe("z/**", lambda k, p: got["other"].append((k, p)))
    sent = [("a/b", b"0"), ("a/c", b"1"), ("a/b/c", b"2"), ("a/b", b"3")]
    for i, (k, p) in enumerate(sent):
        pub.publish(k, bytearray(p))
        assert len(got["deep"]) == i + 1  # delivered inside publish()
    assert got["star"] == [sent[0], sent[1], sent[3]]
    assert got["exact"] == [sent[0], sent[3]]
    assert got["deep"] == sent
    assert got["other"] == []
    assert all(type(p) is bytes for _, p in got["deep"])


def test_inmemory_reentrant_publish_from_a_callback():
    """The proxy publishes its rx frame inside the tx callback."""
    bus = InMemoryBus()
    relay, src, dst = bus.transport(), bus.transport(), bus.transport()
    relay.subscribe("tx/*", lambda k, p: relay.publish("rx/" + k.split("/")[1], p + b"!"))
    got = []
    dst.subscribe("rx/*", lambda k, p: got.append((k, p)))
    for i in range(5):
        src.publish(f"tx/m{i}", b"%d" % i)
    assert got == [(f"rx/m{i}", b"%d!" % i) for i in range(5)]


def test_inmemory_unsubscribe_stops_delivery():
    bus = InMemoryBus()
    t = bus.transport()
    got = []
    h = t.subscribe("k", lambda k, p: got.append(p))
    t.publish("k", b"1")
    h.close()
    h.close()  # idempotent
    t.publish("k", b"2")
    assert got == [b"1"]


def test_inmemory_has_subscribers_follows_subscriptions():
    bus = InMemoryBus()
    t = bus.transport()
    got = []
    assert not t.has_subscribers("a/b")
    t.publish("a/b", b"0")  # the empty route is remembered ...
    h = t.subscribe("a/*", lambda k, p: got.append((k, p)))
    assert t.has_subscribers("a/b") and not t.has_subscribers("b/a")
    t.publish("a/b", b"1")  # ... and forgotten when a subscription comes
    h2 = bus.transport().subscribe("a/**", lambda k, p: got.append((k, p)))
    t.publish("a/b", b"2")
    h.close()
    assert t.has_subscribers("a/b")
    h2.close()
    assert not t.has_subscribers("a/b")
    t.publish("a/b", b"3")
    assert got == [("a/b", b"1"), ("a/b", b"2"), ("a/b", b"2")]


def test_inmemory_publish_hands_over_bytes_of_a_bytearray():
    bus = InMemoryBus()
    t = bus.transport()
    got = []
    t.subscribe("k", lambda k, p: got.append(p))
    buf = bytearray(b"abc")
    t.publish("k", buf)
    buf[0] = ord("x")
    assert got == [b"abc"] and type(got[0]) is bytes


def test_inmemory_liveliness_history_and_changes():
    bus = InMemoryBus()
    a, b, w = bus.transport(), bus.transport(), bus.transport()
    ta = a.declare_alive("r/alive/a")
    a.declare_alive("x/alive/other")  # does not match the watcher
    seen = []
    handle = w.watch_alive("r/alive/**", lambda k, alive: seen.append((k, alive)))
    assert seen == [("r/alive/a", True)]  # existing at watch time
    tb = b.declare_alive("r/alive/b")
    ta.close()
    ta.close()  # idempotent: must not count twice
    assert seen == [("r/alive/a", True), ("r/alive/b", True), ("r/alive/a", False)]
    handle.close()
    tb.close()
    assert seen[-1] == ("r/alive/a", False)  # no calls after unwatching


def test_inmemory_token_declared_twice_disappears_after_both_closed():
    bus = InMemoryBus()
    t1, t2, w = bus.transport(), bus.transport(), bus.transport()
    seen = []
    w.watch_alive("n/*", lambda k, alive: seen.append((k, alive)))
    h1 = t1.declare_alive("n/op")
    h2 = t2.declare_alive("n/op")
    assert seen == [("n/op", True)]  # the second declaration changes nothing visible
    h1.close()
    h1.close()
    assert seen == [("n/op", True)]
    late = []
    w.watch_alive("n/op", lambda k, alive: late.append((k, alive)))
    assert late == [("n/op", True)]  # still alive for a new watcher
    h2.close()
    assert seen == [("n/op", True), ("n/op", False)]
    assert late == [("n/op", True), ("n/op", False)]


def test_inmemory_queries_reach_servers():
    bus = InMemoryBus()
    s1, s2, q = bus.transport(), bus.transport(), bus.transport()
    calls = []
    h1 = s1.serve("r/netem/stats", lambda: (calls.append(1), b"one")[1])
    s2.serve("r/other/stats", lambda: b"two")
    assert q.query("r/netem/stats") == [b"one"]
    assert sorted(q.query("r/*/stats")) == [b"one", b"two"]
    assert q.query("r/nothing") == []
    assert calls == [1, 1]  # the handler runs per query: the answer is current
    h1.close()
    assert q.query("r/netem/stats") == []


# --- Zenoh on loopback --------------------------------------------------------------------
@pytest.fixture(scope="module")
def zenoh_net():
    """A hub session listening on a free loopback port and two peers connected to it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    opened = []
    try:
        hub = ZenohTransport(ZenohConfig(listen=(ep,)))
        opened.append(hub)
        for _ in range(2):
            opened.append(ZenohTransport(ZenohConfig(connect=(ep,))))
        yield {"endpoint": ep, "hub": opened[0], "a": opened[1], "b": opened[2]}
    finally:
        for t in reversed(opened):
            t.close()


def _prefix() -> str:
    return f"t/{uuid.uuid4().hex[:12]}"


def _wait_route(pub, prefix: str, got: list, lock: threading.Lock) -> None:
    """Publish probes on ``prefix/probe`` until the subscriber has one: declarations
    propagate asynchronously, and a sample sent before its subscriber is known is gone."""
    deadline = time.monotonic() + WAIT_S
    while True:
        pub.publish(f"{prefix}/probe", b"probe")
        end = time.monotonic() + 0.05
        while time.monotonic() < end:
            with lock:
                if got:
                    return
            time.sleep(0.002)
        if time.monotonic() > deadline:
            pytest.fail("no route from publisher to subscriber")


def test_zenoh_config_validation():
    assert ZenohConfig().mode == "peer"
    with pytest.raises(ValueError, match="mode"):
        ZenohConfig(mode="broker")
    with pytest.raises(ValueError, match="endpoint"):
        ZenohConfig(listen=("127.0.0.1:7447",))


def test_zenoh_wildcard_subscriber_keeps_publish_order_across_keys(zenoh_net):
    """2000 samples alternating over two keys (two publishers) arrive complete and in
    publish order at one wildcard subscriber: the virtual-time sync relies on a clock
    never overtaking the delivery frames published before it on another key."""
    hub, a = zenoh_net["hub"], zenoh_net["a"]
    prefix = _prefix()
    got, lock = [], threading.Lock()

    def on_sample(k, p):
        with lock:
            got.append((k, p))

    handle = hub.subscribe(f"{prefix}/*", on_sample)
    try:
        _wait_route(a, prefix, got, lock)
        n = 2000
        rng_keys = [f"{prefix}/state", f"{prefix}/clock"]
        sent = []
        for i in range(n):
            # irregular interleaving: runs of one key, then the other
            k = rng_keys[(i // (1 + i % 3)) % 2]
            p = i.to_bytes(4, "big") * (1 + i % 50)
            sent.append((k, p))
            a.publish(k, p)

        def real():
            with lock:
                return [s for s in got if not s[0].endswith("/probe")]

        wait_until(lambda: len(real()) >= n, what=f"{n} samples")
        assert real() == sent
    finally:
        handle.close()


def test_zenoh_liveliness_appears_and_disappears(zenoh_net):
    hub, a = zenoh_net["hub"], zenoh_net["a"]
    prefix = _prefix()
    early = a.declare_alive(f"{prefix}/alive/early")
    seen, lock = [], threading.Lock()

    def on_change(k, alive):
        with lock:
            seen.append((k, alive))

    def has(ev):
        with lock:
            return ev in seen

    watch = hub.watch_alive(f"{prefix}/alive/**", on_change)
    try:
        wait_until(lambda: has((f"{prefix}/alive/early", True)), what="existing token")
        late = a.declare_alive(f"{prefix}/alive/late")
        wait_until(lambda: has((f"{prefix}/alive/late", True)), what="new token")
        late.close()
        wait_until(lambda: has((f"{prefix}/alive/late", False)), what="closed token")
        early.close()
        wait_until(lambda: has((f"{prefix}/alive/early", False)), what="closed token")
        with lock:
            assert seen.count((f"{prefix}/alive/late", True)) == 1
    finally:
        watch.close()
        early.close()


def test_zenoh_query_serve_round_trip(zenoh_net):
    hub, a = zenoh_net["hub"], zenoh_net["a"]
    prefix = _prefix()
    count = []

    def handler() -> bytes:
        count.append(1)
        return b'{"n": %d}' % len(count)

    h = hub.serve(f"{prefix}/stats", handler)
    try:
        replies: list[bytes] = []

        def answered():
            replies[:] = a.query(f"{prefix}/stats", timeout_s=0.5)
            return bool(replies)

        wait_until(answered, what="a reply from the queryable")
        assert replies[0].startswith(b'{"n": ')
        assert a.query(f"{prefix}/*", timeout_s=0.5) == [b'{"n": %d}' % len(count)]
        assert hub.query(f"{prefix}/stats", timeout_s=0.5)  # the server's own session too
        assert a.query(f"{prefix}/nobody", timeout_s=0.2) == []
    finally:
        h.close()


def test_zenoh_close_undeclares_everything(zenoh_net):
    hub = zenoh_net["hub"]
    prefix = _prefix()
    seen, lock = [], threading.Lock()

    def on_change(k, alive):
        with lock:
            seen.append((k, alive))

    watch = hub.watch_alive(f"{prefix}/**", on_change)
    c = ZenohTransport(ZenohConfig(connect=(zenoh_net["endpoint"],)))
    closed = False
    try:
        got = []
        sub = c.subscribe(f"{prefix}/data", lambda k, p: got.append(p))
        token = c.declare_alive(f"{prefix}/c")
        c.publish(f"{prefix}/data", b"x")  # declares a publisher that close() undeclares
        wait_until(lambda: (f"{prefix}/c", True) in seen, what="token of the new session")
        c.close()
        closed = True
        wait_until(lambda: (f"{prefix}/c", False) in seen, what="token gone with the session")
        sub.close()  # closing handles after the session is harmless
        token.close()
    finally:
        watch.close()
        if not closed:
            c.close()


def test_zenoh_has_subscribers_follows_remote_subscriptions(zenoh_net):
    """The hub's own subscription, then a client's behind the hub (as a viewer's behind the
    proxy): a sample would reach it exactly while ``has_subscribers`` says so."""
    a, hub = zenoh_net["a"], zenoh_net["hub"]
    prefix = _prefix()
    key = f"{prefix}/tel/x"
    assert not a.has_subscribers(key)
    viewer = ZenohTransport(ZenohConfig(mode="client", connect=(zenoh_net["endpoint"],)))
    try:
        for session in (hub, viewer):
            got = []
            sub = session.subscribe(f"{prefix}/**", lambda k, p, got=got: got.append(p))
            wait_until(lambda: a.has_subscribers(key), what="a matching subscriber")
            a.publish(key, b"x")
            wait_until(lambda got=got: got == [b"x"], what="the sample")
            sub.close()
            wait_until(lambda: not a.has_subscribers(key), what="no matching subscriber")
    finally:
        viewer.close()
