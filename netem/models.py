"""Per-direction link model: delay, loss, duplication, reordering and a rate limit.

A :class:`LinkModel` is built from a frozen :class:`LinkConfig` and a seeded
``numpy.random.Generator`` that the caller owns. It holds no clock and does no I/O apart
from reading a delay trace once at construction, so the same config, seed and sequence of
:meth:`LinkModel.transmit` calls give bit-identical delays.

Delay models (SI units, seconds)
--------------------------------
``constant``  value_s.
``gev``       generalised extreme value, shape ξ, loc_s μ, scale_s σ (as scipy's
              ``genextreme`` with c = −ξ), truncated to [low_s, high_s] by redrawing. The paper's
              downlink (SPEC §1) is ξ = 0.29, μ = 0.200 s, σ = 0.009 s in [0.169, 0.300] s.
``uniform``   on [low_s, high_s].
``normal``    mean_s, std_s (jitter), truncated to [low_s, high_s] by redrawing;
              low_s defaults to max(0, mean_s − 4 std_s).
``pareto``    as scipy's ``pareto``, shape b, scale_s, loc_s (minimum loc_s + scale_s),
              optionally truncated like ``gev``.
``trace``     replay of a CSV with a header (``t_send_s,rtt_ms``, see the CICV5G traces):
              the delay of a message sent at t is the sample in force at t (previous-sample
              lookup), t taken modulo the trace period if ``loop``, times one_way_fraction ·
              scale (and 1e-3 for a ``*_ms`` column), plus offset_s. The period is the last
              minus the first sample time plus the median sample gap, so the last sample
              holds for one typical gap; without ``loop`` the last sample holds for ever.

Every truncated model's window is intersected with the distribution's support and with
[0, MAX_DELAY_S] (delays are never negative, nor longer than ten minutes); low_s defaults
to that support minimum. A constant, a trace's samples, high_s and the extra delays of
reordering and duplication above MAX_DELAY_S are refused. A window
holding less than ``MIN_WINDOW_PROB`` of the distribution is rejected at configuration
time, so the redraw loop (at most ``MAX_DRAWS`` tries) cannot realistically fail.
Each random draw is ``dist.ppf(rng.random())``, the inverse CDF of one uniform, with the
closed forms of :mod:`netem.distributions` (scipy is the tests' reference, not a run-time
dependency of the proxy).

Trace paths
-----------
``${SRPT_SHARED_DATA}`` in a path is replaced by the environment variable of that name, or,
when it is unset, by ``<repository>/../shared/data`` (the layout of the work tree and of
CI). ``~`` is expanded. A relative path is taken relative to ``base_dir`` (the folder of the
config file; :func:`netem.presets.link_pair_config` passes it) or, without one, relative
to the working directory. The resolved absolute path is stored in the config, so
``to_dict()`` records the file actually used. A missing file raises FileNotFoundError.

Random draws: one stream per impairment
---------------------------------------
The delay draws come from the generator the caller passes; loss, reorder and duplicate each
from a child of it (``rng.spawn(3)``, in that order: spawning leaves the parent's stream
where it is). Every message makes its draws in each stream, lost or not, so changing one
impairment — its model or its parameters — moves no other impairment's draws: the same
seed gives the same delays with or without loss, and the same losses whatever the delay
model (common random numbers across link presets and sweep points).

* loss: ``bernoulli`` one uniform; ``gilbert_elliott`` two, first the state transition
  (the chain starts in Good and is advanced once per message), then the loss in the new
  state; ``none`` none.
* delay: ``constant`` and ``trace`` none; the others one uniform per try.
* reorder: one uniform if reorder.prob > 0.
* duplicate: one uniform if duplicate.prob > 0.

Then, without randomness: the FIFO bottleneck (if rate.bytes_per_s > 0) drops the message
when its backlog plus the message exceeds queue_limit_bytes, else the message departs at
max(t_send, previous departure) + size / rate; a message lost by the loss model has still
used the bottleneck (it is lost on the link after it). The delivered delay is
(departure − t_send) + propagation delay + reorder.extra_delay_s if reordered; a duplicate
is created after the bottleneck and arrives duplicate.extra_delay_s after the original.
Hence every delivery delay ≥ the delay model's minimum = ``LinkModel.min_delay_s``.

References
----------
E. N. Gilbert, "Capacity of a burst-noise channel", Bell Syst. Tech. J. 39 (1960);
E. O. Elliott, "Estimates of error rates for codes on burst-noise channels", ibid. 42 (1963).
Linux ``tc-netem(8)`` for the set of impairments.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from netem.distributions import Gev, Normal, Pareto, Uniform

MAX_DELAY_S = 600.0
"""The longest delay a link model may give (10 min): longer than any lap's time limit, and
finite, so that the virtual clock's promises (a sender's time plus the least delay) stay
near the run (an operator may run that far ahead of the vehicle's states, and would step
for ever behind a delay of 1e12 s). A truncated model's window ends here at the latest."""
MAX_DRAWS = 1000  #: tries of a truncated delay draw before giving up (RuntimeError)
MIN_WINDOW_PROB = 0.05  #: least probability of a truncation window; 0.95**1000 ≈ 5e-23 failure
_QUEUE_TOL_BYTES = 1e-6  # rounding slack of the backlog computed from times, bytes
SHARED_DATA_VAR = "SRPT_SHARED_DATA"

_DELAY_PARAMS: dict[str, tuple[frozenset[str], frozenset[str]]] = {  # model: (allowed, required)
    "constant": (frozenset({"value_s"}), frozenset({"value_s"})),
    "gev": (frozenset({"shape", "loc_s", "scale_s", "low_s", "high_s"}),
            frozenset({"shape", "loc_s", "scale_s"})),
    "uniform": (frozenset({"low_s", "high_s"}), frozenset({"low_s", "high_s"})),
    "normal": (frozenset({"mean_s", "std_s", "low_s", "high_s"}), frozenset({"mean_s", "std_s"})),
    "pareto": (frozenset({"shape", "scale_s", "loc_s", "low_s", "high_s"}),
               frozenset({"shape", "scale_s"})),
    "trace": (frozenset({"path", "column", "one_way_fraction", "scale", "offset_s", "loop"}),
              frozenset({"path"})),
}
_LOSS_PARAMS: dict[str, tuple[frozenset[str], frozenset[str]]] = {
    "none": (frozenset(), frozenset()),
    "bernoulli": (frozenset({"p"}), frozenset({"p"})),
    "gilbert_elliott": (frozenset({"p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"}),
                        frozenset({"p_good_to_bad", "p_bad_to_good"})),
}
DELAY_MODELS = tuple(_DELAY_PARAMS)
LOSS_MODELS = tuple(_LOSS_PARAMS)


# --- validation helpers ----------------------------------------------------------------


@contextmanager
def _prefix(name: str) -> Iterator[None]:
    """Re-raise a ValueError (or a missing trace's FileNotFoundError) with ``name.`` in
    front, so messages name the full field."""
    try:
        yield
    except (ValueError, FileNotFoundError) as exc:
        raise type(exc)(f"{name}.{exc}" if name else str(exc)) from exc


def _as_dict(d: Any, where: str) -> dict[str, Any]:
    if not isinstance(d, Mapping):
        raise ValueError(f"{where} must be a table, got {type(d).__name__}")
    return dict(d)


def _real(obj: Any, name: str, *, allow_inf: bool = False) -> float | None:
    """Coerce field ``name`` of a frozen dataclass to float; None stays None."""
    v = getattr(obj, name)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{name} must be a number, got {v!r}")
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0)):
        raise ValueError(f"{name} must be finite, got {v!r}")
    object.__setattr__(obj, name, v)
    return v


def _check(ok: bool, name: str, what: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name} must be {what}, got {value!r}")


def _check_params(cfg: Any, kind: str, table: dict) -> frozenset[str]:
    _check(cfg.model in table, "model", f"one of {list(table)}", cfg.model)
    allowed, required = table[cfg.model]
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if f.name in required and v is None:
            raise ValueError(f"{f.name} is required by the {kind} model {cfg.model!r}")
        if f.name != "model" and f.name not in allowed and v != f.default:
            raise ValueError(f"{f.name} is not a parameter of the {kind} model {cfg.model!r}")
    return allowed


def _from_dict(cls: type, d: Any, kind: str = "", table: dict | None = None) -> Any:
    d = _as_dict(d, f"{cls.__name__}.from_dict argument")
    names, what = [f.name for f in fields(cls)], "a known key"
    model = d.get("model", getattr(cls, "model", None))
    if table is not None and model in table:  # name the model's own keys
        names = ["model", *sorted(table[model][0])]
        what = f"a parameter of the {kind} model {model!r}"
    for k in d:
        if k not in names:
            raise ValueError(f"{k} is not {what} (expected one of {names})")
    missing = sorted(table[model][1] - d.keys()) if table is not None and model in table else []
    if missing:  # also one with a default (constant's value_s)
        raise ValueError(f"{missing[0]} is required by the {kind} model {model!r}")
    return cls(**d)


def _trace_header(path: Path) -> list[str]:
    with path.open() as f:
        return [h.strip() for h in f.readline().split(",")]


def _check_columns(header: list[str], column: str, path: Path) -> None:
    for col in ("t_send_s", column):
        if col not in header:
            raise ValueError(f"column {col!r} is not in the header {header} of {path}")


def shared_data_dir() -> Path:
    """``$SRPT_SHARED_DATA`` or, if unset, ``<repository>/../shared/data``."""
    env = os.environ.get(SHARED_DATA_VAR)
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def resolve_trace_path(path: str | Path, base_dir: str | Path | None = None) -> Path:
    """Resolve a trace path as the module docstring says; FileNotFoundError if missing."""
    s = str(path).replace("${" + SHARED_DATA_VAR + "}", str(shared_data_dir()))
    p = Path(s).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = Path(base_dir) / p
    p = p.resolve()
    if not p.is_file():
        raise FileNotFoundError(f"delay trace not found: {p} (configured as {str(path)!r})")
    return p


# --- configuration ---------------------------------------------------------------------


@dataclass(frozen=True)
class DelayConfig:
    """Propagation-delay model of one direction; fields per model in the module docstring.

    Times in s; ``shape`` is ξ (gev) or b (pareto), dimensionless; ``scale`` multiplies
    trace samples; ``path``/``column`` name the trace file and its column (unit by suffix,
    ``_ms`` or ``_s``). Fields that do not belong to ``model`` must keep their defaults.
    """

    model: str = "constant"
    value_s: float | None = 0.0
    shape: float | None = None
    loc_s: float | None = None
    scale_s: float | None = None
    low_s: float | None = None
    high_s: float | None = None
    mean_s: float | None = None
    std_s: float | None = None
    path: str | None = None
    column: str = "rtt_ms"
    one_way_fraction: float = 0.5
    scale: float = 1.0
    offset_s: float = 0.0
    loop: bool = True

    def __post_init__(self) -> None:
        _check_params(self, "delay", _DELAY_PARAMS)
        for name in ("value_s", "shape", "loc_s", "scale_s", "low_s", "mean_s", "std_s",
                     "one_way_fraction", "scale", "offset_s"):
            _real(self, name)
        _real(self, "high_s", allow_inf=True)
        m = self.model
        for name in ("value_s", "high_s"):  # (high_s = inf: the window ends at MAX_DELAY_S)
            v = getattr(self, name)
            if v is not None and math.isfinite(v):
                _check(v <= MAX_DELAY_S, name, f"<= MAX_DELAY_S = {MAX_DELAY_S:g} s", v)
        if m == "constant":
            _check(self.value_s >= 0, "value_s", ">= 0", self.value_s)
        elif m == "trace":
            _check(isinstance(self.path, str | Path) and str(self.path) != "", "path",
                   "a file path", self.path)
            object.__setattr__(self, "path", str(self.path))
            _check(isinstance(self.column, str) and self.column.endswith(("_ms", "_s"))
                   and self.column != "t_send_s", "column",
                   "a column name ending in _ms or _s (not the time axis t_send_s)",
                   self.column)
            _check(0 < self.one_way_fraction <= 1, "one_way_fraction", "in (0, 1]",
                   self.one_way_fraction)
            _check(self.scale > 0, "scale", "> 0", self.scale)
            _check(isinstance(self.loop, bool), "loop", "true or false", self.loop)
        else:
            if self.scale_s is not None:
                _check(self.scale_s > 0, "scale_s", "> 0", self.scale_s)
            if self.std_s is not None:
                _check(self.std_s > 0, "std_s", "> 0", self.std_s)
            if m == "pareto":
                _check(self.shape > 0, "shape", "> 0", self.shape)
            if m == "uniform":
                _check(math.isfinite(self.high_s), "high_s", "finite", self.high_s)
            if self.low_s is not None:
                _check(self.low_s >= 0, "low_s", ">= 0", self.low_s)
            if self.high_s is not None and self.low_s is not None:
                _check(self.high_s > self.low_s, "high_s", f"> low_s = {self.low_s}",
                       self.high_s)
            _, lo, hi, mass = _truncated(self)
            if not (hi > lo and mass >= MIN_WINDOW_PROB):
                raise ValueError(f"low_s, high_s: the window [{lo:g}, {hi:g}] s holds "
                                 f"{mass:.3g} of the distribution (need >= {MIN_WINDOW_PROB})")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base_dir: str | Path | None = None) -> DelayConfig:
        """Build from a TOML table; a trace path is resolved (see module docstring)."""
        d = _as_dict(d, "DelayConfig.from_dict argument")
        if d.get("model") == "trace" and isinstance(d.get("path"), str | Path):
            try:
                d["path"] = str(resolve_trace_path(d["path"], base_dir))
            except FileNotFoundError as exc:
                raise FileNotFoundError(f"path: {exc}") from None
        cfg = _from_dict(cls, d, "delay", _DELAY_PARAMS)
        if cfg.model == "trace":  # read it once now to fail at configuration time, naming the field
            _Trace(cfg)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """TOML-friendly table with the model's own fields only."""
        allowed = _DELAY_PARAMS[self.model][0]
        return {"model": self.model} | {
            f.name: getattr(self, f.name) for f in fields(self)
            if f.name in allowed and getattr(self, f.name) is not None}


@dataclass(frozen=True)
class LossConfig:
    """Loss model: ``none``; ``bernoulli`` with probability p; ``gilbert_elliott`` with
    per-message transition probabilities p_good_to_bad, p_bad_to_good and loss
    probabilities loss_good, loss_bad in each state. All dimensionless, in [0, 1]."""

    model: str = "none"
    p: float | None = None
    p_good_to_bad: float | None = None
    p_bad_to_good: float | None = None
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        _check_params(self, "loss", _LOSS_PARAMS)
        for f in fields(self)[1:]:
            v = _real(self, f.name)
            if v is not None:
                _check(0 <= v <= 1, f.name, "in [0, 1]", v)

    def stationary_loss_rate(self) -> float:
        """Long-run fraction of messages lost.

        Gilbert–Elliott: π_B = p_gb / (p_gb + p_bg), rate = (p_bg·loss_good + p_gb·loss_bad)
        / (p_gb + p_bg); a chain that never moves (p_gb = p_bg = 0) stays in Good.
        """
        if self.model == "none":
            return 0.0
        if self.model == "bernoulli":
            return self.p
        gb, bg = self.p_good_to_bad, self.p_bad_to_good
        if gb + bg == 0:
            return self.loss_good
        return (bg * self.loss_good + gb * self.loss_bad) / (gb + bg)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LossConfig:
        return _from_dict(cls, d, "loss", _LOSS_PARAMS)

    def to_dict(self) -> dict[str, Any]:
        allowed = _LOSS_PARAMS[self.model][0]
        return {"model": self.model} | {
            f.name: getattr(self, f.name) for f in fields(self) if f.name in allowed}


@dataclass(frozen=True)
class DuplicateConfig:
    """With probability ``prob`` a second copy arrives ``extra_delay_s`` (s) after the first."""

    prob: float = 0.0
    extra_delay_s: float = 0.0

    def __post_init__(self) -> None:
        _check(0 <= _real(self, "prob") <= 1, "prob", "in [0, 1]", self.prob)
        _check(0 <= _real(self, "extra_delay_s") <= MAX_DELAY_S, "extra_delay_s",
               f"in [0, MAX_DELAY_S = {MAX_DELAY_S:g}] s", self.extra_delay_s)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DuplicateConfig:
        return _from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return {"prob": self.prob, "extra_delay_s": self.extra_delay_s}


@dataclass(frozen=True)
class ReorderConfig(DuplicateConfig):
    """With probability ``prob`` the message is held ``extra_delay_s`` (s, > 0 when prob >
    0: held for nothing, nothing could overtake it) longer, so that later messages may
    overtake it."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check(self.prob == 0 or self.extra_delay_s > 0, "extra_delay_s",
               "> 0 when prob > 0", self.extra_delay_s)


@dataclass(frozen=True)
class RateConfig:
    """FIFO bottleneck: ``bytes_per_s`` (B/s, 0 = unlimited) and ``queue_limit_bytes`` (B,
    0 = unlimited), the most bytes in the bottleneck including the one being sent."""

    bytes_per_s: float = 0.0
    queue_limit_bytes: int = 0

    def __post_init__(self) -> None:
        _check(_real(self, "bytes_per_s") >= 0, "bytes_per_s", ">= 0", self.bytes_per_s)
        q = self.queue_limit_bytes
        _check(isinstance(q, int) and not isinstance(q, bool) and q >= 0, "queue_limit_bytes",
               "an integer >= 0", q)
        _check(q == 0 or self.bytes_per_s > 0, "queue_limit_bytes", "0 when bytes_per_s = 0",
               q)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RateConfig:
        return _from_dict(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return {"bytes_per_s": self.bytes_per_s, "queue_limit_bytes": self.queue_limit_bytes}


_SUBTABLES = {"delay": DelayConfig, "loss": LossConfig, "duplicate": DuplicateConfig,
              "reorder": ReorderConfig, "rate": RateConfig}


@dataclass(frozen=True)
class LinkConfig:
    """One direction of the link; every part defaults to "no impairment"."""

    delay: DelayConfig = field(default_factory=DelayConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    duplicate: DuplicateConfig = field(default_factory=DuplicateConfig)
    reorder: ReorderConfig = field(default_factory=ReorderConfig)
    rate: RateConfig = field(default_factory=RateConfig)

    def __post_init__(self) -> None:
        for name, cls in _SUBTABLES.items():
            _check(type(getattr(self, name)) is cls, name, f"a {cls.__name__}",
                   getattr(self, name))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base_dir: str | Path | None = None,
                  name: str = "") -> LinkConfig:
        """Build from a TOML table with optional sub-tables delay, loss, duplicate, reorder,
        rate. ValueErrors name the field, prefixed by ``name`` (e.g. "downlink")."""
        with _prefix(name):
            d = _as_dict(d, "LinkConfig.from_dict argument")
            parts: dict[str, Any] = {}
            for key, sub in d.items():
                if key not in _SUBTABLES:
                    raise ValueError(f"{key} is not a link table (expected {list(_SUBTABLES)})")
                if not isinstance(sub, Mapping):
                    raise ValueError(f"{key} must be a table, got {sub!r}")
                with _prefix(key):
                    if key == "delay":
                        parts[key] = DelayConfig.from_dict(sub, base_dir)
                    else:
                        parts[key] = _SUBTABLES[key].from_dict(sub)
            return cls(**parts)

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name).to_dict() for name in _SUBTABLES}


# --- delay samplers --------------------------------------------------------------------


def _truncated(cfg: DelayConfig) -> tuple[Any, float, float, float]:
    """(distribution, window low, window high, probability of the window)."""
    low = 0.0
    if cfg.model == "gev":
        dist = Gev(cfg.shape, cfg.loc_s, cfg.scale_s)
    elif cfg.model == "uniform":
        dist = Uniform(cfg.low_s, cfg.high_s)
    elif cfg.model == "normal":
        dist = Normal(cfg.mean_s, cfg.std_s)
        low = max(0.0, cfg.mean_s - 4.0 * cfg.std_s)
    else:
        dist = Pareto(cfg.shape, cfg.scale_s, cfg.loc_s or 0.0)
    s_lo, s_hi = dist.support()
    lo = max(cfg.low_s if cfg.low_s is not None else low, s_lo, 0.0)
    hi = min(cfg.high_s if cfg.high_s is not None else math.inf, s_hi, MAX_DELAY_S)
    return dist, lo, hi, dist.cdf(hi) - dist.cdf(lo) if hi > lo else 0.0


class _Constant:
    def __init__(self, cfg: DelayConfig) -> None:
        self.min_s = self.value_s = cfg.value_s

    def sample(self, t_send_s: float, rng: np.random.Generator) -> float:
        return self.value_s


class _Truncated:
    """Inverse-CDF draws, redrawn until inside [low, high]; counts the redraws."""

    def __init__(self, cfg: DelayConfig) -> None:
        self.dist, self.min_s, self.max_s, self.window_prob = _truncated(cfg)
        self.ppf = self.dist.ppf
        self.redraws = 0

    def sample(self, t_send_s: float, rng: np.random.Generator) -> float:
        for _ in range(MAX_DRAWS):
            x = self.ppf(rng.random())
            if self.min_s <= x <= self.max_s:
                return x
            self.redraws += 1
        raise RuntimeError(f"no delay in [{self.min_s}, {self.max_s}] s in {MAX_DRAWS} draws")


class _Trace:
    """Previous-sample lookup in a delay trace (see module docstring)."""

    def __init__(self, cfg: DelayConfig) -> None:
        path = resolve_trace_path(cfg.path)
        header = _trace_header(path)
        _check_columns(header, cfg.column, path)
        try:
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
        except ValueError as exc:  # numpy's text names the row and the column
            raise ValueError(f"path: {path}: {exc}") from None
        self.t_s = data[:, header.index("t_send_s")]
        v = data[:, header.index(cfg.column)]
        if len(self.t_s) < 2 or not np.all(np.isfinite(data)) or np.any(np.diff(self.t_s) <= 0):
            raise ValueError(f"path: {path} needs >= 2 finite rows with increasing t_send_s")
        unit = 1e-3 if cfg.column.endswith("_ms") else 1.0
        self.delay_s = v * (cfg.one_way_fraction * cfg.scale * unit) + cfg.offset_s
        self.min_s = float(self.delay_s.min())
        if self.min_s < 0:
            raise ValueError(f"offset_s: the smallest trace delay is {self.min_s} s (< 0)")
        if self.delay_s.max() > MAX_DELAY_S:
            raise ValueError(f"scale, offset_s: the largest trace delay is "
                             f"{self.delay_s.max():g} s (> MAX_DELAY_S = {MAX_DELAY_S:g} s)")
        self.period_s = float(self.t_s[-1] - self.t_s[0] + np.median(np.diff(self.t_s)))
        self.loop = cfg.loop

    def sample(self, t_send_s: float, rng: np.random.Generator) -> float:
        t = t_send_s % self.period_s if self.loop else t_send_s
        i = int(np.searchsorted(self.t_s, self.t_s[0] + t, side="right")) - 1
        return float(self.delay_s[min(max(i, 0), len(self.t_s) - 1)])


# --- the link --------------------------------------------------------------------------


class LinkModel:
    """Seeded model of one link direction; its random streams as the module docstring says.

    Parameters
    ----------
    cfg : the link configuration.
    rng : the generator of the delay draws (owned by the caller); the other impairments
        draw from three children spawned from it (module docstring).

    Attributes
    ----------
    min_delay_s : float
        Lower bound (s) of every delay :meth:`transmit` returns, duplicates, reordering
        and queueing included: the delay model's minimum. Usable as lookahead.
    """

    def __init__(self, cfg: LinkConfig, rng: np.random.Generator) -> None:
        if not isinstance(cfg, LinkConfig):
            raise TypeError(f"cfg must be a LinkConfig, got {type(cfg).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.cfg, self._rng = cfg, rng
        self._loss_rng, self._reorder_rng, self._duplicate_rng = rng.spawn(3)
        kind = {"constant": _Constant, "trace": _Trace}.get(cfg.delay.model, _Truncated)
        self._delay = kind(cfg.delay)
        self.min_delay_s: float = self._delay.min_s
        self._bad = False  # Gilbert–Elliott state; starts in Good
        self._departure_s = -math.inf  # last departure from the bottleneck
        self._counts = dict.fromkeys(
            ("sent", "delivered", "dropped_loss", "dropped_queue", "duplicated", "reordered"), 0)
        self._delays_s: list[float] = []

    def _lost(self) -> bool:
        loss, rng = self.cfg.loss, self._loss_rng
        if loss.model == "none":
            return False
        if loss.model == "bernoulli":
            return rng.random() < loss.p
        u_move, u_loss = rng.random(), rng.random()
        self._bad = u_move >= loss.p_bad_to_good if self._bad else u_move < loss.p_good_to_bad
        return u_loss < (loss.loss_bad if self._bad else loss.loss_good)

    def transmit(self, t_send_s: float, size_bytes: int) -> list[float]:
        """Delays (s) after ``t_send_s`` of the copies of one message that arrive.

        Returns ``[]`` if lost or dropped by the queue, ``[d]`` normally, ``[d, d2]`` when
        duplicated (d2 ≥ d); every delay ≥ ``min_delay_s``.
        """
        if not math.isfinite(t_send_s):
            raise ValueError(f"t_send_s must be finite, got {t_send_s!r}")
        if size_bytes < 0:
            raise ValueError(f"size_bytes must be >= 0, got {size_bytes!r}")
        cfg, n = self.cfg, self._counts
        lost = self._lost()  # each from its own stream (module docstring)
        delay_s = self._delay.sample(t_send_s, self._rng)
        reordered = cfg.reorder.prob > 0 and self._reorder_rng.random() < cfg.reorder.prob
        duplicated = (cfg.duplicate.prob > 0
                      and self._duplicate_rng.random() < cfg.duplicate.prob)
        n["sent"] += 1
        rate = cfg.rate.bytes_per_s
        if rate > 0:
            backlog_bytes = max(0.0, self._departure_s - t_send_s) * rate
            limit = cfg.rate.queue_limit_bytes
            if limit and backlog_bytes + size_bytes > limit + _QUEUE_TOL_BYTES:
                n["dropped_queue"] += 1
                return []
            self._departure_s = max(t_send_s, self._departure_s) + size_bytes / rate
            delay_s = (self._departure_s - t_send_s) + delay_s  # queueing ≥ 0 comes first
        if lost:
            n["dropped_loss"] += 1
            return []
        if reordered:
            delay_s += cfg.reorder.extra_delay_s
            n["reordered"] += 1
        out = [delay_s]
        if duplicated:
            out.append(delay_s + cfg.duplicate.extra_delay_s)
            n["duplicated"] += 1
        n["delivered"] += len(out)
        self._delays_s.extend(out)
        return out

    def stats(self) -> dict[str, Any]:
        """Counters and delay statistics (s) over delivered copies (NaN when none).

        ``redrawn`` counts truncated-delay draws rejected and redrawn.
        """
        a = np.asarray(self._delays_s)
        if a.size:
            p50, p90, p99 = (float(v) for v in np.percentile(a, [50, 90, 99]))
            delay = {"min": float(a.min()), "mean": float(a.mean()), "p50": p50, "p90": p90,
                     "p99": p99, "max": float(a.max())}
        else:
            delay = dict.fromkeys(("min", "mean", "p50", "p90", "p99", "max"), math.nan)
        return {**self._counts, "redrawn": getattr(self._delay, "redraws", 0), "delay_s": delay}
