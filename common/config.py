"""Run configuration: one TOML file for every node, ``--set key=value`` overrides.

Every command loads its settings through :func:`load_config`: defaults, then the TOML
file (``--config FILE``), then the overrides, in that order, into frozen dataclasses that
validate themselves; an unknown key or a value of the wrong type is a ``ValueError`` that
names the dotted key. The resolved configuration is written into each run folder
(:func:`to_toml`), so a run can be repeated from its folder alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.keys import check_chunk
from common.lookahead import LookaheadParams

MODES = ("lad", "srpt-actual", "srpt-ekf")
"""Teleoperation modes: ``lad`` — the look-ahead driver sends steer commands (SPEC §8);
``srpt-actual`` — the human model sends reference poses and the vehicle's NMPC drives
through them on the actual states (paper mode (i)); ``srpt-ekf`` — the same on the EKF's
estimate from the noisy minimal sensor set ``noise_set`` (paper modes (ii)-(vi))."""


Q_PAPER_STD = (0.0125, 0.0011, 1.0, 0.3162, 0.3415, 0.0008, 1.0, 1.0, 2e-5)
"""Std devs of the EKF's process noise, paper eq. ``eq processCovariance``, in the order of
the EKF state X = [β, ψ̇, ψ, F_yF, F_yR, V_x, x, y, δ], SI units; Q_k = diag(std²)/10."""
Q_PAPER_DIAG = tuple(s * s / 10.0 for s in Q_PAPER_STD)
"""The paper's Q_k: variances per 1 ms prediction step, X order (eq. ``eq processCovariance``)."""


@dataclass(frozen=True)
class NmpcWeights:
    """Weights of the NMPC's cost (``vehicle_side.nmpc``), each as the tolerated size σ of
    its term (weight 1/σ²). The paper gives none; these are the project's tuning."""

    sigma_speed_mps: float = 0.5
    """Stage: speed above or below V_ref, m/s."""
    sigma_steer_rate_radps: float = 0.35
    """Stage: steer rate δ̇, rad/s."""
    sigma_accel_mps2: float = 1.5
    """Stage: acceleration a, m/s²."""
    sigma_path_m: float = 0.5
    """Stage: lateral distance from the reference pose's heading line, m (what makes the
    controller slow down where the steer-rate limit binds)."""
    sigma_lon_m: float = 1.0
    """Terminal: longitudinal distance from the reference pose, m."""
    sigma_lat_m: float = 0.1
    """Terminal: lateral distance from the reference pose, m."""
    sigma_yaw_rad: float = 0.05
    """Terminal: heading error, rad."""

    def __post_init__(self):
        _positive(self, *(f.name for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class EkfConfig:
    """srpt-ekf: the EKF's tuning (``vehicle_side.ekf``)."""

    q_diag: tuple[float, ...] = Q_PAPER_DIAG
    """Process-noise variances Q_k per 1 ms prediction step, 9 numbers in the order of the
    EKF state [β, ψ̇, ψ, F_yF, F_yR, V_x, x, y, δ], SI units² (default: the paper's, eq.
    ``eq processCovariance``; ``srpt tune-q`` tunes them)."""

    def __post_init__(self):
        q = self.q_diag
        if len(q) != 9 or not all(math.isfinite(v) and v >= 0 for v in q):
            raise ValueError(f"q_diag must be 9 finite variances ≥ 0, got {list(q)!r}")


@dataclass(frozen=True)
class SafetyConfig:
    """Estimator safety (``vehicle_side.safety``), table ``[vehicle.safety]``: an EKF
    divergence monitor that stops the car, and a speed guard on the raw wheel-speed reading.

    The derivations of the defaults (measured on the paper's laps) are in
    ``vehicle_side/safety.py`` and the README's section "Estimator safety"."""

    monitor: bool = True
    """srpt-ekf: stop in lane, for the rest of the run, when the EKF has diverged (the
    windowed NIS or the wheel speed against the estimate is past its gate)."""
    nis_window_s: float = 0.5
    """Window of the NIS gate and of the wheel-speed comparison, s."""
    nis_false_alarm: float = 1e-6
    """α: the probability that the windowed NIS of a filter whose innovations have
    covariance ``nis_inflation`` × S passes the gate, per window."""
    nis_inflation: float = 50.0
    """κ ≥ 1: the innovation covariance tolerated, as a multiple of the filter's own S (1 is
    the textbook consistency test; the paper's noise sets measure up to ~16, see
    vehicle_side.safety)."""
    vx_gap_mps: float = 0.5
    """Wheel speed against the estimate: the tolerated |mean(reading − estimated V_x)| over
    the window, m/s, plus ``vx_gap_rel`` × the mean reading."""
    vx_gap_rel: float = 0.05
    """Relative part of the wheel-speed gate, - (the noise sets' gain error: 5 %)."""
    speed_guard: bool = True
    """Cap the acceleration demand so that the (filtered) wheel-speed reading stays below
    ``wheel_speed_gain_min`` × (``speed_limit_ratio`` − ``speed_guard_margin``) × V_Ref."""
    speed_limit_ratio: float = 1.05
    """Bound on the actual speed the guard keeps, as a multiple of V_Ref, -."""
    speed_guard_margin: float = 0.005
    """Below the bound where the guard aims (filter lag, noise), as a multiple of V_Ref, -."""
    wheel_speed_gain_min: float = 1.0
    """Smallest gain of the wheel-speed reading against the actual speed the guard must
    hold the bound for, -: a reading that reads high (the noise sets' 1.05) only makes the
    guard act earlier; one that reads low needs this below 1 (measured: below ~1.0 the
    guard would bind in normal laps of the 1.05-gain noise sets)."""
    speed_guard_hold_ratio: float = 1.02
    """Once the cap has bound, the guard holds the reading at ``wheel_speed_gain_min`` ×
    this × V_Ref instead, until the demand has stayed below the cap for 0.5 s (hysteresis:
    the noise of a reading held at the limit would carry the car past the bound), -."""
    speed_guard_gain_1ps: float = 8.0
    """Gain of the cap: a ≤ gain × (limit − filtered reading), 1/s."""
    speed_guard_window_s: float = 0.1
    """Moving mean of the wheel-speed readings the guard acts on, s."""

    def __post_init__(self):
        _positive(self, "nis_window_s", "nis_false_alarm", "nis_inflation", "vx_gap_mps",
                  "speed_limit_ratio", "wheel_speed_gain_min", "speed_guard_gain_1ps",
                  "speed_guard_window_s", "speed_guard_hold_ratio")
        _non_negative(self, "vx_gap_rel", "speed_guard_margin")
        for name in ("nis_window_s", "speed_guard_window_s"):
            if getattr(self, name) < 0.01:
                raise ValueError(f"{name} must be ≥ 0.01 s (one 10 ms tick), got "
                                 f"{getattr(self, name)!r}")
        if not self.nis_false_alarm < 0.5:
            raise ValueError(f"nis_false_alarm must be < 0.5, got {self.nis_false_alarm!r}")
        if self.nis_inflation < 1.0:
            raise ValueError(f"nis_inflation must be ≥ 1, got {self.nis_inflation!r}")
        if not 0.5 <= self.wheel_speed_gain_min <= 1.5:
            raise ValueError("wheel_speed_gain_min must be in [0.5, 1.5], got "
                             f"{self.wheel_speed_gain_min!r}")
        if not self.speed_limit_ratio - self.speed_guard_margin > 1.0:
            raise ValueError("speed_limit_ratio − speed_guard_margin must be > 1: the guard "
                             "would hold the car below V_Ref in every lap")
        if not self.speed_guard_hold_ratio <= self.speed_limit_ratio - self.speed_guard_margin:
            raise ValueError("speed_guard_hold_ratio must be ≤ speed_limit_ratio − "
                             "speed_guard_margin (it holds below where the guard engages)")


QP_SOLVERS = ("daqp", "qpoases")
"""The CasADi conic plugins the NMPC can solve its QP with (their options:
:data:`vehicle_side.nmpc.QP_OPTIONS`, which has these keys)."""


@dataclass(frozen=True)
class VehicleNodeConfig:
    """The vehicle node's schedule and safety settings."""

    speed_kph: float = 22.0
    """Speed cap V_Ref, km/h (paper §4)."""
    state_rate_hz: float = 30.0
    """Downlink state publication rate, Hz (SPEC §1: 30 Hz)."""
    watchdog_timeout_s: float = 0.5
    """Safe stop when no valid uplink message arrived for this long, s."""
    safe_stop_decel_mps2: float = 2.0
    """Deceleration of a safe stop, m/s² (≤ 3: paper eq. inputConstraints2)."""
    max_time_s: float = 0.0
    """Simulated time limit, s; 0 = three times the nominal lap time plus 10 s."""
    s_end_m: float = 0.0
    """Arc length at which the run ends, m; 0 = the end of the track."""
    telemetry_rate_hz: float = 10.0
    """Rate of telemetry samples on the side channel, Hz (0 = none)."""
    nmpc_qp_solver: str = "daqp"
    """SRPT: the NMPC's QP solver (daqp or qpoases; see vehicle_side.nmpc)."""
    off_course_m: float = 8.0
    """End the run (not completed) when |ΔY| exceeds this, m: the car has left the road
    and the projection onto the centre line no longer means anything; 0 = never."""
    nmpc: NmpcWeights = field(default_factory=NmpcWeights)
    """SRPT: the NMPC's cost weights, table ``[vehicle.nmpc]``."""
    ekf: EkfConfig = field(default_factory=EkfConfig)
    """srpt-ekf: the EKF's process noise, table ``[vehicle.ekf]``."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    """Estimator safety: divergence monitor and speed guard, table ``[vehicle.safety]``."""

    def __post_init__(self):
        _positive(self, "speed_kph", "state_rate_hz", "watchdog_timeout_s",
                  "safe_stop_decel_mps2")
        if self.safe_stop_decel_mps2 > 3.0:
            raise ValueError("vehicle.safe_stop_decel_mps2 must be ≤ 3 (paper a_min)")
        if self.state_rate_hz > 100.0:
            raise ValueError("vehicle.state_rate_hz must be ≤ 100 (the node's base tick)")
        _non_negative(self, "max_time_s", "s_end_m", "telemetry_rate_hz", "off_course_m")
        if self.nmpc_qp_solver not in QP_SOLVERS:
            raise ValueError(f"vehicle.nmpc_qp_solver must be one of {list(QP_SOLVERS)}, got "
                             f"{self.nmpc_qp_solver!r}")


@dataclass(frozen=True)
class OperatorNodeConfig:
    """The operator node: its rate and the look-ahead driver's gains (SPEC §8)."""

    rate_hz: float = 30.0
    """Decision rate of the operator, Hz (SPEC §1: 30 Hz)."""
    k1_radpm: float = LookaheadParams.k1_radpm
    """Look-ahead driver gain k₁, rad/m (paper §4; default from common.lookahead)."""
    k2_s: float = LookaheadParams.k2_s
    """Look-ahead time k₂, s (paper eq. lookaheadDriverModel2; default from
    common.lookahead)."""
    reference_frame: str = "global"
    """SRPT: send the global reference pose (the paper's choice) or the relative one."""
    horizon_s: float = 1.0
    """SRPT: Δt_Horizon of the human model's look-ahead (paper eq. lookaheaDistance)."""
    round_trip_time_constant_s: float = 0.5
    """SRPT: smoothing of the round-trip estimate from the message stamps, s."""

    def __post_init__(self):
        _positive(self, "rate_hz", "k1_radpm", "k2_s", "horizon_s",
                  "round_trip_time_constant_s")
        if self.reference_frame not in ("global", "relative"):
            raise ValueError("operator.reference_frame must be global or relative")


@dataclass(frozen=True)
class EndpointConfig:
    """Zenoh session of one node: mode, endpoints and (optionally) its own TLS files."""

    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. tls/0.0.0.0:7447."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. tls/PROXY_HOST:7447."""
    mode: str = "peer"
    """Zenoh mode: peer, client or router (which a role may use: :data:`ZENOH_MODES`)."""
    ca: str = ""
    """CA certificate (PEM) that this node's peers' certificates must be signed by;
    empty = ``zenoh.tls_dir``/ca.pem when a TLS directory is given."""
    cert: str = ""
    """This node's certificate (PEM); empty = ``zenoh.tls_dir``/ROLE.pem."""
    key: str = ""
    """Path of this node's private key (PEM, keep it mode 0600; only the path is ever written
    to a run folder); empty = ``zenoh.tls_dir``/ROLE-key.pem."""


ZENOH_MODES = {"proxy": ("peer", "router"), "vehicle": ("peer", "client"),
               "operator": ("peer", "client"), "viewer": ("client", "peer")}
"""Zenoh modes that make sense per role: the proxy is the hub (a router would also route
between peers: the ACL keeps that harmless); the others are its peers or clients."""
_LOOPBACK = "127.0.0.1:7447"


@dataclass(frozen=True)
class ZenohSettings:
    """Zenoh sessions. Defaults: the proxy listens on loopback, the others connect to it.

    Security (``srpt certs init DIR`` makes the files; see common.zenoh_security):
    ``tls_dir = "DIR"`` turns on mTLS for every node with ``DIR/ca.pem``, ``DIR/ROLE.pem``
    and ``DIR/ROLE-key.pem`` (ROLE = vehicle, operator, netem for the proxy, viewer), or
    give each node's files as ``[zenoh.ROLE] ca/cert/key``; endpoints are then ``tls/…``
    (endpoints left at their default become ``tls/127.0.0.1:7447``). ``acl = true`` adds
    access control by certificate name. Files are checked when the node starts (and by
    ``srpt run`` before any node starts), so each host needs only its own role's files.
    """

    proxy: EndpointConfig = field(default_factory=lambda: EndpointConfig(
        listen=(f"tcp/{_LOOPBACK}",)))
    vehicle: EndpointConfig = field(default_factory=lambda: EndpointConfig(
        connect=(f"tcp/{_LOOPBACK}",)))
    operator: EndpointConfig = field(default_factory=lambda: EndpointConfig(
        connect=(f"tcp/{_LOOPBACK}",)))
    viewer: EndpointConfig = field(default_factory=lambda: EndpointConfig(mode="client"))
    """``srpt viz`` and other watchers; no endpoints = the proxy's listen endpoints."""
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    startup_timeout_s: float = 60.0
    """How long a node waits for its peers before giving up, s (a first start on a fresh
    machine compiles the plant and the NMPC, ~7 s; ``srpt run`` compiles before it
    starts the nodes)."""
    tls_dir: str = ""
    """Folder of the mTLS files (``srpt certs init DIR``); empty = no TLS unless a node's
    own files are given."""
    acl: bool = False
    """Access control by role (certificate common name); needs mTLS."""
    json5: dict[str, Any] = field(default_factory=dict)
    """Raw Zenoh settings for every session, {json5 path: value} (e.g.
    ``"transport/link/tx/lease" = 3000``), applied after ours; secrets inline are refused."""
    json5_file: str = ""
    """A Zenoh JSON5 config file every session starts from (ours are inserted over it)."""

    def __post_init__(self):
        from common.zenoh_security import check_endpoint, check_passthrough

        _positive(self, "startup_timeout_s")
        check_passthrough(self.json5, "zenoh.json5")
        if self.acl and not self.tls:
            raise ValueError("zenoh.acl needs mTLS certificates (zenoh.tls_dir, or "
                             "zenoh.ROLE.ca/cert/key): the ACL names nodes by certificate")
        if self.acl and any(p == "access_control" or p.startswith("access_control/")
                            for p in self.json5):
            raise ValueError("zenoh.json5 sets access_control while zenoh.acl = true: "
                             "set zenoh.acl = false to give your own")
        for role, modes in ZENOH_MODES.items():
            ep: EndpointConfig = getattr(self, role)
            where = f"zenoh.{role}"
            if ep.mode not in modes:
                raise ValueError(f"{where}.mode must be {' or '.join(modes)}, not {ep.mode!r}")
            if self.tls:  # default loopback endpoints follow the TLS switch
                swap = {f"tcp/{_LOOPBACK}": f"tls/{_LOOPBACK}"}
                ep = dataclasses.replace(ep, listen=tuple(swap.get(e, e) for e in ep.listen),
                                         connect=tuple(swap.get(e, e) for e in ep.connect))
                object.__setattr__(self, role, ep)
                if role != "viewer":  # all three files named (not yet checked on disk)
                    self.tls_files(role)
            for side in ("listen", "connect"):
                for e in getattr(ep, side):
                    check_endpoint(e, f"{where}.{side}", self.tls)

    @property
    def tls(self) -> bool:
        """mTLS on: a TLS directory or any node's own TLS file is given."""
        nodes = [getattr(self, r) for r in ZENOH_MODES]
        return bool(self.tls_dir) or any(ep.ca or ep.cert or ep.key for ep in nodes)

    def tls_files(self, role: str):
        """:class:`common.zenoh_security.TlsFiles` of ``role`` (proxy, vehicle, operator,
        viewer), None without TLS."""
        from common.zenoh_security import PROXY, tls_files

        ep: EndpointConfig = getattr(self, role)
        try:
            return tls_files(self.tls_dir, PROXY if role == "proxy" else role,
                             ep.ca, ep.cert, ep.key)
        except ValueError as exc:
            raise ValueError(f"zenoh.{exc}") from None

    def check_files(self, roles=("proxy", "vehicle", "operator")) -> None:
        """FileNotFoundError naming the JSON5 file or the TLS files of ``roles`` that are
        missing."""
        if self.json5_file and not Path(self.json5_file).expanduser().is_file():
            raise FileNotFoundError(f"zenoh.json5_file: no such file: {self.json5_file}")
        for role in roles:
            files = self.tls_files(role)
            if files is not None:
                files.check(f"zenoh.{role}")

    def on_loopback(self, port: int) -> ZenohSettings:
        """These settings with the proxy on ``127.0.0.1:port`` and the others connecting."""
        ep = f"{'tls' if self.tls else 'tcp'}/127.0.0.1:{port}"
        return dataclasses.replace(
            self, proxy=dataclasses.replace(self.proxy, listen=(ep,), connect=()),
            vehicle=dataclasses.replace(self.vehicle, listen=(), connect=(ep,)),
            operator=dataclasses.replace(self.operator, listen=(), connect=(ep,)))

    def default_endpoints(self) -> bool:
        """Whether the endpoints are the defaults (``srpt run`` then picks a free port)."""
        return self.on_loopback(7447) == self


@dataclass(frozen=True)
class AuthSettings:
    """Message authentication and freshness (``common.auth``; WIRE_FORMAT.md §8).

    The keys never go into a run file: ``key_file`` names a key file (``srpt keys init``,
    mode 0600), else ``$SRPT_KEYS`` holds one; ``srpt run`` without either makes a fresh
    secret for the run and hands each node its keys through the environment."""

    key_file: str = ""
    """Key file (``srpt keys init PATH``); empty = ``$SRPT_KEYS`` or, for ``srpt run``, a
    secret made for the run."""
    replay_window: int = 1024
    """Sequence numbers a receiver remembers per sender (a message older than the newest by
    this many is rejected; the proxy's reordering must stay within it)."""
    max_future_s: float = 2.0
    """A message stamped later than the receiver's clock plus this is rejected, s (wall
    clock: the hosts' allowed clock skew; virtual: the sender's lead over the receiver's
    known inputs)."""
    max_age_s: float = 30.0
    """A message stamped earlier than the receiver's clock minus this is rejected, s (must
    exceed the link's largest delay plus the skew)."""
    heartbeat_period_s: float = 0.25
    """Each node's (and the proxy's) authenticated heartbeat, every this many seconds of
    wall time."""
    heartbeat_timeout_s: float = 5.0
    """A peer whose heartbeats stopped this long ago is lost, even if a liveliness token
    under its name is still there, s."""

    def __post_init__(self):
        _positive(self, "max_future_s", "max_age_s", "heartbeat_period_s",
                  "heartbeat_timeout_s")
        if not (isinstance(self.replay_window, int) and 16 <= self.replay_window <= 65536):
            raise ValueError(f"auth.replay_window must be 16..65536, got "
                             f"{self.replay_window!r}")
        if self.heartbeat_timeout_s < 2 * self.heartbeat_period_s:
            raise ValueError("auth.heartbeat_timeout_s must be at least twice "
                             "auth.heartbeat_period_s")

    def policy(self):
        """The :class:`common.auth.Policy` of these settings."""
        from common.auth import Policy

        return Policy(replay_window=self.replay_window,
                      max_future_us=round(self.max_future_s * 1e6),
                      max_age_us=round(self.max_age_s * 1e6),
                      heartbeat_period_s=self.heartbeat_period_s,
                      heartbeat_timeout_s=self.heartbeat_timeout_s)


DEFAULT_RUN_ID = "run"
"""The placeholder run id: ``srpt run`` replaces it with a fresh one."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; the same file configures all three nodes."""

    run_id: str = DEFAULT_RUN_ID
    """Namespace of the run's Zenoh keys, the run's keys derive from it, and name of its
    folder; ``srpt run`` makes a fresh one for the default, a node started alone refuses
    it (a run that reuses an id, with the same key file, accepts what was recorded of the
    other)."""
    seed: int = 1
    """Seed of every random generator in the run (netem, sensors)."""
    mode: str = "srpt-actual"
    """Teleoperation mode (:data:`MODES`): srpt-actual (default), srpt-ekf or lad."""
    clock: str = "virtual"
    """virtual (simulated time, deterministic) or wall (real time)."""
    transport: str = "zenoh"
    """zenoh (one process per node) or inprocess (all nodes in one process)."""
    noise_set: int = 1
    """srpt-ekf: the measurement-noise set 1-5 (SPEC §4; 3 and 5 include C_over)."""
    delay: str = "paper"
    """Link preset (none, paper, urban5g, lossy) or a link TOML file (netem.presets)."""
    track: str = ""
    """Track file; empty = the paper's 438 m A-H course."""
    out_dir: str = "runs"
    """Folder under which run folders are created."""
    wall_origin_unix_us: int = 0
    """Wall clock: the Unix time (µs) of the run's t = 0, shared by all nodes so that their
    stamps compare (separate hosts need synchronised clocks, e.g. NTP); 0 = each node's
    own start. ``srpt run --clock wall`` sets it a few seconds ahead."""
    vehicle: VehicleNodeConfig = field(default_factory=VehicleNodeConfig)
    operator: OperatorNodeConfig = field(default_factory=OperatorNodeConfig)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    auth: AuthSettings = field(default_factory=AuthSettings)

    def __post_init__(self):
        check_chunk(self.run_id, "run_id")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, not {self.mode!r}")
        if self.clock not in ("virtual", "wall"):
            raise ValueError(f"clock must be virtual or wall, not {self.clock!r}")
        if self.transport not in ("zenoh", "inprocess"):
            raise ValueError(f"transport must be zenoh or inprocess, not {self.transport!r}")
        if self.noise_set not in (1, 2, 3, 4, 5):
            raise ValueError(f"noise_set must be 1..5, not {self.noise_set!r}")
        if not 0 <= self.wall_origin_unix_us < 2**62:
            raise ValueError("wall_origin_unix_us must be in [0, 2**62)")
        if not 0 <= self.seed < 2**63:
            raise ValueError("seed must be in [0, 2**63)")


# --- generic loading ---------------------------------------------------------------------
def _positive(obj, *names):
    for n in names:
        v = getattr(obj, n)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{n} must be positive and finite, got {v!r}")


def _non_negative(obj, *names):
    for n in names:
        v = getattr(obj, n)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{n} must be ≥ 0 and finite, got {v!r}")


def _coerce(tp, value, key: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{key} must be a table")
        return build(tp, value, key)
    if origin is tuple:
        item = typing.get_args(tp)[0]
        if item is float:
            if not isinstance(value, list | tuple) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                raise ValueError(f"{key} must be a list of numbers, got {value!r}")
            return tuple(float(v) for v in value)
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{key} must be a list of strings")
        return tuple(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{key} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{key} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{key} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{key} must be a string, got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        raise TypeError(f"{key}: union types are not supported in configs")
    return value


def build(cls, d: dict, prefix: str = ""):
    """Instance of dataclass ``cls`` from a (nested) dict; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        where = f" in [{prefix}]" if prefix else ""
        raise ValueError(f"unknown setting(s){where}: {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(names))})")
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name, value in d.items():
        key = f"{prefix}.{name}" if prefix else name
        factory = fields[name].default_factory
        if (isinstance(value, dict) and dataclasses.is_dataclass(hints[name])
                and factory is not dataclasses.MISSING):
            # a partial table keeps the rest of the field's default (e.g. [zenoh.vehicle]
            # mode = "client" keeps the vehicle's default connect endpoint)
            value = {**to_dict(factory()), **value}
        kwargs[name] = _coerce(hints[name], value, key)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{prefix + ': ' if prefix else ''}{exc}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` → (["a", "b"], value); the value is read as TOML, else as a string."""
    if "=" not in text:
        raise ValueError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    path = [p.strip() for p in key.strip().split(".")]
    if not all(path):
        raise ValueError(f"--set: bad key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def merge_override(d: dict, path: list[str], value: Any) -> None:
    node = d
    for p in path[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ValueError(f"--set: {'.'.join(path)}: {p} is not a table")
    node[path[-1]] = value


def read_toml(path: str | Path, what: str = "file") -> dict[str, Any]:
    """The table in a TOML file; FileNotFoundError or ValueError naming the file."""
    p = Path(path).expanduser()
    if p.is_dir():
        raise ValueError(f"{what} {p} is a directory, not a TOML file")
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML: {exc}") from None


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                **direct: Any) -> RunConfig:
    """Defaults ← TOML file ← ``--set`` overrides ← ``direct`` keyword settings."""
    d: dict[str, Any] = read_toml(path, "config file") if path else {}
    for text in overrides:
        merge_override(d, *parse_override(text))
    for key, value in direct.items():
        if value is not None:
            merge_override(d, key.split("."), value)
    return build(RunConfig, d)


def to_dict(cfg) -> dict:
    """Nested plain dict of a config dataclass (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (
            list(v) if isinstance(v, tuple) else v)
    return out


def to_toml(cfg) -> str:
    """TOML text of a config (:func:`toml_dumps` of :func:`to_dict`)."""
    return toml_dumps(to_dict(cfg))


def toml_dumps(d: dict) -> str:
    """TOML text of a nested dict: the project's one TOML writer.

    Scalars first, then one table per nested dict (a table holding only tables gets no
    header of its own). Floats as ``repr`` (exact; ``inf``, ``-inf``, ``nan`` are TOML
    too), lists and tuples as arrays, strings as basic strings; None values are left out.
    ``tomllib.loads`` gives ``d`` back (tuples as lists).
    """
    lines: list[str] = []

    def emit(d: dict, prefix: str):
        scalars = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d.items()
                   if not isinstance(v, dict) and v is not None]
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and (scalars or not tables):
            lines.extend(("", f"[{prefix}]"))
        lines.extend(scalars)
        for k, v in tables.items():
            emit(v, f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k))

    emit(d, "")
    return "\n".join(lines).lstrip() + "\n"


def _toml_key(k: str) -> str:
    if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k):
        return k
    return _toml_value(str(k))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)  # exact; repr(inf) = "inf", repr(nan) = "nan": TOML floats
    if isinstance(v, str):  # a JSON string without \uXXXX surrogates is a TOML basic string
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # inside a list or a raw zenoh.json5 value: an inline table
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} to TOML")
