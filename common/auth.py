"""Message authentication, keys and freshness (schema 3; ``common/WIRE_FORMAT.md`` §8).

Threat model. The vehicle and the operator trust each other and hold the run's end-to-end
keys. The delay proxy is trusted with *timing* only — it is the network: it may delay,
drop, duplicate and reorder — but not with content: it holds no key that lets it make a
message the vehicle or the operator would accept as the other's. Anybody else on the
network is untrusted (may publish, replay, declare tokens).

Every message a node sends on a ``tx`` key is *sealed* twice: ``body || e2e tag || hop
tag``. The end-to-end tag (key ``e2e/<direction>``) is for the receiving end, the hop tag
(key ``hop/<direction>``) for the proxy, which checks it, takes the hop tag off and
forwards ``body || e2e tag`` unchanged inside its own frame, itself sealed with
``proxy/<direction>``. A tag is keyed BLAKE2b (RFC 7693) with a 16-byte digest over the
run id, the stream (the direction) and the bytes before it::

    tag = BLAKE2b-128(key = K, data = u8 len(run) || run || u8 len(stream) || stream || body)

Keyed BLAKE2b is a MAC by design (no HMAC construction needed) and here the cheapest of the
candidates (``srpt bench auth``: ~2 µs per tag against ~4.5 µs for HMAC-SHA256 and 57/180 µs
for an Ed25519 signature/verification in Python); signatures would let the receiver hold
only a public key, which buys nothing when both ends trust each other and the proxy holds
none of the end-to-end keys anyway.

Keys. A *keyring* holds 32-byte base keys by label; a full one (``srpt keys init``) has
:data:`LABELS`, derived from a random secret with :func:`derive`, and each role gets only
its labels (:data:`ROLE_LABELS`; the proxy none of the ``e2e`` ones). Each run derives its
own keys from them, ``derive(base, "run/" + run_id)``, so a message of another run fails
its tag even under the same key file.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

TAG_BYTES = 16
"""Length of one tag, bytes."""
ENV_VAR = "SRPT_KEYS"
"""Environment variable holding a keyring as the text of a key file."""
FORMAT = "srpt-keys"
LABELS = ("e2e/down", "e2e/up", "hop/down", "hop/up", "proxy/down", "proxy/up")
ROLE_LABELS = {
    "vehicle": ("e2e/down", "e2e/up", "hop/down", "proxy/up"),
    "operator": ("e2e/down", "e2e/up", "hop/up", "proxy/down"),
    "netem": ("hop/down", "hop/up", "proxy/down", "proxy/up"),
}
"""The base keys each role holds: the ends seal their direction end to end and for the
proxy, and open the other direction's end-to-end tags and the proxy's frames to them."""
_PERSON = b"srpt-teleop-kdf"


class AuthError(ValueError):
    """A sealed message failed its check; ``reason`` is a short word for counting
    (``tag``, ``replay``, ``duplicate``, ``window``, ``future``, ``old``, ``owner``)."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def untagged(sample: bytes, tags: int) -> bytes:
    """``sample`` without its last ``tags`` tags, *not checked*: for viewers, which hold no
    keys and act on nothing (a ``tx`` sample has 2, an ``rx`` sample 1, telemetry none)."""
    return sample[:-TAG_BYTES * tags] if tags else sample


def derive(parent: bytes, label: str) -> bytes:
    """A 32-byte key for ``label`` from ``parent``: keyed BLAKE2b-256 of the label's UTF-8
    bytes, personalisation ``srpt-teleop-kdf``."""
    return hashlib.blake2b(label.encode(), key=parent, digest_size=32,
                           person=_PERSON).digest()


def _prefix(run_id: str, stream: str) -> bytes:
    r, s = run_id.encode(), stream.encode()
    if len(r) > 255 or len(s) > 255:
        raise ValueError("run id and stream must be at most 255 bytes")
    return bytes([len(r)]) + r + bytes([len(s)]) + s


def tag(key: bytes, run_id: str, stream: str, body: bytes) -> bytes:
    """The tag of ``body`` on ``stream`` of run ``run_id`` under the run key ``key``."""
    return hashlib.blake2b(_prefix(run_id, stream) + body, key=key,
                           digest_size=TAG_BYTES).digest()


class Sealer:
    """Seals and opens one stream under one run key."""

    __slots__ = ("_base", "label")

    def __init__(self, key: bytes, run_id: str, stream: str, label: str = ""):
        # BLAKE2b keyed with ``key`` that has absorbed the stream's prefix: a tag copies
        # this state and hashes the body (the same digest as hashing prefix + body, without
        # the key's block and the prefix per message, nor joining them to the body)
        self._base = hashlib.blake2b(_prefix(run_id, stream), key=key, digest_size=TAG_BYTES)
        self.label = label

    def mac(self, body: bytes) -> bytes:
        """The tag of ``body``."""
        h = self._base.copy()
        h.update(body)
        return h.digest()

    def seal(self, body: bytes) -> bytes:
        """``body`` followed by its tag."""
        h = self._base.copy()
        h.update(body)
        return body + h.digest()

    def check(self, body: bytes, tag_: bytes) -> None:
        """:class:`AuthError` ``tag`` unless ``tag_`` is the tag of ``body``."""
        h = self._base.copy()
        h.update(body)
        if not hmac.compare_digest(h.digest(), tag_):
            raise AuthError("tag", f"bad {self.label} tag")

    def open(self, sealed) -> bytes:
        """The body of ``sealed`` (bytes-like) if its tag is right, else :class:`AuthError`
        ``tag``."""
        if type(sealed) is not bytes:
            sealed = bytes(sealed)
        if len(sealed) <= TAG_BYTES:
            raise AuthError("tag", f"{len(sealed)} bytes: too short for a {self.label} tag")
        body = sealed[:-TAG_BYTES]
        h = self._base.copy()
        h.update(body)
        if not hmac.compare_digest(h.digest(), sealed[-TAG_BYTES:]):
            raise AuthError("tag", f"bad {self.label} tag")
        return body


@dataclass(frozen=True)
class Keyring:
    """Base keys by label (a key file's content); its repr shows the labels only."""

    keys: dict[str, bytes] = field(repr=False)

    def __post_init__(self):
        for label, k in self.keys.items():
            if label not in LABELS:
                raise ValueError(f"unknown key label {label!r} (labels: {', '.join(LABELS)})")
            if not isinstance(k, bytes) or len(k) != 32:
                raise ValueError(f"key {label!r} must be 32 bytes")

    @classmethod
    def from_secret(cls, secret: bytes) -> Keyring:
        """Every label's base key, derived from ``secret`` (≥ 16 bytes)."""
        if len(secret) < 16:
            raise ValueError("the secret must be at least 16 bytes")
        return cls({label: derive(secret, label) for label in LABELS})

    @classmethod
    def generate(cls) -> Keyring:
        """A keyring from a fresh random 32-byte secret (``srpt run``'s ephemeral one)."""
        return cls.from_secret(secrets.token_bytes(32))

    def for_role(self, role: str) -> Keyring:
        """The part of this keyring ``role`` (vehicle, operator, netem) needs."""
        if role not in ROLE_LABELS:
            raise ValueError(f"unknown role {role!r} (roles: {', '.join(ROLE_LABELS)})")
        missing = [lb for lb in ROLE_LABELS[role] if lb not in self.keys]
        if missing:
            raise ValueError(f"the keys lack {missing} for the {role}")
        return Keyring({lb: self.keys[lb] for lb in ROLE_LABELS[role]})

    def sealer(self, label: str, run_id: str) -> Sealer:
        """The sealer of ``label`` (e.g. ``e2e/down``) for run ``run_id``; its stream is
        the direction, the label's last part."""
        base = self.keys.get(label)
        if base is None:
            raise ValueError(f"no {label!r} key here (this keyring has {sorted(self.keys)})")
        return Sealer(derive(base, "run/" + run_id), run_id, label.split("/")[1], label)

    # -- text form (key files, the environment) ---------------------------------------
    def dumps(self) -> str:
        return json.dumps({"format": FORMAT, "version": 1,
                           "keys": {lb: k.hex() for lb, k in sorted(self.keys.items())}},
                          indent=1) + "\n"

    @classmethod
    def loads(cls, text: str, where: str = "keys") -> Keyring:
        try:
            d = json.loads(text)
            if d.get("format") != FORMAT or d.get("version") != 1:
                raise ValueError(f"not an {FORMAT} version 1 document")
            return cls({lb: bytes.fromhex(h) for lb, h in d["keys"].items()})
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{where}: not a valid key file ({exc})") from None

    @classmethod
    def load(cls, path: str | Path) -> Keyring:
        """Read a key file; refuse one that others than its owner may read."""
        path = Path(path).expanduser()
        try:
            st = path.stat()
        except FileNotFoundError:
            raise FileNotFoundError(f"key file {path} not found (make one with "
                                    f"'srpt keys init {path}')") from None
        if st.st_mode & 0o077:
            raise ValueError(f"key file {path} is readable by others (mode "
                             f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 {path}")
        return cls.loads(path.read_text(), str(path))

    def save(self, path: str | Path) -> Path:
        """Write a new key file with mode 0600 (never overwrites)."""
        path = Path(path).expanduser()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.dumps())
        return path

    @classmethod
    def from_env(cls, environ=os.environ) -> Keyring | None:
        text = environ.get(ENV_VAR)
        return None if not text else cls.loads(text, f"${ENV_VAR}")


def find_keyring(key_file: str | Path | None = None, environ=os.environ) -> Keyring | None:
    """The keyring of a node: ``key_file`` if given, else ``$SRPT_KEYS``, else None."""
    if key_file:
        return Keyring.load(key_file)
    return Keyring.from_env(environ)


# --- freshness ------------------------------------------------------------------------------
class ReplayWindow:
    """Sliding anti-replay window over one sender's sequence numbers (RFC 4303 §3.4.3,
    RFC 6347 §4.1.2.6): accepts each ``seq`` once, in any order within ``size`` of the
    highest seen; bit ``i`` of ``bits`` is ``top - i``."""

    __slots__ = ("size", "top", "bits", "_mask")

    def __init__(self, size: int):
        self.size = size
        self._mask = (1 << size) - 1
        self.top = -1
        self.bits = 0

    def check(self, seq: int) -> str | None:
        """Mark ``seq`` seen; None if new, ``"replay"`` if seen before, ``"window"`` if
        older than the window."""
        top = self.top
        if seq > top:
            shift = seq - top
            self.bits = ((self.bits << shift) | 1) & self._mask if shift < self.size else 1
            self.top = seq
            return None
        off = top - seq
        if off >= self.size:
            return "window"
        bit = 1 << off
        if self.bits & bit:
            return "replay"
        self.bits |= bit
        return None


@dataclass(frozen=True)
class Policy:
    """Freshness settings of a receiver (``[auth]`` in the run file, µs here)."""

    replay_window: int = 1024
    max_future_us: int = 2_000_000
    max_age_us: int = 30_000_000
    heartbeat_period_s: float = 0.25
    heartbeat_timeout_s: float = 5.0

    def check_time(self, t_send_us: int, now_us: int) -> None:
        """:class:`AuthError` ``future``/``old`` unless ``t_send_us`` is within
        [now − max_age, now + max_future]."""
        if t_send_us > now_us + self.max_future_us:
            raise AuthError("future", f"sent at {t_send_us} µs, {t_send_us - now_us} µs "
                            "ahead of the receiver")
        if t_send_us < now_us - self.max_age_us:
            raise AuthError("old", f"sent at {t_send_us} µs, {now_us - t_send_us} µs ago")

    def check_beat_time(self, t_send_us: int, now_us: int) -> None:
        """As :meth:`check_time` for a heartbeat, whose age may not pass the heartbeat
        timeout: an older one says nothing of the sender now (a replayed or held-back
        beat would keep a dead peer alive)."""
        if t_send_us < now_us - int(self.heartbeat_timeout_s * 1e6):
            raise AuthError("old", f"heartbeat sent at {t_send_us} µs, "
                            f"{now_us - t_send_us} µs ago")
        self.check_time(t_send_us, now_us)


class Auth:
    """One node's keys for one run and its freshness policy."""

    def __init__(self, keyring: Keyring, run_id: str, policy: Policy = Policy()):
        self.keyring = keyring
        self.run_id = run_id
        self.policy = policy

    def sealer(self, label: str) -> Sealer:
        return self.keyring.sealer(label, self.run_id)

    @classmethod
    def for_tests(cls, run_id: str, role: str | None = None, secret: bytes = b"t" * 32,
                  policy: Policy = Policy()) -> Auth:
        """A node's auth from a fixed secret (tests and benchmarks only)."""
        ring = Keyring.from_secret(secret)
        return cls(ring.for_role(role) if role else ring, run_id, policy)
