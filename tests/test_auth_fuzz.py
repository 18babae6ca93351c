"""Fuzzing the decoder behind the verifier (issue 13): the proxy's and a receiver's
``on_sample`` never raise, and accept nothing without the right tags.

``srpt bench fuzz N`` runs the same kind of mutations for long (10⁶ inputs and more).
"""

from __future__ import annotations

import threading

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys
from common.auth import TAG_BYTES, Auth
from common.clock import VirtualClock
from common.messages import (
    Clock,
    Delivery,
    Heartbeat,
    ReferencePose,
    SteerCommand,
    VehicleState,
    decode,
    encode,
)
from common.runtime import Inbox, RunLog
from common.transport import InMemoryBus
from netem.models import LinkConfig
from netem.proxy import ProxyNode
from tests.test_messages import ANY_MESSAGE, EXAMPLES
from tools.auth_bench import _corpus, _mutate, fuzz

RUN = "fz"
AUTH = Auth.for_tests(RUN)
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def proxy() -> ProxyNode:
    return ProxyNode(InMemoryBus().transport(), RUN, VirtualClock(), LinkConfig(),
                     LinkConfig(), 1, auth=Auth.for_tests(RUN, "netem"))


def inbox(direction: str = keys.UP) -> Inbox:
    accept = (VehicleState,) if direction == keys.DOWN else (ReferencePose, SteerCommand)
    role = "operator" if direction == keys.DOWN else "vehicle"
    return Inbox(direction, RunLog(None), lambda: 0, threading.Condition(threading.RLock()),
                 accept, Auth.for_tests(RUN, role))


@FUZZ
@given(data=st.binary(max_size=700), direction=st.sampled_from([keys.DOWN, keys.UP]))
def test_bytes_without_the_right_tag_are_rejected_by_proxy_and_receiver(data, direction):
    p, ib = proxy(), inbox(direction)
    p.on_sample(direction, "k", data)
    ib.on_sample("k", data)
    assert p.dirs[direction].rejected == 1 and p.dirs[direction].seq == 0
    assert ib.rejected == 1 and not ib.pending and ib.horizon_us < 0
    assert set(ib.reject_reasons) == {"tag"}


@FUZZ
@given(msg=ANY_MESSAGE, direction=st.sampled_from([keys.DOWN, keys.UP]))
def test_any_valid_body_under_the_right_tags_is_forwarded_or_rejected_never_raises(msg,
                                                                                   direction):
    """The decoder and the checks behind the tags: whatever a key holder sends."""
    body = encode(msg)
    e2e, hop = AUTH.sealer(f"e2e/{direction}"), AUTH.sealer(f"hop/{direction}")
    p = proxy()
    p.on_sample(direction, "k", hop.seal(e2e.seal(body)))
    frame = encode(Delivery(sender="netem", seq=0, t_send_us=0, t_deliver_us=0, delay_us=0,
                            copy=0, payload=body, payload_tag=e2e.mac(body)))
    ib = inbox(direction)
    ib.on_sample("k", AUTH.sealer(f"proxy/{direction}").seal(frame))
    ib.on_sample("k", AUTH.sealer(f"proxy/{direction}").seal(body))  # not a frame
    beat = isinstance(msg, Heartbeat) and not msg.payload  # the proxy's own heartbeat
    assert ib.rejected + len(ib.pending) + beat == 2
    for d in ib.take(2**62):
        assert isinstance(d.msg, ib.accept) and decode(encode(d.msg)) == d.msg


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), i=st.integers(0, 9), reseal=st.booleans())
def test_mutated_samples_never_raise_and_a_bad_tag_is_never_accepted(seed, i, reseal):
    import numpy as np

    where, d, body = _corpus(AUTH)[i]
    rng = np.random.default_rng(seed)
    if where == "tx":
        p = proxy()
        sealed = AUTH.sealer(f"hop/{d}").seal(AUTH.sealer(f"e2e/{d}").seal(body))
        mutated = _mutate(sealed, rng)
        sample = AUTH.sealer(f"hop/{d}").seal(mutated[:-TAG_BYTES]) if reseal else mutated
        p.on_sample(d, "k", sample)
        if not reseal and mutated != sealed:
            assert p.dirs[d].rejected == 1
    else:
        ib = inbox(d)
        prox = AUTH.sealer(f"proxy/{d}")
        mutated = _mutate(prox.seal(body), rng)
        sample = prox.seal(_mutate(body, rng)) if reseal else mutated
        ib.on_sample("k", sample)
        if not reseal and mutated != prox.seal(body):
            assert ib.rejected == 1 and not ib.pending


def test_the_long_fuzzer_finds_no_exception():
    out = fuzz(3000, seed=1)
    assert out["exceptions"] == 0 and sum(out["outcomes"].values()) == 3000
    assert out["outcomes"]["proxy rejected"] > 0 and out["outcomes"]["receiver rejected"] > 0


def test_examples_are_all_covered():
    assert {type(decode(b)).__name__ for _, _, b in _corpus(AUTH)} >= {
        "VehicleState", "ReferencePose", "SteerCommand", "Clock", "Heartbeat", "Delivery"}
    assert Clock.TYPE in EXAMPLES
