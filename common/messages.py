"""Typed messages and their msgpack codec (schema version 3), on msgspec.

Every message is a msgpack map with ``"type"`` (the message type, the msgspec tag),
``"v"`` (schema version) and the fields of its :class:`msgspec.Struct` below; every message
carries ``sender``, ``seq`` and ``t_send_us`` (the send time on the sender's clock, integer
microseconds). The wire format is documented for clients in other languages in
``common/WIRE_FORMAT.md``; this module is its reference.

One strict decoder checks everything: size, msgpack structure, version, type, the exact
set of fields, their types and ranges (the ``msgspec.Meta`` constraints of the field
annotations; a bounded float is finite), plus what msgspec does not express: repeated map
keys and printable strings. :func:`decode` raises :class:`DecodeError` naming the field,
and nothing else, on bad bytes. Nodes count and log rejections.

msgspec does not check constraints when a Struct is constructed in Python, so
:func:`encode` runs its output through the same decoder: whatever it returns is accepted
by every receiver, and a message with a NaN or out-of-range field raises there, before it
can be published.

The delay proxy never rewrites a message: it wraps the original bytes in a
:class:`Delivery` frame that adds the intended delivery time, like a network would.

On the wire (schema 3) every message a node sends is followed by authentication tags
(:mod:`common.auth`): the bytes this module encodes and decodes are the message *body*;
a frame, clock or heartbeat the proxy relays carries an original body in ``payload`` and
its end-to-end tag in ``payload_tag``.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, ClassVar, Literal

import msgspec
from msgspec import Meta

SCHEMA_VERSION = 3
MAX_MESSAGE_BYTES = 65536
"""Largest accepted encoded message, bytes; a delivery frame, which wraps one, may be up to
``FRAME_BYTES`` larger."""
FRAME_BYTES = 1024
TAG_BYTES = 16
"""Length of one authentication tag (:mod:`common.auth`)."""

_I64 = 2**63 - 1
_T_MAX_US = 2**62
_POS_M = 1e7  # |x|, |y| bound, m: far beyond any track, catches garbage
_SPEED_MPS = 150.0
_ANGLE_RAD = 1e5  # unwrapped yaw may grow, but not without bound
_FORCE_N = 1e6


class DecodeError(ValueError):
    """A message was rejected; ``str(err)`` is the reason, naming the field."""


# --- field types: the ranges as msgspec constraints ---------------------------------------
def _float(lo: float, hi: float, doc: str = "") -> Any:
    """A finite float in [lo, hi] (NaN fails a bound, so bounds imply finiteness)."""
    return Annotated[float, Meta(ge=lo, le=hi, description=doc or None)]


def _int(lo: int, hi: int, doc: str = "") -> Any:
    return Annotated[int, Meta(ge=lo, le=hi, description=doc or None)]


def _str(max_len: int, doc: str = "") -> Any:
    """At most ``max_len`` code points; printable is checked by :func:`decode`."""
    return Annotated[str, Meta(max_length=max_len, description=doc or None)]


Sender = _str(64, "node name of the sender")
Seq = _int(0, _I64, "per-sender, per-stream sequence number, increasing (from 0 on the "
           "virtual clock, from the Unix time in µs at the sender's start on the wall clock)")
TimeUs = _int(-_T_MAX_US, _T_MAX_US)
Pos = _float(-_POS_M, _POS_M)
Angle = _float(-_ANGLE_RAD, _ANGLE_RAD)
Speed = _float(-_SPEED_MPS, _SPEED_MPS)
SpeedCap = _float(0.0, _SPEED_MPS)
Steer = _float(-math.pi / 2, math.pi / 2)
Force = _float(-_FORCE_N, _FORCE_N)
BasisSeq = _int(-1, _I64, "seq of the state message this was decided on; -1: none")
Promise = _int(-_T_MAX_US, _T_MAX_US, "virtual clock: the sender's promise, as "
               "Clock.next_send_us, carried by its last message of a step; -1: none")
TelemetryKey = _str(64)
TelemetryValue = _float(-1e12, 1e12)


# --- messages --------------------------------------------------------------------------------
class _MessageMeta(msgspec.StructMeta):
    """Fills the construction defaults of ``__construct_defaults__`` (``v``, the promise
    fields). On the wire every field is required, so they are not msgspec defaults, which
    the decoder would fill in for a missing key."""

    def __call__(cls, **fields):
        return super().__call__(**{**cls.__construct_defaults__, **fields})


class Message(msgspec.Struct, metaclass=_MessageMeta, frozen=True, kw_only=True,
              tag_field="type", forbid_unknown_fields=True):
    """Fields common to every message. Construct with keywords; ``v`` defaults to
    :data:`SCHEMA_VERSION`."""

    TYPE: ClassVar[str] = ""
    __construct_defaults__: ClassVar[dict[str, Any]] = {"v": SCHEMA_VERSION}
    v: Literal[3]  # = SCHEMA_VERSION
    sender: Sender
    seq: Seq
    t_send_us: Annotated[TimeUs, Meta(description="send time on the sender's clock, µs")]


_PROMISE_DEFAULT = {"v": SCHEMA_VERSION, "next_send_us": -1}


class VehicleState(Message, tag="state", kw_only=True):
    """Downlink, 30 Hz: the vehicle's estimated state, and the actual pose as an oracle.

    ``est_*`` is what the vehicle believes (EKF, or the true state in the actual-state
    modes) in the paper's state order eq. ``states``. ``oracle_*`` is the *actual* pose:
    a simulation oracle standing for the operator's video; the vehicle's controllers never
    read it. ``echo_*`` returns the newest applied uplink message's stamp and how long the
    vehicle held it before this send, so the operator can measure the round trip without
    synchronised clocks.
    """

    __construct_defaults__: ClassVar[dict[str, Any]] = _PROMISE_DEFAULT
    est_x_m: Pos
    est_y_m: Pos
    est_yaw_rad: Angle
    est_speed_mps: Speed
    est_beta_rad: _float(-math.pi, math.pi)
    est_yaw_rate_radps: _float(-100.0, 100.0)
    est_fy_front_n: Force
    est_fy_rear_n: Force
    est_steer_rad: Steer
    oracle_x_m: _float(-_POS_M, _POS_M, "SIMULATION ORACLE: actual CG position x")
    oracle_y_m: _float(-_POS_M, _POS_M, "SIMULATION ORACLE: actual CG position y")
    oracle_yaw_rad: _float(-_ANGLE_RAD, _ANGLE_RAD, "SIMULATION ORACLE: actual heading")
    oracle_speed_mps: _float(-_SPEED_MPS, _SPEED_MPS, "SIMULATION ORACLE: actual speed")
    echo_seq: _int(-1, _I64, "seq of the newest applied uplink message, -1: none")
    echo_t_send_us: _int(-_T_MAX_US, _T_MAX_US, "that message's t_send_us (0 if none)")
    echo_hold_us: _int(0, _T_MAX_US, "time from its arrival to this send, µs")
    safe_stop: Annotated[bool, Meta(description="the vehicle is in (or coming to) a safe "
                                                "stop")]
    next_send_us: Promise


class ReferencePose(Message, tag="ref", kw_only=True):
    """Uplink, SRPT: a reference pose for the vehicle (SPEC §7).

    ``frame = "global"``: (x, y, yaw) in the track frame, the paper's option.
    ``frame = "relative"``: the pose relative to the vehicle's pose at ``basis_t_us``.
    """

    __construct_defaults__: ClassVar[dict[str, Any]] = _PROMISE_DEFAULT
    frame: Literal["global", "relative"]
    x_m: Pos
    y_m: Pos
    yaw_rad: Angle
    speed_mps: Annotated[SpeedCap, Meta(description="speed cap V_Ref")]
    basis_seq: BasisSeq
    basis_t_us: _int(-_T_MAX_US, _T_MAX_US, "t_send_us of that state message")
    next_send_us: Promise


class SteerCommand(Message, tag="steer", kw_only=True):
    """Uplink, conventional teleoperation: a steer angle and the speed to hold (SPEC §8)."""

    __construct_defaults__: ClassVar[dict[str, Any]] = _PROMISE_DEFAULT
    steer_rad: Steer
    speed_mps: Annotated[SpeedCap, Meta(description="speed set-point V_Ref")]
    basis_seq: BasisSeq
    basis_t_us: TimeUs
    next_send_us: Promise


class Clock(Message, tag="clock", kw_only=True):
    """Progress promise for conservative synchronisation (virtual clock).

    From a node: it will send nothing more on this stream with ``t_send_us <
    next_send_us`` (only after a step in which it sent no data message: one that it sent
    carries the promise in its own ``next_send_us``). Forwarded by the proxy with
    ``horizon_us`` set: every delivery due before ``horizon_us`` has already been
    forwarded (a carried promise reaches the receiver as a frame's ``horizon_us``, or in a
    clock when no copy is forwarded). ``final``: the stream has ended. The proxy's clock
    carries, in ``payload``, the origin's sealed message that made the promise, so that
    the receiver takes promises and ends only from the stream's owner.
    """

    __construct_defaults__: ClassVar[dict[str, Any]] = {"v": SCHEMA_VERSION, "payload": b"",
                                                        "payload_tag": b""}
    next_send_us: TimeUs
    horizon_us: _int(-_T_MAX_US, _T_MAX_US, "set by the proxy; -1 from the origin")
    final: bool
    payload: Annotated[bytes, Meta(max_length=MAX_MESSAGE_BYTES,
                                   description="from the proxy: the origin's encoded message "
                                   "(clock or data) whose promise this forwards; empty from "
                                   "the origin")]
    payload_tag: Annotated[bytes, Meta(max_length=TAG_BYTES, description="from the proxy: "
                                       "the end-to-end tag of payload; empty from the origin")]


class Heartbeat(Message, tag="heartbeat", kw_only=True):
    """Authenticated sign of life, a few times a second on its own stream (wall time).

    From a node: ``payload`` empty. The proxy relays a node's heartbeat (with its
    end-to-end tag) in ``payload`` of its own, and sends its own with it empty. A peer is
    alive while its liveliness token is there *and* its heartbeats keep arriving.
    """

    __construct_defaults__: ClassVar[dict[str, Any]] = {"v": SCHEMA_VERSION, "payload": b"",
                                                        "payload_tag": b""}
    payload: Annotated[bytes, Meta(max_length=1024, description="from the proxy: the "
                                   "relayed node's encoded heartbeat; else empty")]
    payload_tag: Annotated[bytes, Meta(max_length=TAG_BYTES, description="from the proxy: "
                                       "the end-to-end tag of payload; else empty")]


class Telemetry(Message, tag="telemetry", kw_only=True):
    """Side channel for visualisation and recording: named scalars of one channel."""

    channel: _str(64)
    values: Annotated[dict[TelemetryKey, TelemetryValue], Meta(max_length=256)]


class Event(Message, tag="event", kw_only=True):
    """Something a person should see in a log: watchdog, rejection, fallback, end."""

    kind: Literal["safe_stop", "resume", "rejected", "fallback", "peer_lost", "peer_back",
                  "end", "info"]
    text: _str(512)


class Delivery(Message, tag="delivery", kw_only=True):
    """Proxy frame: an original message's bytes with its intended delivery time.

    ``sender``/``seq``/``t_send_us`` are the proxy's own (seq counts forwarded frames per
    direction, t_send_us is the forwarding time on the proxy's clock).
    """

    __construct_defaults__: ClassVar[dict[str, Any]] = {"v": SCHEMA_VERSION,
                                                        "horizon_us": -1}
    t_deliver_us: _int(-_T_MAX_US, _T_MAX_US, "intended delivery: the sender's t_send_us + "
                       "delay (virtual clock), or the proxy's arrival + delay (wall clock)")
    delay_us: _int(0, _T_MAX_US, "delay the proxy applied")
    copy: _int(0, 16, "0 original, 1.. duplicates")
    payload: Annotated[bytes, Meta(max_length=MAX_MESSAGE_BYTES,
                                   description="the original encoded message")]
    payload_tag: Annotated[bytes, Meta(min_length=TAG_BYTES, max_length=TAG_BYTES,
                                       description="its end-to-end tag, as the sender "
                                       "sealed it")]
    horizon_us: _int(-_T_MAX_US, _T_MAX_US, "virtual clock: as Clock.horizon_us, for the "
                     "promise the wrapped message carried (on its last copy); -1: none")


MESSAGE_TYPES: dict[str, type[Message]] = {}
for _cls in (VehicleState, ReferencePose, SteerCommand, Clock, Telemetry, Event, Delivery,
             Heartbeat):
    _cls.TYPE = _cls.__struct_config__.tag
    MESSAGE_TYPES[_cls.TYPE] = _cls

_ENTRIES = {cls: len(cls.__struct_fields__) + 1 for cls in MESSAGE_TYPES.values()}
"""Map entries of a message of each type on the wire: its fields and the tag."""
_PRINTABLE = {cls: tuple(n for n in ("sender", "channel", "text") if n in cls.__struct_fields__)
              for cls in MESSAGE_TYPES.values()}
"""The free-text fields of each type, which must be printable (choices are, by listing)."""


# --- the codec -------------------------------------------------------------------------------
def _enc_hook(obj):
    """numpy's float64 (a float subclass) is a float; anything else msgspec cannot encode
    is an error (numpy's float32 and int64 among them, as bools are not numbers)."""
    if isinstance(obj, float):
        return float(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_DECODER = msgspec.msgpack.Decoder(
    VehicleState | ReferencePose | SteerCommand | Clock | Telemetry | Event | Delivery
    | Heartbeat)
_FIELDS_RAW = msgspec.msgpack.Decoder(dict[str, msgspec.Raw])


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg``, checked by :func:`decode`, so every receiver accepts them.

    Raises :class:`DecodeError` naming the field if ``msg`` holds a value no receiver would
    accept (NaN, out of range, wrong type) or the bytes exceed the size limit.
    """
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, OverflowError) as exc:
        raise DecodeError(_unencodable(msg, exc)) from None
    decode(data)
    return data


def _unencodable(msg: Message, exc: Exception) -> str:
    """The reason ``msg`` cannot be encoded, naming the first field that cannot."""
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        try:
            _ENCODER.encode(value)
        except (TypeError, ValueError, OverflowError) as err:
            return f"{msg.TYPE}.{name}: {_show(value)}: {err}"
    return f"{msg.TYPE}: {exc}"


def _map_len(data) -> int:
    """Entries of the msgpack map at the start of ``data`` (-1: not a map header)."""
    b = data[0]
    if 0x80 <= b <= 0x8F:
        return b & 0x0F
    if b == 0xDE:
        return data[1] << 8 | data[2]
    if b == 0xDF:
        return int.from_bytes(data[1:5], "big")
    return -1


def decode(data: bytes | bytearray | memoryview) -> Message:
    """The message in ``data``; :class:`DecodeError` with a reason if it is not valid."""
    if type(data) is not bytes:
        try:
            size = memoryview(data).nbytes  # len() of a memoryview counts items, not bytes
        except TypeError:
            raise DecodeError(f"payload must be bytes, got {type(data).__name__}") from None
        if size > MAX_MESSAGE_BYTES + FRAME_BYTES:  # checked before copying
            raise DecodeError(f"message of {size} bytes exceeds the limit")
        data = bytes(data)  # the raw bytes of any buffer (a view of floats indexes floats)
    nbytes = len(data)
    if nbytes > MAX_MESSAGE_BYTES + FRAME_BYTES:
        raise DecodeError(f"message of {nbytes} bytes exceeds the limit")
    try:
        msg = _DECODER.decode(data)
    except msgspec.DecodeError as exc:  # ValidationError included
        raise DecodeError(_reason(data, exc)) from None
    except RecursionError:  # msgspec skips an unknown value recursively
        raise DecodeError("not a valid msgpack message: nested too deeply") from None
    cls = type(msg)
    if nbytes > MAX_MESSAGE_BYTES and cls is not Delivery and cls is not Clock:  # else no
        # frame could wrap it (a proxy's clock may carry a maximal data message)
        raise DecodeError(f"{msg.TYPE}: message of {nbytes} bytes exceeds the limit of "
                          f"{MAX_MESSAGE_BYTES}")
    # msgspec keeps the last copy of a repeated key; every field is required and none
    # unknown, so more entries than fields means a repeat (decoders disagree on which copy
    # wins, so two receivers could read different messages)
    if _map_len(data) != _ENTRIES[cls]:
        raise DecodeError(f"{msg.TYPE}: a map repeats a key")
    for name in _PRINTABLE[cls]:
        if not getattr(msg, name).isprintable():
            raise DecodeError(f"{msg.TYPE}.{name}: contains non-printable characters")
    if cls is Telemetry:
        _check_values(msg, data)
    return msg


def _check_values(msg: Telemetry, data) -> None:
    """Telemetry's map field: printable keys, none repeated."""
    for key in msg.values:
        if not key.isprintable():
            raise DecodeError("telemetry.values key: contains non-printable characters")
    if _map_len(memoryview(_FIELDS_RAW.decode(data)["values"])) != len(msg.values):
        raise DecodeError("telemetry.values: a map repeats a key")


# --- reasons ---------------------------------------------------------------------------------
_ERROR = re.compile(r"(?P<what>.*?)(?: - at (?P<key>`key` in )?`(?P<path>\$[^`]*)`)?", re.S)


def _show(v) -> str:
    """Short, always-computable view of an untrusted value for a reason text.

    ``repr`` of arbitrary decoded data can be huge and fails on ints of > 4300 digits, so
    scalars are shown cut short and containers only by type.
    """
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10**24:
        return f"<{v.bit_length()}-bit integer>"
    if v is None or isinstance(v, bool | int | float | str | bytes):
        r = repr(v)
        return r if len(r) <= 40 else r[:37] + "..."
    return f"<{type(v).__name__}>"


def _reason(data, exc: msgspec.DecodeError) -> str:
    """The reason text for bytes the decoder rejected, in the order of WIRE_FORMAT.md §3:
    msgpack, version, type, then the field msgspec names."""
    text = str(exc)
    if not isinstance(exc, msgspec.ValidationError):
        return f"not a valid msgpack message: {text[:120]}"
    try:  # what the bytes say, read without a schema
        head = msgspec.msgpack.decode(data)
    except msgspec.DecodeError as err:
        return f"not a valid msgpack message: {str(err)[:120]}"
    except TypeError:  # a map key msgpack allows but Python cannot hash (an array)
        return f"a map key is not a string: {text[:120]}"
    except RecursionError:
        return f"nested too deeply: {text[:120]}"
    if not isinstance(head, dict):
        return f"top level must be a map, got {type(head).__name__}"
    version = head.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:  # True == 1 == 1.0 in Python
        return f"schema version {_show(version)} not supported (want {SCHEMA_VERSION})"
    mtype = head.get("type")
    if not isinstance(mtype, str) or mtype not in MESSAGE_TYPES:
        return f"unknown message type {_show(mtype)}"
    m = _ERROR.fullmatch(text)
    what, path = m["what"], m["path"]
    if path is None:
        missing = re.fullmatch(r"Object missing required field `(.*)`", what, re.S)
        if missing:
            return f"{mtype}: missing fields [{missing[1]!r}]"
        unknown = re.fullmatch(r"Object contains unknown field `(.*)`", what, re.S)
        if unknown:
            return f"{mtype}: unknown fields [{unknown[1][:32]!r}]"
        return f"{mtype}: {what[:120]}"
    field = path[2:] if path.startswith("$.") else path[1:]
    if m["key"]:
        return f"{mtype}{'.' if field else ''}{field} key: {what[:120]}"
    return f"{mtype}.{field}: {what[:120]}"


def field_table() -> list[tuple[str, str, str, str]]:
    """(type, field, constraints, doc) rows for the wire-format document."""
    import msgspec.inspect as mi  # noqa: PLC0415 (only for documentation tools)

    rows = []
    for mtype, cls in MESSAGE_TYPES.items():
        for f in mi.type_info(cls).fields:
            t, doc = f.type, ""
            if isinstance(t, mi.Metadata):
                doc = (t.extra_json_schema or {}).get("description", "")
                t = t.type
            rows.append((mtype, f.name, repr(t), doc))
    return rows
