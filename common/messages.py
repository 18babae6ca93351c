"""Typed messages and their msgpack codec (schema version 2).

Every message is a msgpack map with ``"v"`` (schema version), ``"type"`` and the fields of
its dataclass below; every message carries ``sender``, ``seq`` and ``t_send_us`` (the send
time on the sender's clock, integer microseconds). The wire format is documented for
clients in other languages in ``common/WIRE_FORMAT.md``; this module is its reference.

Decoding validates everything — size, msgpack structure, version, type, the exact set of
fields, their types, finiteness and ranges — and raises :class:`DecodeError` with a reason;
it never raises anything else on bad bytes. Nodes count and log rejections.

The delay proxy never rewrites a message: it wraps the original bytes in a
:class:`Delivery` frame that adds the intended delivery time, like a network would.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack

SCHEMA_VERSION = 2
MAX_MESSAGE_BYTES = 65536
"""Largest accepted encoded message, bytes; a delivery frame, which wraps one, may be up to
``FRAME_BYTES`` larger."""
FRAME_BYTES = 1024

_I64 = 2**63 - 1
_T_MAX_US = 2**62
_POS_M = 1e7  # |x|, |y| bound, m: far beyond any track, catches garbage
_SPEED_MPS = 150.0
_ANGLE_RAD = 1e5  # unwrapped yaw may grow, but not without bound
_FORCE_N = 1e6


class DecodeError(ValueError):
    """A message was rejected; ``str(err)`` is the reason."""


def _show(v) -> str:
    """Short, always-computable view of an untrusted value for a reason text.

    ``repr`` of arbitrary decoded data can be huge, can exceed the recursion limit (lists
    nested ~1000 deep) and fails on ints of > 4300 digits, so scalars are shown cut short
    and containers only by type.
    """
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10**24:
        return f"<{v.bit_length()}-bit integer>"
    if v is None or isinstance(v, bool | int | float | str | bytes):
        r = repr(v)
        return r if len(r) <= 40 else r[:37] + "..."
    return f"<{type(v).__name__}>"


# --- field specifications -------------------------------------------------------------
@dataclass(frozen=True)
class _Float:
    lo: float
    hi: float

    def check(self, name, v):
        if isinstance(v, bool) or not isinstance(v, float | int):
            raise DecodeError(f"{name}: expected a number, got {type(v).__name__}")
        if isinstance(v, float) and not math.isfinite(v):
            raise DecodeError(f"{name}: {v!r} is not finite")
        # range before float(): float() of a huge Python int raises OverflowError
        if not self.lo <= v <= self.hi:
            raise DecodeError(f"{name}: {_show(v)} outside [{self.lo}, {self.hi}]")
        return float(v)


@dataclass(frozen=True)
class _Int:
    lo: int
    hi: int

    def check(self, name, v):
        if isinstance(v, bool) or not isinstance(v, int):
            raise DecodeError(f"{name}: expected an integer, got {type(v).__name__}")
        if not self.lo <= v <= self.hi:
            raise DecodeError(f"{name}: {_show(v)} outside [{self.lo}, {self.hi}]")
        return v


@dataclass(frozen=True)
class _Str:
    max_len: int
    choices: tuple[str, ...] = ()

    def check(self, name, v):
        if not isinstance(v, str):
            raise DecodeError(f"{name}: expected a string, got {type(v).__name__}")
        if len(v) > self.max_len:
            raise DecodeError(f"{name}: longer than {self.max_len} characters")
        if self.choices and v not in self.choices:
            raise DecodeError(f"{name}: {v!r} not one of {list(self.choices)}")
        if not v.isprintable():
            raise DecodeError(f"{name}: contains non-printable characters")
        return v


@dataclass(frozen=True)
class _Bool:
    def check(self, name, v):
        if not isinstance(v, bool):
            raise DecodeError(f"{name}: expected a boolean, got {type(v).__name__}")
        return v


@dataclass(frozen=True)
class _Bytes:
    max_len: int

    def check(self, name, v):
        if not isinstance(v, bytes):
            raise DecodeError(f"{name}: expected bytes, got {type(v).__name__}")
        if len(v) > self.max_len:
            raise DecodeError(f"{name}: longer than {self.max_len} bytes")
        return v


@dataclass(frozen=True)
class _ScalarMap:
    max_items: int

    def check(self, name, v):
        if not isinstance(v, dict):
            raise DecodeError(f"{name}: expected a map, got {type(v).__name__}")
        if len(v) > self.max_items:
            raise DecodeError(f"{name}: more than {self.max_items} entries")
        out = {}
        for k, x in v.items():
            if type(k) is str and type(x) is float and len(k) <= 64 and -1e12 <= x <= 1e12:
                out[k] = x  # the common case, checked inline (NaN fails the range test)
                if k.isprintable():
                    continue
            key = _MAP_KEY.check(f"{name} key", k)
            out[key] = _MAP_VALUE.check(f"{name}[{key}]", x)
        return out


_MAP_KEY, _MAP_VALUE = _Str(64), _Float(-1e12, 1e12)


def _f(spec, doc: str = ""):
    return dataclasses.field(metadata={"spec": spec, "doc": doc})


def _fd(default, spec, doc: str = ""):
    """A field with a default (only last in a class: dataclass field order)."""
    return dataclasses.field(default=default, metadata={"spec": spec, "doc": doc})


def _promise():
    """``next_send_us`` of the data messages: a :class:`Clock` promise carried along."""
    return _fd(-1, TIME_US, "virtual clock: the sender's promise, as Clock.next_send_us, "
               "carried by its last message of a step instead of a clock; -1: none")


SENDER = _Str(64)
SEQ = _Int(0, _I64)
TIME_US = _Int(-_T_MAX_US, _T_MAX_US)
POS = _Float(-_POS_M, _POS_M)
ANGLE = _Float(-_ANGLE_RAD, _ANGLE_RAD)
SPEED = _Float(-_SPEED_MPS, _SPEED_MPS)
STEER = _Float(-math.pi / 2, math.pi / 2)
FORCE = _Float(-_FORCE_N, _FORCE_N)


# --- messages ------------------------------------------------------------------------------
_VALIDATORS: dict[type, Callable[[dict], None]] = {}
"""Per message class: a function that checks a dict of its field values in field order,
normalising in place (int → float in float fields, a copy of a map) or raising the
check's :class:`DecodeError`."""


def _validator(cls: type) -> Callable[[dict], None]:
    """Generate the validation function of ``cls`` from its field specs.

    Each field is tested inline for the common valid case — a value the spec's ``check``
    would return unchanged: a float (int) in range in a float (int) field (NaN and ±inf
    fail the range test, a bool is not ``type(v) is int``), a bool in a bool field, a
    printable string of an allowed length (and choice), bytes of an allowed length;
    anything else goes through ``check``, which normalises or raises with the reason, so
    the values kept and the errors raised are those of calling ``check`` on every field.
    """
    ns: dict[str, Any] = {}
    lines = ["def validate(d):"]
    for i, f in enumerate(dataclasses.fields(cls)):
        spec = f.metadata["spec"]
        name, label = repr(f.name), repr(f"{cls.TYPE}.{f.name}")
        ns[f"check{i}"] = spec.check
        if isinstance(spec, _Float | _Int):
            ns[f"lo{i}"], ns[f"hi{i}"] = spec.lo, spec.hi
            tname = "float" if isinstance(spec, _Float) else "int"
            ok = f"type(v) is {tname} and lo{i} <= v <= hi{i}"
        elif isinstance(spec, _Bool):
            ok = "type(v) is bool"
        elif isinstance(spec, _Str):
            ns[f"choices{i}"] = frozenset(spec.choices)
            ok = (f"type(v) is str and len(v) <= {spec.max_len}"
                  + (f" and v in choices{i}" if spec.choices else "") + " and v.isprintable()")
        elif isinstance(spec, _Bytes):
            ok = f"type(v) is bytes and len(v) <= {spec.max_len}"
        else:
            ok = "False"
        lines.append(f"    v = d[{name}]")
        lines.append(f"    if not ({ok}):")
        lines.append(f"        d[{name}] = check{i}({label}, v)")
    exec("\n".join(lines), ns)  # noqa: S102 (code generated from the field specs above)
    return ns["validate"]


@dataclass(frozen=True)
class Message:
    """Fields common to every message."""

    TYPE: ClassVar[str] = ""
    sender: str = _f(SENDER, "node name of the sender")
    seq: int = _f(SEQ, "per-sender, per-stream sequence number, from 0")
    t_send_us: int = _f(TIME_US, "send time on the sender's clock, µs")

    def __post_init__(self):
        cls = type(self)
        validate = _VALIDATORS.get(cls)
        if validate is None:
            validate = _VALIDATORS[cls] = _validator(cls)
        # the normalised values are kept (a frozen dataclass without slots: its __dict__)
        validate(self.__dict__)


@dataclass(frozen=True)
class VehicleState(Message):
    """Downlink, 30 Hz: the vehicle's estimated state, and the actual pose as an oracle.

    ``est_*`` is what the vehicle believes (EKF, or the true state in the actual-state
    modes) in the paper's state order eq. ``states``. ``oracle_*`` is the *actual* pose:
    a simulation oracle standing for the operator's video; the vehicle's controllers never
    read it. ``echo_*`` returns the newest applied uplink message's stamp and how long the
    vehicle held it before this send, so the operator can measure the round trip without
    synchronised clocks.
    """

    TYPE: ClassVar[str] = "state"
    est_x_m: float = _f(POS)
    est_y_m: float = _f(POS)
    est_yaw_rad: float = _f(ANGLE)
    est_speed_mps: float = _f(SPEED)
    est_beta_rad: float = _f(_Float(-math.pi, math.pi))
    est_yaw_rate_radps: float = _f(_Float(-100.0, 100.0))
    est_fy_front_n: float = _f(FORCE)
    est_fy_rear_n: float = _f(FORCE)
    est_steer_rad: float = _f(STEER)
    oracle_x_m: float = _f(POS, "SIMULATION ORACLE: actual CG position x")
    oracle_y_m: float = _f(POS, "SIMULATION ORACLE: actual CG position y")
    oracle_yaw_rad: float = _f(ANGLE, "SIMULATION ORACLE: actual heading")
    oracle_speed_mps: float = _f(SPEED, "SIMULATION ORACLE: actual speed")
    echo_seq: int = _f(_Int(-1, _I64), "seq of the newest applied uplink message, -1: none")
    echo_t_send_us: int = _f(TIME_US, "that message's t_send_us (0 if none)")
    echo_hold_us: int = _f(_Int(0, _T_MAX_US), "time from its arrival to this send, µs")
    safe_stop: bool = _f(_Bool(), "the vehicle is in (or coming to) a safe stop")
    next_send_us: int = _promise()


@dataclass(frozen=True)
class ReferencePose(Message):
    """Uplink, SRPT: a reference pose for the vehicle (SPEC §7).

    ``frame = "global"``: (x, y, yaw) in the track frame, the paper's option.
    ``frame = "relative"``: the pose relative to the vehicle's pose at ``basis_t_us``.
    """

    TYPE: ClassVar[str] = "ref"
    frame: str = _f(_Str(16, ("global", "relative")))
    x_m: float = _f(POS)
    y_m: float = _f(POS)
    yaw_rad: float = _f(ANGLE)
    speed_mps: float = _f(_Float(0.0, _SPEED_MPS), "speed cap V_Ref")
    basis_seq: int = _f(_Int(-1, _I64), "seq of the state message this was decided on")
    basis_t_us: int = _f(TIME_US, "t_send_us of that state message")
    next_send_us: int = _promise()


@dataclass(frozen=True)
class SteerCommand(Message):
    """Uplink, conventional teleoperation: a steer angle and the speed to hold (SPEC §8)."""

    TYPE: ClassVar[str] = "steer"
    steer_rad: float = _f(STEER)
    speed_mps: float = _f(_Float(0.0, _SPEED_MPS), "speed set-point V_Ref")
    basis_seq: int = _f(_Int(-1, _I64))
    basis_t_us: int = _f(TIME_US)
    next_send_us: int = _promise()


@dataclass(frozen=True)
class Clock(Message):
    """Progress promise for conservative synchronisation (virtual clock).

    From a node: it will send nothing more on this stream with ``t_send_us <
    next_send_us`` (only after a step in which it sent no data message: one that it sent
    carries the promise in its own ``next_send_us``). Forwarded by the proxy with
    ``horizon_us`` set: every delivery due before ``horizon_us`` has already been
    forwarded (a carried promise reaches the receiver as a frame's ``horizon_us``, or in a
    clock when no copy is forwarded). ``final``: the stream has ended.
    """

    TYPE: ClassVar[str] = "clock"
    next_send_us: int = _f(TIME_US)
    horizon_us: int = _f(TIME_US, "set by the proxy; -1 from the origin")
    final: bool = _f(_Bool())


@dataclass(frozen=True)
class Telemetry(Message):
    """Side channel for visualisation and recording: named scalars of one channel."""

    TYPE: ClassVar[str] = "telemetry"
    channel: str = _f(_Str(64))
    values: dict = _f(_ScalarMap(256))


@dataclass(frozen=True)
class Event(Message):
    """Something a person should see in a log: watchdog, rejection, fallback, end."""

    TYPE: ClassVar[str] = "event"
    kind: str = _f(_Str(32, ("safe_stop", "resume", "rejected", "fallback", "peer_lost",
                             "peer_back", "end", "info")))
    text: str = _f(_Str(512))


@dataclass(frozen=True)
class Delivery(Message):
    """Proxy frame: an original message's bytes with its intended delivery time.

    ``sender``/``seq``/``t_send_us`` are the proxy's own (seq counts forwarded frames per
    direction, t_send_us is the forwarding time on the proxy's clock).
    """

    TYPE: ClassVar[str] = "delivery"
    t_deliver_us: int = _f(TIME_US, "intended delivery: the sender's t_send_us + delay "
                           "(virtual clock), or the proxy's arrival + delay (wall clock)")
    delay_us: int = _f(_Int(0, _T_MAX_US), "delay the proxy applied")
    copy: int = _f(_Int(0, 16), "0 original, 1.. duplicates")
    payload: bytes = _f(_Bytes(MAX_MESSAGE_BYTES), "the original encoded message")
    horizon_us: int = _fd(-1, TIME_US, "virtual clock: as Clock.horizon_us, for the promise "
                          "the wrapped message carried (on its last copy); -1: none")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (VehicleState, ReferencePose, SteerCommand, Clock, Telemetry, Event, Delivery)
}
_FIELDS = {t: {f.name: f for f in dataclasses.fields(c)} for t, c in MESSAGE_TYPES.items()}
for _cls in MESSAGE_TYPES.values():
    _VALIDATORS.setdefault(_cls, _validator(_cls))
_HAS_MAP = frozenset(c for c in MESSAGE_TYPES.values()
                     if any(isinstance(f.metadata["spec"], _ScalarMap)
                            for f in dataclasses.fields(c)))
"""Message types with a map field (a nested map may repeat a key: strict decoding)."""


_PACKERS = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's packer (a Packer is not thread-safe; making one costs as much as
    packing a small message)."""
    try:
        return _PACKERS.packer
    except AttributeError:
        _PACKERS.packer = msgpack.Packer(use_bin_type=True)
        return _PACKERS.packer


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg`` (a validated dataclass, so always decodable).

    Raises :class:`DecodeError` if the bytes would exceed the size limit (only a telemetry
    map of long non-ASCII keys can), since no receiver would accept them.
    """
    mtype = msg.TYPE
    fields = _FIELDS[mtype]
    values = msg.__dict__
    exact = type(msg) is MESSAGE_TYPES[mtype]
    if exact and len(values) == len(fields):
        # a message's __dict__ holds its fields in field order (set so by __init__ and by
        # decode), which is the order on the wire
        d: dict[str, Any] = {"v": SCHEMA_VERSION, "type": mtype, **values}
    else:
        d = {"v": SCHEMA_VERSION, "type": mtype}
        for name in fields:
            d[name] = getattr(msg, name)
    data = _packer().pack(d)
    if len(data) > _LIMITS[mtype]:
        raise DecodeError(f"{mtype}: {len(data)} bytes encoded exceed the limit of "
                          f"{_size_limit(mtype)}")
    if exact and type(msg) not in _HAS_MAP:  # decode(data) gives an equal message
        _remember(data, msg)
    return data


def _size_limit(mtype: str) -> int:
    return MAX_MESSAGE_BYTES + FRAME_BYTES if mtype == "delivery" else MAX_MESSAGE_BYTES


_LIMITS = {t: _size_limit(t) for t in MESSAGE_TYPES}


def _unique_map(pairs: list[tuple[Any, Any]]) -> dict:
    """A decoded msgpack map; a repeated key is an error (msgpack allows it, and decoders
    disagree on which copy wins, so two receivers could read different messages)."""
    d = dict(pairs)
    if len(d) != len(pairs):
        raise DecodeError("a map repeats a key")
    return d


_UNPACK_LIMITS = dict(raw=False, strict_map_key=True, use_list=True, max_str_len=4096,
                      max_bin_len=MAX_MESSAGE_BYTES, max_array_len=1024, max_map_len=512,
                      max_ext_len=0)
def _map_len(data: bytes) -> int:
    """Entries of the msgpack map at the start of ``data`` (-1: not a map header)."""
    b = data[0]
    if 0x80 <= b <= 0x8F:
        return b & 0x0F
    if b == 0xDE:
        return int.from_bytes(data[1:3], "big")
    if b == 0xDF:
        return int.from_bytes(data[1:5], "big")
    return -1


def _unpack_fast(data: bytes) -> dict | None:
    """The top-level map of ``data`` if msgpack reads one without error and it repeats no
    key, else None.

    Without ``object_pairs_hook`` (a Python call per map) msgpack silently keeps the last
    copy of a repeated key; the map header's entry count tells whether the top-level map
    had one. A nested map may still hide one: :func:`decode` trusts this result only for a
    message whose fields all hold scalars, and only when it is valid.
    """
    try:
        d = msgpack.unpackb(data, **_UNPACK_LIMITS)
    except Exception:  # noqa: BLE001 (the strict unpacking reports it)
        return None
    if type(d) is not dict or len(d) != _map_len(data):
        return None
    return d


def _unpack_strict(data: bytes):
    try:
        return msgpack.unpackb(data, object_pairs_hook=_unique_map, **_UNPACK_LIMITS)
    except DecodeError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError,
            TypeError, OverflowError) as exc:
        detail = "nested too deeply" if isinstance(exc, msgpack.StackError) else str(exc)[:80]
        raise DecodeError(
            f"not a valid msgpack message: {exc.__class__.__name__}: {detail}"
        ) from None


def decode(data: bytes | bytearray | memoryview) -> Message:
    """The message in ``data``; :class:`DecodeError` with a reason if it is not valid."""
    if type(data) is bytes:
        nbytes = len(data)
    else:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
        nbytes = memoryview(data).nbytes  # len() of a memoryview counts items, not bytes
    if nbytes > MAX_MESSAGE_BYTES + FRAME_BYTES:
        raise DecodeError(f"message of {nbytes} bytes exceeds the limit")
    if type(data) is not bytes:
        data = bytes(data)
    # Fast: unpack without the per-map hook; a valid message with scalar fields only is
    # then exactly what the strict unpacking gives. Anything else (invalid, or a map in a
    # field) is decoded again the strict way, which gives the result or the reason.
    msg = _MEMO.get(data)
    if msg is not None:  # the same bytes decoded a moment ago (by the proxy, in-process)
        return msg
    d = _unpack_fast(data) if nbytes else None
    if d is not None:
        try:
            msg = _message(d, nbytes)
        except DecodeError:
            pass
        else:
            cls = type(msg)
            if cls not in _HAS_MAP:
                if cls is not Delivery:  # a frame is decoded once; what it wraps twice
                    _remember(data, msg)
                return msg
    return _message(_unpack_strict(data), nbytes)


_MEMO: dict[bytes, Message] = {}
"""The last few messages encoded or decoded, by their bytes: decoding is a pure function
of the bytes, a message without a map field is immutable, and a validated message decodes
from its encoding to an equal one, so equal bytes may share one. In one process (the
in-memory bus) the proxy decodes the very bytes a node just encoded, and a node the
frames and clocks the proxy just encoded; across processes the memo only misses."""
_MEMO_SIZE = 32


def _remember(data: bytes, msg: Message) -> None:
    memo = _MEMO
    memo[data] = msg
    if len(memo) > _MEMO_SIZE:
        try:  # another thread may be evicting too
            del memo[next(iter(memo))]
        except (KeyError, RuntimeError, StopIteration):
            pass


def _message(d, nbytes: int) -> Message:
    """The message of an unpacked top-level object ``d`` (consumed)."""
    if not isinstance(d, dict):
        raise DecodeError(f"top level must be a map, got {type(d).__name__}")
    version = d.pop("v", None)
    if type(version) is not int or version != SCHEMA_VERSION:  # True == 1 == 1.0 in Python
        raise DecodeError(
            f"schema version {_show(version)} not supported (want {SCHEMA_VERSION})"
        )
    mtype = d.pop("type", None)
    if not isinstance(mtype, str) or mtype not in MESSAGE_TYPES:
        raise DecodeError(f"unknown message type {_show(mtype)}")
    if nbytes > _LIMITS[mtype]:  # else the proxy could not wrap it in a delivery
        raise DecodeError(f"{mtype}: message of {nbytes} bytes exceeds the limit of "
                          f"{_size_limit(mtype)}")
    fields = _FIELDS[mtype]
    if d.keys() != fields.keys():
        missing = [n for n in fields if n not in d]
        if missing:
            raise DecodeError(f"{mtype}: missing fields {missing}")
        extra = [k for k in d if k not in fields]
        raise DecodeError(f"{mtype}: unknown fields {[str(k)[:32] for k in extra]}")
    cls = MESSAGE_TYPES[mtype]
    try:
        # what the dataclass's __init__ and __post_init__ do, without their per-field
        # calls: check the values in field order, then take them in field order
        _VALIDATORS[cls](d)
        msg = object.__new__(cls)
        object.__setattr__(msg, "__dict__", {n: d[n] for n in fields})
        return msg
    except DecodeError:
        raise
    except (TypeError, ValueError) as exc:  # defensive: construction must not leak others
        raise DecodeError(f"{mtype}: {exc}") from None


def field_table() -> list[tuple[str, str, str, str]]:
    """(type, field, spec, doc) rows for the wire-format document."""
    rows = []
    for mtype, fields in _FIELDS.items():
        for name, f in fields.items():
            rows.append((mtype, name, repr(f.metadata["spec"]), f.metadata["doc"]))
    return rows
