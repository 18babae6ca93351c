"""The station's settings: where it serves, the access token, the controls' mapping.

One TOML file (``srpt station --station-config FILE``; ``srpt run --operator human`` writes
one into the run folder), loaded through :func:`common.config.build` like every other
configuration, with ``--host``, ``--port`` and ``--token`` on the command line over it.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from common.config import build, read_toml, to_dict, toml_dumps
from operator_side.station.pilot import PilotParams


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address, ``[::1]``, or a name) is this machine's loopback; a
    name other than ``localhost`` may be reachable from elsewhere: not loopback."""
    host = host.strip("[]")
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_wall_clock(clock: str | None) -> None:
    """``ValueError`` unless the run's clock is the wall clock (None: the default, wall):
    a person drives in real time."""
    if clock not in (None, "wall"):
        raise ValueError("the operator station runs on the wall clock only (a person drives "
                         f"in real time), not {clock!r}: use --clock wall (clock = \"wall\" "
                         "in the run's config, for every node of the run)")


_PEDAL = re.compile(r"^(axis|button):(\d{1,2})(:invert)?$")
LOOPBACK_NAMES = ("localhost",)


@dataclass(frozen=True)
class GamepadMapping:
    """Which gamepad controls drive (the W3C Gamepad API's indices; ``standard`` mapping
    by default: left stick, right and left triggers)."""

    steer_axis: int = 0
    """Axis index of the steering (−1 left … +1 right)."""
    steer_invert: bool = False
    """Negate the steering axis (a wheel that reports + left)."""
    throttle: str = "button:7"
    """``button:N`` (an analogue trigger's value) or ``axis:N`` (a pedal's −1 … +1 read as
    0 … 1), ``:invert`` for a pedal that rests at +1."""
    brake: str = "button:6"
    """As ``throttle``."""
    deadzone: float = 0.08
    """Axis values closer to rest than this count as rest (and not as input)."""

    def __post_init__(self) -> None:
        if not 0 <= self.steer_axis < 64:
            raise ValueError(f"station.gamepad.steer_axis must be 0..63, got {self.steer_axis}")
        for name in ("throttle", "brake"):
            if not _PEDAL.match(getattr(self, name)):
                raise ValueError(f"station.gamepad.{name} must be button:N or axis:N"
                                 f"[:invert], got {getattr(self, name)!r}")
        if not 0 <= self.deadzone < 1:
            raise ValueError(f"station.gamepad.deadzone must be in [0, 1), got {self.deadzone}")

    def page(self) -> dict:
        """The mapping as the page reads it."""
        def pedal(text: str) -> dict:
            kind, index, inv = _PEDAL.match(text).groups()
            return {"kind": kind, "index": int(index), "invert": bool(inv)}

        return {"steer_axis": self.steer_axis, "steer_invert": self.steer_invert,
                "throttle": pedal(self.throttle), "brake": pedal(self.brake),
                "deadzone": self.deadzone}


@dataclass(frozen=True)
class KeyboardMapping:
    """The keyboard fallback: arrows or WASD. Left/right move the steering axis while
    held and leave it where it is when released (space centres it); up is the throttle
    (and the dead-man pedal), down the brake."""

    steer_rate_per_s: float = 2.0
    """How fast a held key moves the steering axis, per s (2: centre to full lock in 0.5 s)."""
    centre_rate_per_s: float = 0.0
    """How fast the axis returns to the centre with no key held, per s (0: it stays)."""

    def __post_init__(self) -> None:
        if not 0 < self.steer_rate_per_s <= 100:
            raise ValueError("station.keyboard.steer_rate_per_s must be in (0, 100]")
        if not 0 <= self.centre_rate_per_s <= 100:
            raise ValueError("station.keyboard.centre_rate_per_s must be in [0, 100]")


@dataclass(frozen=True)
class StationConfig:
    """Everything ``srpt station`` needs besides the run's configuration."""

    host: str = "127.0.0.1"
    """Address the web server binds; anything but loopback requires the access token."""
    port: int = 8765
    """TCP port of the web page (0: any free port)."""
    token: str = ""
    """Access token for an exposed station; empty = a fresh random one per run."""
    pilot: PilotParams = field(default_factory=PilotParams)
    """Dead-man time and the input's scale, table ``[pilot]``."""
    gamepad: GamepadMapping = field(default_factory=GamepadMapping)
    keyboard: KeyboardMapping = field(default_factory=KeyboardMapping)

    def __post_init__(self) -> None:
        if not 0 <= self.port < 65536:
            raise ValueError(f"station.port must be 0..65535, got {self.port}")
        if self.token and not re.fullmatch(r"[A-Za-z0-9_-]{16,128}", self.token):
            raise ValueError("station.token must be 16-128 characters of A-Z a-z 0-9 _ -")

    @property
    def exposed(self) -> bool:
        """Whether the server listens beyond loopback (then the token is required)."""
        return not is_loopback(self.host)

    def resolved(self) -> StationConfig:
        """With the per-run token drawn when exposed and none was given."""
        if self.exposed and not self.token:
            return dataclasses.replace(self, token=secrets.token_urlsafe(24))
        return self

    def url(self) -> str:
        """The page's address (port 0 is only known once bound: see the server's)."""
        return page_url(self.host, self.port, self.token)

    def write(self, path: Path) -> None:
        """As TOML, readable by its owner only (it may hold the token)."""
        path.touch(mode=0o600, exist_ok=True)
        path.chmod(0o600)
        path.write_text(toml_dumps(to_dict(self)))


def page_url(host: str, port: int, token: str) -> str:
    """``http://host:port/`` with ``?token=…`` when there is a token (Jupyter's way)."""
    shown = "127.0.0.1" if host in ("", "0.0.0.0", "::") else host  # noqa: S104
    shown = f"[{shown}]" if ":" in shown else shown
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def load_station_config(path: Path | None = None, **direct) -> StationConfig:
    """Defaults ← the TOML file ← ``direct`` settings that are not None."""
    d = read_toml(path, "station config") if path else {}
    d.update({k: v for k, v in direct.items() if v is not None})
    return build(StationConfig, d, "station")
