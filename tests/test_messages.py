"""Tests of common.messages: round trips, rejection of every kind of bad input, sizes, docs.

The wire bytes are read back with the ``msgpack`` package, an independent reader, so the
format WIRE_FORMAT.md documents is the contract, not what msgspec happens to write.
Strategies are built from each field's msgspec constraints (``msgspec.inspect``), so a new
message type or field is covered without touching this file; a new *kind* of field type
fails ``test_every_field_kind_has_a_strategy`` until the helpers below learn it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import msgpack
import msgspec
import msgspec.inspect as mi
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import common.messages as messages_mod
from common.messages import (
    FRAME_BYTES,
    MAX_MESSAGE_BYTES,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Clock,
    DecodeError,
    Delivery,
    Event,
    Heartbeat,
    Message,
    ReferencePose,
    SteerCommand,
    Telemetry,
    VehicleState,
    decode,
    encode,
    field_table,
)

TYPES = list(MESSAGE_TYPES.values())
FAST = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
WIRE_FORMAT = Path(messages_mod.__file__).parent / "WIRE_FORMAT.md"
COMMON = ("v", "sender", "seq", "t_send_us")
replace = msgspec.structs.replace


def names(cls: type[Message]) -> list[str]:
    """The fields of ``cls`` on the wire after ``type`` and ``v``, in order."""
    return [n for n in cls.__struct_fields__ if n != "v"]


def spec(cls: type[Message], name: str):
    """The msgspec type of a field (constraints included; Metadata only adds a doc)."""
    t = next(f.type for f in mi.type_info(cls).fields if f.name == name)
    return t.type if isinstance(t, mi.Metadata) else t


FIELD_CASES = [pytest.param(cls, n, id=f"{cls.TYPE}.{n}") for cls in TYPES for n in names(cls)]
FLOAT_CASES = [p for p in FIELD_CASES if isinstance(spec(*p.values), mi.FloatType)]
STR_CASES = [p for p in FIELD_CASES if isinstance(spec(*p.values), mi.StrType)]
TYPE_CASES = [pytest.param(cls, id=cls.TYPE) for cls in TYPES]


# --- representative messages (also the sizes quoted below and the WIRE_FORMAT example) ----

STATE = VehicleState(
    sender="vehicle", seq=3601, t_send_us=120_033_333,
    est_x_m=152.40173, est_y_m=-3.28715, est_yaw_rad=1.572104, est_speed_mps=6.10834,
    est_beta_rad=-0.012317, est_yaw_rate_radps=0.301224, est_fy_front_n=1834.25,
    est_fy_rear_n=1290.71, est_steer_rad=0.043112,
    oracle_x_m=152.38811, oracle_y_m=-3.30102, oracle_yaw_rad=1.571630,
    oracle_speed_mps=6.11107,
    echo_seq=2399, echo_t_send_us=119_966_667, echo_hold_us=13_333, safe_stop=False,
    next_send_us=120_070_000,
)
STATE_TAG_HEX = "9b91b07ca6d698d5a8126c1dcc1b378e"  # WIRE_FORMAT.md §8: its e2e tag
EXAMPLES: dict[str, Message] = {
    "state": STATE,
    "ref": ReferencePose(sender="operator", seq=2400, t_send_us=120_000_000, frame="global",
                         x_m=158.52, y_m=-3.41, yaw_rad=1.5707963, speed_mps=6.111,
                         basis_seq=3595, basis_t_us=119_833_333, next_send_us=120_033_333),
    "steer": SteerCommand(sender="operator", seq=2400, t_send_us=120_000_000,
                          steer_rad=-0.0213, speed_mps=6.111, basis_seq=3595,
                          basis_t_us=119_833_333),
    "clock": Clock(sender="vehicle", seq=3601, t_send_us=120_033_333,
                   next_send_us=120_066_667, horizon_us=-1, final=False),
    "telemetry": Telemetry(sender="vehicle", seq=120_033, t_send_us=120_033_000,
                           channel="ekf", values={"beta_err_rad": 0.00131, "yaw_rate_err_radps":
                                                  -0.0042, "p_trace": 0.0173}),
    "event": Event(sender="vehicle", seq=2, t_send_us=95_000_000, kind="fallback",
                   text="NMPC solve failed (status 4); holding the previous plan"),
    "heartbeat": Heartbeat(sender="vehicle", seq=17, t_send_us=4_250_000),
    "delivery": Delivery(sender="netem", seq=3601, t_send_us=120_033_333,
                         t_deliver_us=120_236_514, delay_us=203_181, copy=0,
                         payload=encode(STATE), payload_tag=bytes.fromhex(STATE_TAG_HEX),
                         horizon_us=120_170_000),
}
# Encoded sizes of EXAMPLES, bytes: state 419, ref 173, steer 134, clock 113, telemetry 145,
# event 126, heartbeat 78, delivery 567 (= 419 payload + 148 frame).
# The largest VehicleState with an ASCII sender (node names are key chunks [A-Za-z0-9_.-],
# common/keys.py) and every int at 9 bytes is 507; the codec itself allows any printable
# 64-character sender, and 64 four-byte characters make it 700.
EXAMPLE_SIZES = {"state": 419, "ref": 173, "steer": 134, "clock": 113, "telemetry": 145,
                 "event": 126, "heartbeat": 78, "delivery": 567}


def wire(m: Message) -> dict:
    """The msgpack map of ``m`` as WIRE_FORMAT.md describes it (to edit before packing)."""
    return {"type": m.TYPE, "v": SCHEMA_VERSION, **{n: getattr(m, n) for n in names(type(m))}}


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def rejected(data) -> str:
    """The reason ``decode(data)`` gives; fails if it accepts or raises anything else."""
    with pytest.raises(DecodeError) as info:
        decode(data)
    return str(info.value)


def splice(d: dict, key: str, raw: bytes) -> bytes:
    """``pack(d)`` with the value of ``key`` replaced by the raw msgpack bytes ``raw``."""
    marker = b"\x00splice-marker\x00"
    packed = pack({**d, key: marker})
    token = pack(marker)
    assert packed.count(token) == 1
    return packed.replace(token, raw)


# --- strategies from the field types --------------------------------------------------------

PRINTABLE = st.characters(exclude_categories=("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp", "Zs"))
PRINTABLE = st.one_of(PRINTABLE, st.just(" ")).filter(str.isprintable)
KINDS = (mi.FloatType, mi.IntType, mi.StrType, mi.LiteralType, mi.BoolType, mi.BytesType,
         mi.DictType)


def strategy(s, *, map_size: int = 12, bytes_size: int = 300):
    """Valid values of field type ``s`` (maps and byte strings kept short; the limits
    themselves are tested by example in ``test_values_at_the_limits_round_trip``)."""
    match s:
        case mi.FloatType(ge=lo, le=hi):
            return st.floats(lo, hi, allow_nan=False, allow_infinity=False)
        case mi.IntType(ge=lo, le=hi):
            return st.integers(lo, hi)
        case mi.LiteralType(values=values):
            return st.sampled_from(values)
        case mi.StrType(max_length=n):
            return st.text(PRINTABLE, max_size=n)
        case mi.BoolType():
            return st.booleans()
        case mi.BytesType(min_length=lo, max_length=n):
            return st.binary(min_size=lo or 0, max_size=min(n, bytes_size))
        case mi.DictType(key_type=k, value_type=v, max_length=n):
            return st.dictionaries(strategy(k), strategy(v), max_size=min(n, map_size))
    raise TypeError(f"no strategy for field type {s!r}")


def messages(cls: type[Message]):
    return st.builds(cls, **{n: strategy(spec(cls, n)) for n in names(cls)})


ANY_MESSAGE = st.one_of([messages(cls) for cls in TYPES])


def test_every_field_kind_has_a_strategy():
    kinds = {type(spec(cls, n)) for cls in TYPES for n in names(cls)}
    assert kinds == set(KINDS)
    for cls in TYPES:
        assert spec(cls, "v") == mi.LiteralType(values=(SCHEMA_VERSION,))
        for n in names(cls):
            strategy(spec(cls, n))


def test_field_table_lists_every_field_once():
    rows = field_table()
    assert [(t, n) for t, n, _, _ in rows] == [
        (cls.TYPE, n) for cls in TYPES for n in cls.__struct_fields__]
    assert dict(((t, n), doc) for t, n, _, doc in rows)[("state", "oracle_x_m")] == (
        "SIMULATION ORACLE: actual CG position x")


def test_messages_are_frozen_and_take_defaults_only_in_python():
    with pytest.raises(AttributeError):
        STATE.seq = 1
    steer = EXAMPLES["steer"]
    assert steer.v == SCHEMA_VERSION and steer.next_send_us == -1
    assert EXAMPLES["delivery"].horizon_us == 120_170_000
    with pytest.raises(TypeError):
        VehicleState(sender="vehicle")  # the other fields have no default


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("cls", TYPE_CASES)
@FAST
@given(data=st.data())
def test_round_trip(cls, data):
    m = data.draw(messages(cls))
    raw = encode(m)
    back = decode(raw)
    assert back == m and type(back) is cls
    assert encode(back) == raw  # canonical: same message, same bytes
    assert msgpack.unpackb(raw) == wire(m)  # the documented map, read independently
    for n in names(cls):  # decoded values have the declared Python types
        if isinstance(spec(cls, n), mi.FloatType):
            assert type(getattr(back, n)) is float


@FAST
@given(inner=ANY_MESSAGE, seq=st.integers(0, 2**63 - 1), delay_us=st.integers(0, 2**40))
def test_delivery_of_an_encoded_message_round_trips_twice(inner, seq, delay_us):
    frame = Delivery(sender="netem", seq=seq, t_send_us=inner.t_send_us,
                     t_deliver_us=inner.t_send_us, delay_us=delay_us, copy=0,
                     payload=encode(inner), payload_tag=bytes(16))
    outer = decode(encode(frame))
    assert outer == frame
    assert decode(outer.payload) == inner
    # and a frame in a frame (a proxy behind a proxy) unwraps twice
    frame2 = replace(frame, seq=0, payload=encode(frame))
    assert decode(decode(decode(encode(frame2)).payload).payload) == inner


@pytest.mark.parametrize("cls", TYPE_CASES)
def test_examples_round_trip_from_bytes_bytearray_and_memoryview(cls):
    m = EXAMPLES[cls.TYPE]
    raw = encode(m)
    assert decode(raw) == decode(bytearray(raw)) == decode(memoryview(raw)) == m
    assert raw == pack(wire(m))  # the layout WIRE_FORMAT.md describes, key order included
    assert list(msgpack.unpackb(raw))[:2] == ["type", "v"]


@pytest.mark.parametrize("cls", TYPE_CASES)
def test_any_key_order_decodes(cls):
    """Key order does not matter (WIRE_FORMAT.md §2): schema-2 senders that wrote ``v``
    first, or the fields in reverse, are read the same."""
    d = wire(EXAMPLES[cls.TYPE])
    v_first = {"v": d.pop("v"), **d}
    assert decode(pack(v_first)) == EXAMPLES[cls.TYPE]
    assert decode(pack(dict(reversed(list(v_first.items()))))) == EXAMPLES[cls.TYPE]


def at_limits(s) -> list:
    match s:
        case mi.FloatType(ge=lo, le=hi):
            return [lo, hi, -0.0, 5e-324]
        case mi.IntType(ge=lo, le=hi):
            return [lo, hi]
        case mi.LiteralType(values=values):
            return list(values)
        case mi.StrType(max_length=n):
            # the limit counts characters (code points): 4-byte UTF-8 ones fit as well
            return ["", "x" * n, "\U0001f697" * n, "é ü ß 日本"[:n]]
        case mi.BoolType():
            return [False, True]
        case mi.BytesType(min_length=lo, max_length=n):
            return [bytes(lo or 0), (bytes(range(256)) * (n // 256 + 1))[:n]]
        case mi.DictType(max_length=n):
            return [{}, {f"{i:064d}": (-1e12 if i % 2 else 1e12) for i in range(n)}]
    raise TypeError(s)


@pytest.mark.parametrize(("cls", "name"), FIELD_CASES)
def test_values_at_the_limits_round_trip(cls, name):
    for value in at_limits(spec(cls, name)):
        m = replace(EXAMPLES[cls.TYPE], **{name: value})
        assert decode(encode(m)) == m


def test_ints_are_accepted_for_float_fields_and_become_floats():
    d = wire(STATE) | {"est_x_m": 152, "oracle_speed_mps": 2**3}  # ints from another client
    back = decode(pack(d))
    assert type(back.est_x_m) is float and back.est_x_m == 152.0
    assert type(back.oracle_speed_mps) is float
    t = decode(pack(wire(EXAMPLES["telemetry"]) | {"values": {"n": 3}}))
    assert t.values == {"n": 3.0} and type(t.values["n"]) is float
    # a Python int in a float field is sent as a msgpack int, which receivers read as float
    m = replace(STATE, est_x_m=152, est_speed_mps=-3)
    back = decode(encode(m))
    assert back == m and type(back.est_x_m) is float


def test_float32_on_the_wire_is_accepted_as_a_number():
    d = wire(STATE)
    back = decode(msgpack.packb(d, use_bin_type=True, use_single_float=True))
    assert back.est_x_m == pytest.approx(STATE.est_x_m, rel=1e-7)  # float32 has 24-bit mantissa


def test_numpy_float64_is_a_float_but_other_numpy_scalars_are_refused():
    m = replace(STATE, est_x_m=np.float64(1.5))
    assert encode(m) == encode(replace(STATE, est_x_m=1.5))
    assert type(decode(encode(m)).est_x_m) is float
    with pytest.raises(DecodeError, match=r"^state\.est_x_m: np\.float32\(1\.5\)|^state\.est_x_m"):
        encode(replace(STATE, est_x_m=np.float32(1.5)))
    with pytest.raises(DecodeError, match=r"^state\.seq: "):
        encode(replace(STATE, seq=np.int64(3)))


def test_values_changed_after_construction_are_checked_when_encoded():
    values = {"a": 1.0}
    t = replace(EXAMPLES["telemetry"], values=values)
    values["a"] = math.nan
    with pytest.raises(DecodeError, match=r"^telemetry\.values\[\.\.\.\]: "):
        encode(t)


# --- sizes ---------------------------------------------------------------------------------


def test_encoded_sizes():
    sizes = {t: len(encode(m)) for t, m in EXAMPLES.items()}
    assert sizes == EXAMPLE_SIZES
    assert sizes["delivery"] == sizes["state"] + 148
    big_ints = dict(seq=2**63 - 1, t_send_us=-(2**62), echo_seq=2**63 - 1,
                    echo_t_send_us=-(2**62), echo_hold_us=2**62, next_send_us=2**62)
    assert len(encode(replace(STATE, sender="x" * 64, **big_ints))) == 507
    assert len(encode(replace(STATE, sender="\U0001f697" * 64, **big_ints))) == 700
    frame = replace(EXAMPLES["delivery"], sender="x" * 64, seq=2**63 - 1,
                    t_send_us=2**62, t_deliver_us=2**62, delay_us=2**62, copy=16,
                    payload=bytes(MAX_MESSAGE_BYTES), horizon_us=2**62)
    assert len(encode(frame)) == MAX_MESSAGE_BYTES + 232 <= MAX_MESSAGE_BYTES + FRAME_BYTES


NODE_NAME = st.text(st.sampled_from("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
                                    "0123456789_.-"), min_size=1, max_size=64)


@FAST
@given(m=messages(VehicleState), sender=NODE_NAME)
def test_every_vehicle_state_from_a_named_node_is_under_512_bytes(m, sender):
    assert len(encode(replace(m, sender=sender))) < 512


# --- rejection: damaged and foreign bytes --------------------------------------------------


@pytest.mark.parametrize("cls", TYPE_CASES)
def test_truncation_at_every_cut_point_is_rejected(cls):
    raw = encode(EXAMPLES[cls.TYPE])
    for cut in range(len(raw)):
        rejected(raw[:cut])


@FAST
@given(m=ANY_MESSAGE, data=st.data())
def test_truncated_random_message_is_rejected(m, data):
    raw = encode(m)
    cut = data.draw(st.integers(0, len(raw) - 1))
    rejected(raw[:cut])


@pytest.mark.parametrize("cls", TYPE_CASES)
def test_trailing_bytes_are_rejected(cls):
    raw = encode(EXAMPLES[cls.TYPE])
    assert "trailing characters" in rejected(raw + b"\xc0")
    rejected(raw + raw)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_are_rejected(data):
    rejected(data)


def edit_list(min_size: int):
    """Byte edits (position, byte, set/insert/delete) for :func:`damaged`."""
    return st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255),
                              st.sampled_from(["set", "insert", "delete"])),
                    min_size=min_size, max_size=4)


def damaged(raw: bytes, edits) -> bytes:
    """``raw`` with the edits applied (positions modulo the current length)."""
    out = bytearray(raw)
    for pos, byte, op in edits:
        i = pos % len(out)
        if op == "set":
            out[i] = byte
        elif op == "insert":
            out.insert(i, byte)
        elif len(out) > 1:
            del out[i]
    return bytes(out)


@FAST
@given(m=ANY_MESSAGE, edits=edit_list(1))
def test_damaged_bytes_are_rejected_or_decode_to_a_valid_message(m, edits):
    raw = damaged(encode(m), edits)
    try:
        back = decode(raw)
    except DecodeError:
        return
    assert decode(encode(back)) == back  # a flipped float digit is still a valid message


JUNK = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=20) | st.binary(max_size=20),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids,
                                                             max_size=5),
    max_leaves=20)


@FAST
@given(junk=JUNK)
def test_msgpack_junk_is_rejected(junk):
    rejected(pack(junk))


@FAST
@given(m=ANY_MESSAGE, data=st.data(), junk=JUNK)
def test_junk_in_a_field_is_rejected_or_is_a_valid_value(m, data, junk):
    name = data.draw(st.sampled_from(names(type(m))))
    try:
        back = decode(pack(wire(m) | {name: junk}))
    except DecodeError as err:
        assert str(err).startswith(f"{m.TYPE}.{name}"), (junk, err)
        return
    assert getattr(back, name) == junk  # e.g. an int that happens to be in range
    assert back == replace(m, **{name: junk})


@pytest.mark.parametrize("obj", [
    [], [1, 2], 0, 1, -1, 1.5, "state", "", None, True, b"\x81\xa1v\x01", {},
    [wire(STATE)], {"v": 1}, {"type": "state"}, {"v": 1, "type": "state"},
    {"v": [1], "type": {"state": None}}, {"v": 1, "type": "state", "x": {"y": [[[{}]]]}},
], ids=repr)
def test_wrong_shapes_are_rejected(obj):
    rejected(pack(obj))


@pytest.mark.parametrize("raw", [b"", b"\xc1", b"\xc0", b"\x80", b"\xdf\xff\xff\xff\xff",
                                 b"\xc6\xff\xff\xff\xff", b"\x81\xc1\xc0"], ids=repr)
def test_malformed_msgpack_is_rejected(raw):
    rejected(raw)


@pytest.mark.parametrize("obj", ["text", None, 7, [1], {"v": 1}, bytes], ids=repr)
def test_decode_of_a_non_buffer_is_rejected(obj):
    assert "payload must be bytes" in rejected(obj)


def test_ext_types_are_rejected():
    assert rejected(pack(msgpack.Timestamp(1))) == "top level must be a map, got datetime"
    assert rejected(pack(wire(STATE) | {"seq": msgpack.ExtType(1, b"")})) == (
        "state.seq: Expected `int`, got `ext`")
    assert rejected(pack(wire(STATE) | {"v": msgpack.ExtType(1, b"")})).startswith(
        "schema version")


# --- rejection: header, fields -------------------------------------------------------------


@pytest.mark.parametrize("version", [0, 1, 2, 4, -1, 2**64 - 1, "3", None, True, 3.0,
                                     b"\x03", [3], {"v": 3}], ids=repr)
def test_other_versions_are_rejected(version):
    assert "schema version" in rejected(pack(wire(STATE) | {"v": version}))


def test_missing_version_is_rejected():
    d = wire(STATE)
    del d["v"]
    assert "schema version None" in rejected(pack(d))


@pytest.mark.parametrize("mtype", ["State", "", "Message", "states", " state", 1, None, True,
                                   b"state", ["state"]], ids=repr)
def test_unknown_types_are_rejected(mtype):
    assert "unknown message type" in rejected(pack(wire(STATE) | {"type": mtype}))


def test_missing_type_is_rejected():
    d = wire(STATE)
    del d["type"]
    assert "unknown message type None" in rejected(pack(d))


def test_a_message_of_another_type_with_these_fields_is_rejected():
    reason = rejected(pack(wire(STATE) | {"type": "clock"}))
    assert reason == "clock: unknown fields ['est_x_m']"  # the first field it reads
    d = wire(EXAMPLES["clock"])
    assert rejected(pack(d | {"type": "state"})) == "state: unknown fields ['horizon_us']"
    d = wire(EXAMPLES["clock"])
    del d["horizon_us"], d["final"], d["payload"], d["payload_tag"]
    assert rejected(pack(d | {"type": "state"})) == "state: missing fields ['est_x_m']"


@pytest.mark.parametrize(("cls", "name"), FIELD_CASES)
def test_missing_field_is_rejected_and_named(cls, name):
    d = wire(EXAMPLES[cls.TYPE])
    del d[name]
    assert rejected(pack(d)) == f"{cls.TYPE}: missing fields [{name!r}]"


@pytest.mark.parametrize("cls", TYPE_CASES)
def test_unknown_extra_field_is_rejected_and_named(cls):
    d = wire(EXAMPLES[cls.TYPE])
    assert "unknown fields ['priority']" in rejected(pack(d | {"priority": 1}))
    assert "unknown fields ['TYPE']" in rejected(pack(d | {"TYPE": cls.TYPE}))
    assert rejected(pack(d | {b"seq": 1})) == (  # bin, not str key
        f"{cls.TYPE} key: Expected `str`, got `bytes`")


def repeat_key(d: dict, key: str, value) -> bytes:
    """A msgpack map of ``d`` followed by a second copy of ``key`` with ``value``."""
    packer = msgpack.Packer(use_bin_type=True)
    out = packer.pack_map_header(len(d) + 1)
    for k, v in [*d.items(), (key, value)]:
        out += packer.pack(k) + packer.pack(v)
    return out


@pytest.mark.parametrize("key", ["v", "type", "seq", "est_x_m"])
def test_repeated_keys_are_rejected(key):
    d = wire(STATE)
    assert "repeats a key" in rejected(repeat_key(d, key, d[key]))  # even with the same value


@pytest.mark.parametrize("key", ["v", "seq", "next_send_us"])
def test_a_missing_key_is_not_made_up_for_by_a_repeated_one(key):
    d = wire(STATE)
    del d[key]
    reason = rejected(repeat_key(d, "sender", d["sender"]))  # as many entries as fields
    assert reason.startswith("schema version None" if key == "v" else "state: missing fields")


def test_repeated_key_in_telemetry_values_is_rejected():
    d = wire(EXAMPLES["telemetry"])
    values = repeat_key({"a": 1.0}, "a", 2.0)
    assert "repeats a key" in rejected(splice(d, "values", values))


def wrong_types(s) -> list:
    """Values of the wrong msgpack type for spec ``s``."""
    common = [None, [], [1.0], {}, {"a": 1.0}]
    match s:
        case mi.FloatType():
            return common + ["1.0", True, False, b"1"]  # bools are not numbers
        case mi.IntType():
            return common + [1.0, 0.5, True, False, "1"]
        case mi.BoolType():
            return common + [0, 1, 1.0, "true"]
        case mi.StrType() | mi.LiteralType():
            return common + [1, 1.5, True, b"global"]  # bin is not str
        case mi.BytesType():
            return common + ["abc", 1, True]
        case mi.DictType():
            return [None, [], [1.0], ["a", 1.0], "x", 1, 1.0, True]
    raise TypeError(s)


def out_of_range(s) -> list:
    """Values of the right type just outside spec ``s``."""
    match s:
        case mi.FloatType(ge=lo, le=hi):
            return [math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)]
        case mi.IntType(ge=lo, le=hi):
            return [lo - 1, hi + 1]
        case mi.LiteralType(values=choices):
            return ["x" * 40, "", choices[0].upper(), choices[0] + " "]
        case mi.StrType(max_length=n):
            return ["x" * (n + 1), "\U0001f697" * (n + 1)]
        case mi.BoolType():
            return []
        case mi.BytesType(min_length=lo, max_length=n):
            return [bytes(n + 1)] + ([bytes(lo - 1)] if lo else [])
        case mi.DictType(max_length=n):
            return [{f"k{i}": 0.0 for i in range(n + 1)}, {"k": 1.0000000000000002e12},
                    {"k": -1.0000000000000002e12}, {"x" * 65: 0.0}, {"": math.nan},
                    {"k": math.inf}, {"k": True}, {"k": "1"}, {"k": None}, {"k": {"a": 1.0}}]
    raise TypeError(s)


@pytest.mark.parametrize(("cls", "name"), FIELD_CASES)
def test_wrong_type_in_each_field_is_rejected_and_named(cls, name):
    d = wire(EXAMPLES[cls.TYPE])
    for bad in wrong_types(spec(cls, name)):
        reason = rejected(pack(d | {name: bad}))
        assert reason.startswith(f"{cls.TYPE}.{name}"), (bad, reason)


@pytest.mark.parametrize(("cls", "name"), FIELD_CASES)
def test_value_just_outside_each_bound_is_rejected_and_named(cls, name):
    d = wire(EXAMPLES[cls.TYPE])
    for bad in out_of_range(spec(cls, name)):
        reason = rejected(pack(d | {name: bad}))
        assert reason.startswith(f"{cls.TYPE}.{name}"), (str(bad)[:40], reason)


@pytest.mark.parametrize(("cls", "name"), FLOAT_CASES)
def test_nan_and_infinities_in_each_float_field_are_rejected(cls, name):
    d = wire(EXAMPLES[cls.TYPE])
    for bad in (math.nan, math.inf, -math.inf):
        for single in (False, True):  # float64 and float32 encodings
            raw = msgpack.packb(d | {name: bad}, use_bin_type=True, use_single_float=single)
            # a bounded float is finite: NaN and ±inf fail a bound (msgspec's wording)
            assert rejected(raw).startswith(f"{cls.TYPE}.{name}: Expected `float` "), bad


def test_reason_for_nan_in_est_x_m_names_the_field():
    reason = rejected(pack(wire(STATE) | {"est_x_m": math.nan}))
    assert reason == "state.est_x_m: Expected `float` >= -10000000.0"
    reason = rejected(pack(wire(STATE) | {"est_speed_mps": 150.5}))
    assert reason == "state.est_speed_mps: Expected `float` <= 150.0"


@pytest.mark.parametrize(("cls", "name"), STR_CASES)
def test_non_printable_characters_are_rejected(cls, name):
    d = wire(EXAMPLES[cls.TYPE])
    for bad in ["a\x00b", "line\nbreak", "\t", "\x7f", "\x1b[31mred", "zero\u200bwidth",
                "\u2028", "\ufeff", "\ue000"]:
        assert rejected(pack(d | {name: bad})).startswith(f"{cls.TYPE}.{name}")
    # a lone surrogate (CESU-8 bytes) is not UTF-8 at all
    raw = splice(d, name, b"\xa3\xed\xa0\x80")
    assert rejected(raw) == "not a valid msgpack message: Invalid UTF-8 encoded string"


def test_bad_telemetry_keys_are_rejected():
    d = wire(EXAMPLES["telemetry"])
    for key, kind in ((1, "int"), (-1, "int"), (1.5, "float"), (True, "bool"), (None, "None"),
                      (b"a", "bytes")):
        assert rejected(pack(d | {"values": {key: 1.0}})) == (
            f"telemetry.values key: Expected `str`, got `{kind}`")
    assert rejected(pack(d | {"values": {"a\nb": 1.0}})) == (
        "telemetry.values key: contains non-printable characters")
    assert rejected(pack(d | {"values": {"k" * 65: 1.0}})) == (
        "telemetry.values key: Expected `str` of length <= 64")
    assert rejected(pack(d | {"values": {"vx": math.nan}})) == (
        "telemetry.values[...]: Expected `float` >= -1000000000000.0")


# --- rejection: size and depth limits ------------------------------------------------------


def test_oversized_buffers_are_rejected_before_parsing():
    assert rejected(bytes(MAX_MESSAGE_BYTES + FRAME_BYTES + 1)) == (
        f"message of {MAX_MESSAGE_BYTES + FRAME_BYTES + 1} bytes exceeds the limit")
    # len() of a memoryview counts items: 8-byte items must not slip past the limit
    big = memoryview(np.zeros(MAX_MESSAGE_BYTES // 8 + 200, dtype=np.float64))
    assert "exceeds the limit" in rejected(big)
    raw = encode(EXAMPLES["clock"])  # and a view of other items reads the same bytes
    view = memoryview(np.frombuffer(raw + bytes(-len(raw) % 8), dtype=np.float64))
    assert "trailing characters" in rejected(view)


def test_payload_over_max_message_bytes_is_rejected():
    d = wire(EXAMPLES["delivery"])
    reason = "delivery.payload: Expected `bytes` of length <= 65536"
    assert rejected(pack(d | {"payload": bytes(MAX_MESSAGE_BYTES + 1)})) == reason
    assert decode(pack(d | {"payload": bytes(MAX_MESSAGE_BYTES)})).payload == bytes(
        MAX_MESSAGE_BYTES)
    with pytest.raises(DecodeError, match=re.escape(reason)):
        encode(replace(EXAMPLES["delivery"], payload=bytes(MAX_MESSAGE_BYTES + 1)))


def test_no_message_but_a_delivery_may_exceed_max_message_bytes():
    # the field limits allow a telemetry map of 256 keys of 64 four-byte characters
    # (68 678 bytes); encode refuses it, and decode refuses anything over MAX_MESSAGE_BYTES
    # that is not a delivery, which the proxy could otherwise not wrap (payload limit)
    fat = Telemetry(sender="vehicle", seq=0, t_send_us=0, channel="c",
                    values={f"{i:03d}" + "\U0001f697" * 61: 1e12 for i in range(256)})
    reason = "telemetry: message of 66118 bytes exceeds the limit of 65536"
    with pytest.raises(DecodeError, match=reason):
        encode(fat)
    assert rejected(pack(wire(fat))) == reason
    ascii_max = replace(fat, values={f"{i:064d}": 1e12 for i in range(256)})
    assert len(encode(ascii_max)) == 19_270 and decode(encode(ascii_max)) == ascii_max


def test_long_strings_maps_and_arrays_are_rejected():
    d = wire(EXAMPLES["event"])
    too_long = "event.text: Expected `str` of length <= 512"
    assert rejected(pack(d | {"text": "x" * 513})) == too_long
    assert rejected(pack(d | {"text": "x" * 4097})) == too_long
    t = wire(EXAMPLES["telemetry"])
    too_many = "telemetry.values: Expected `object` of length <= 256"
    assert rejected(pack(t | {"values": {f"k{i}": 0.0 for i in range(257)}})) == too_many
    assert rejected(pack(t | {"values": {f"k{i}": 0.0 for i in range(513)}})) == too_many
    assert rejected(pack(d | {"text": [0] * 1025})) == "event.text: Expected `str`, got `array`"
    assert "unknown fields" in rejected(pack(d | {"extra": [0] * 5000}))


def nested(depth: int, kind: str) -> bytes:
    """msgpack bytes of ``depth`` nested one-element arrays (or maps) around nil."""
    return (b"\x91" if kind == "array" else b"\x81\xa1k") * depth + b"\xc0"


@pytest.mark.parametrize("kind", ["array", "map"])
@pytest.mark.parametrize("depth", [1, 500, 990, 1000, 1022, 1023, 1024, 5000, 20_000])
def test_deeply_nested_structures_are_rejected_without_blowing_the_stack(depth, kind):
    # depths around Python's recursion limit (1000) once made repr() of the value in a
    # reason text raise RecursionError; beyond 1024 the unpacker stops on its own
    junk = nested(depth, kind)
    rejected(junk)
    s, t = wire(STATE), wire(EXAMPLES["telemetry"])
    for d, key in ((s, "v"), (s, "type"), (s, "seq"), (s, "est_x_m"), (s, "sender"),
                   (s, "unknown"), (t, "values")):
        rejected(splice(d, key, junk))
    rejected(splice(t, "values", b"\x81\xa1k" + junk))


def test_reasons_stay_short_for_huge_values():
    reason = rejected(pack(wire(STATE) | {"v": [[0] * 1000] * 60}))
    assert reason == "schema version <list> not supported (want 3)"
    reason = rejected(pack(wire(STATE) | {"type": "s" * 4000}))
    assert len(reason) < 100


# --- a message built in Python is checked when it is encoded ---------------------------


@pytest.mark.parametrize(("cls", "name"), FIELD_CASES)
def test_encoding_a_message_with_bad_values_raises_decode_error(cls, name):
    """msgspec does not check constraints at construction; encode() refuses what a receiver
    would reject, naming the field, so no node can publish it."""
    s = spec(cls, name)
    bad_values = wrong_types(s) + out_of_range(s)
    if isinstance(s, mi.FloatType | mi.IntType):
        bad_values += [10**5000, -(10**400)]  # beyond msgpack's 64-bit integers
    if isinstance(s, mi.FloatType):
        bad_values += [math.nan, math.inf, -math.inf, np.float32(0.5)]
    if isinstance(s, mi.StrType):
        bad_values += ["\ud800", "a\x00"]
    if isinstance(s, mi.DictType):
        bad_values += [{1: 1.0}, {b"a": 1.0}, {None: 1.0}, {("a",): 1.0}]
    for bad in bad_values:
        m = replace(EXAMPLES[cls.TYPE], **{name: bad})
        with pytest.raises(DecodeError) as info:
            encode(m)
        assert str(info.value).startswith(f"{cls.TYPE}.{name}"), (str(bad)[:40], info.value)


def test_encoding_vehicle_state_with_nan_names_the_field():
    with pytest.raises(DecodeError, match=r"^state\.est_x_m: Expected `float` >= "):
        encode(replace(STATE, est_x_m=math.nan))


def test_a_buffer_of_another_kind_is_encoded_as_bytes():
    m = replace(EXAMPLES["delivery"], payload=bytearray(b"ab"))
    assert decode(encode(m)).payload == b"ab"


# --- only DecodeError escapes decode -------------------------------------------------------


def header(n: int) -> bytes:
    return msgpack.Packer().pack_map_header(n)


FIELD_NAMES = sorted({n for cls in TYPES for n in cls.__struct_fields__} | {"type"})


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(entries=st.lists(st.tuples(st.sampled_from(FIELD_NAMES) | JUNK, JUNK), max_size=25),
       mtype=st.sampled_from(sorted(MESSAGE_TYPES)), extra=st.binary(max_size=40),
       count=st.integers(0, 30))
def test_decode_fuzz_only_decode_error_escapes(entries, mtype, extra, count):
    """Maps of known and junk keys with junk values, a wrong entry count, trailing bytes:
    decode returns a valid message or raises DecodeError, never anything else."""
    body = b"".join(pack(k) + pack(v) for k, v in entries)
    for raw in (header(len(entries) + 2) + pack("type") + pack(mtype) + pack("v") + pack(3)
                + body,
                header(count) + pack("type") + pack(mtype) + body + extra,
                header(len(entries)) + body):
        try:
            back = decode(raw)
        except DecodeError:
            continue
        assert decode(encode(back)) == back


@pytest.mark.parametrize("raw", [
    b"", b"\xc1", b"\x80", b"\x81\xa1v\x03", pack({"v": 3, "type": "clock"}),
    # repeated keys, top level (fixmap, map16) and with trailing bytes
    b"\x83\xa1v\x03\xa1v\x03\xa4type\xa5clock",
    b"\xde\x00\x03\xa1v\x03\xa1v\x03\xa4type\xa5clock",
    b"\x83\xa1v\x03\xa1v\x03\xa4type\xa5clock\x00",
], ids=repr)
def test_edge_cases_are_rejected(raw):
    rejected(raw)


# --- WIRE_FORMAT.md stays in step with the code --------------------------------------------


def test_wire_format_example_hex_decodes_to_the_documented_message():
    doc = WIRE_FORMAT.read_text(encoding="utf-8")
    block = re.search(r"```hex\n(.*?)```", doc, re.S)
    assert block, "WIRE_FORMAT.md has no ```hex block"
    raw = bytes.fromhex("".join(block.group(1).split()))
    assert raw == encode(STATE) and decode(raw) == STATE
    assert msgpack.unpackb(raw) == wire(STATE)
    example = re.search(r"```json\n(.*?)```", doc, re.S)
    assert example and msgpack.unpackb(raw) == __import__("json").loads(example.group(1))


def test_wire_format_documents_every_field_of_every_type():
    doc = WIRE_FORMAT.read_text(encoding="utf-8")
    assert f"MAX_MESSAGE_BYTES = {MAX_MESSAGE_BYTES}" in doc.replace("`", "")
    assert f"schema version {SCHEMA_VERSION}" in doc
    sections = re.split(r"^### ", doc, flags=re.M)
    for cls in TYPES:
        section = next((s for s in sections if s.startswith(f"`{cls.TYPE}`")), None)
        assert section is not None, f"no section for {cls.TYPE}"
        for name in names(cls):
            if name not in COMMON:
                assert f"| `{name}` |" in section, f"{cls.TYPE}.{name} not in its table"


def test_wire_format_tag_example_is_what_an_independent_blake2b_computes():
    """§8's worked example, recomputed with hashlib alone (no common.auth), and the
    reference implementation agrees."""
    import hashlib

    from common.auth import Keyring

    doc = WIRE_FORMAT.read_text(encoding="utf-8")
    row = dict(re.findall(r"^\| (.+?) \| `([0-9a-f]{32,64})` \|$", doc, re.M))
    person = b"srpt-teleop-kdf"

    def kdf(key: bytes, label: str) -> bytes:
        return hashlib.blake2b(label.encode(), key=key, digest_size=32, person=person).digest()

    def mac(key: bytes, data: bytes) -> bytes:
        return hashlib.blake2b(b"\x02r1\x04down" + data, key=key, digest_size=16).digest()

    secret = bytes(range(32))
    body = encode(STATE)
    base, hop_base = kdf(secret, "e2e/down"), kdf(secret, "hop/down")
    e2e = mac(kdf(base, "run/r1"), body)
    hop = mac(kdf(hop_base, "run/r1"), body + e2e)
    assert row["`B[e2e/down]`"] == base.hex()
    assert row["`K[e2e/down]` for `r1`"] == kdf(base, "run/r1").hex()
    assert row["e2e tag of the `state` of §7 on `down`"] == e2e.hex() == STATE_TAG_HEX
    assert row["`B[hop/down]`"] == hop_base.hex()
    assert row["`K[hop/down]` for `r1`"] == kdf(hop_base, "run/r1").hex()
    assert row["hop tag of that `state ‖ e2e`"] == hop.hex()
    ring = Keyring.from_secret(secret)
    sealed = ring.sealer("hop/down", "r1").seal(ring.sealer("e2e/down", "r1").seal(body))
    assert sealed == body + e2e + hop and len(sealed) == 451
