"""Sweep specifications: loading, validation and expansion into points.

A sweep spec is a TOML file (or the name of a preset in ``tools/sweeps/``). Every setting
is a dotted key: a run setting of :class:`common.config.RunConfig` (``mode``,
``noise_set``, ``delay``, ``track``, ``vehicle.speed_kph``, ``operator.k1_radpm``, ...) or a
link parameter of one direction, ``downlink.<table>.<field>`` / ``uplink.<table>.<field>``
with the tables of :class:`netem.models.LinkConfig` (``delay``, ``loss``, ``duplicate``,
``reorder``, ``rate``), e.g. ``downlink.delay.loc_s`` or ``downlink.loss.p_good_to_bad``.

::

    name = "example"                  # default: the file's stem
    description = "..."
    seeds = [1, 2, 3]                 # or {start = 1, stop = 10, step = 1}; default [1]

    [base]                            # settings of every point
    delay = "paper"                   # the link the downlink.*/uplink.* keys modify
    vehicle.s_end_m = 187.1

    [[cases]]                         # one axis, one table per value (row form)
    mode = "lad"
    [[cases]]
    mode = "srpt-ekf"
    noise_set = 3

    [grid]                            # one axis per key, all combinations
    "downlink.delay.loc_s" = [0.1, 0.2, 0.3]
    "operator.k1_radpm" = {start = 0.17, stop = 0.30, step = 0.002}   # stop included

    [zip.gev]                         # one axis: equal-length lists that move together
    "downlink.delay.loc_s" = [0.1, 0.2]
    "downlink.delay.high_s" = [0.2, 0.3]

    [random]                          # n samples, crossed with the other axes
    n = 20
    seed = 7                          # numpy.random.default_rng(seed); keys drawn sorted
    "uplink.delay.value_s" = {uniform = [0.02, 0.1]}   # also loguniform, randint, choice

    [select]                          # optional: the best value of one key (srpt sweep-report)
    by = "operator.k1_radpm"
    minimise = ["dy_rms_m", "dy_max_m"]

Points are cases × zips × grid × random samples × seeds, in that order (seeds vary
fastest); an absent axis counts as one empty value. A key may be set by one axis only;
``[base]`` gives defaults that axes override. Link parameters modify the ``delay`` link of
the point (a preset name or a link TOML file); a point that sets ``<dir>.<table>.model``
starts that table afresh (the old model's parameters do not carry over). Relative file
paths (``track``, ``delay``, trace paths) are relative to the spec file's folder.

Every point is validated at load time (its run config and its link pair), so a bad value
is reported before anything runs, naming the point and the key. The point id
(:func:`point_id`) is a hash of the point's resolved settings and of the track and link
files they name: the same settings (and files) give the same id in any spec, which is what
lets a rerun skip finished points; a default spelled out is a setting of its own, and
gives another id than the same point without it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import RunConfig, build, merge_override, read_toml

PRESET_DIR = Path(__file__).resolve().parent / "sweeps"
LINK_DIRECTIONS = ("downlink", "uplink")
LINK_TABLES = ("delay", "loss", "duplicate", "reorder", "rate")
RESERVED = ("run_id", "out_dir", "transport", "zenoh", "wall_origin_unix_us")
"""Run settings the sweep sets itself (run folder, transport, endpoints): not sweepable."""
TOP_KEYS = ("name", "description", "seeds", "base", "cases", "grid", "zip", "random",
            "select")
RANDOM_KINDS = ("uniform", "loguniform", "randint", "choice")
RANGE_KEYS = frozenset({"start", "stop", "step"})
DEFAULT_DELAY = RunConfig().delay


@dataclass(frozen=True)
class RandomSpec:
    """``n`` random samples from ``numpy.random.default_rng(seed)``."""

    n: int
    seed: int
    dists: tuple[tuple[str, str, tuple], ...]
    """(key, kind, arguments) sorted by key: the order of the draws within a sample."""


@dataclass(frozen=True)
class Selection:
    """Pick the value of ``by`` that minimises ``minimise`` (see tools.reports.sweep)."""

    by: str
    minimise: tuple[str, ...]


@dataclass(frozen=True)
class Point:
    """One run of a sweep: its id and its flat settings (dotted key → value)."""

    point_id: str
    settings: dict[str, Any] = field(hash=False)


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep; :meth:`points` expands it."""

    name: str
    description: str
    base: dict[str, Any] = field(hash=False)
    cases: tuple[dict[str, Any], ...] = ()
    zips: tuple[tuple[str, tuple[dict[str, Any], ...]], ...] = ()
    grid: tuple[tuple[str, tuple], ...] = ()
    random: RandomSpec | None = None
    seeds: tuple[int, ...] = (1,)
    select: Selection | None = None
    base_dir: str = "."
    """Folder that relative paths in the spec are relative to."""
    source: str = ""
    """The file the spec was read from ('' for a dict)."""

    @property
    def swept_keys(self) -> tuple[str, ...]:
        """Keys that vary between points, in axis order (seed last)."""
        keys: list[str] = []
        for case in self.cases:
            keys += [k for k in case if k not in keys]
        for _, rows in self.zips:
            keys += [k for k in rows[0] if k not in keys]
        keys += [k for k, _ in self.grid]
        if self.random:
            keys += [k for k, _, _ in self.random.dists]
        return tuple(keys) + ("seed",)

    @property
    def axes(self) -> tuple[tuple[str, ...], ...]:
        """The keys of each axis (a case list or a zip moves its keys together)."""
        out: list[tuple[str, ...]] = []
        if self.cases:
            keys: list[str] = []
            for case in self.cases:
                keys += [k for k in case if k not in keys]
            out.append(tuple(keys))
        out += [tuple(rows[0]) for _, rows in self.zips]
        out += [(k,) for k, _ in self.grid]
        if self.random:
            out += [(k,) for k, _, _ in self.random.dists]
        return tuple(out) + (("seed",),)

    @property
    def setting_keys(self) -> tuple[str, ...]:
        """Every key a point of this spec sets: the base's, then the swept ones."""
        keys = [k for k in ("mode", "noise_set", "delay") if k not in self.swept_keys]
        keys += [k for k in self.base if k not in keys and k not in self.swept_keys]
        return tuple(keys) + self.swept_keys

    def points(self) -> list[Point]:
        """All points, validated, in expansion order; ValueError naming point and key."""
        return list(self._points)

    @functools.cached_property
    def _points(self) -> tuple[Point, ...]:  # ~1 ms a point (link validation): once
        axes: list[list[dict[str, Any]]] = []
        if self.cases:
            axes.append(list(self.cases))
        axes += [list(rows) for _, rows in self.zips]
        axes += [[{key: v} for v in values] for key, values in self.grid]
        if self.random:
            axes.append(random_samples(self.random))
        axes.append([{"seed": s} for s in self.seeds])
        out, seen = [], set()
        for combo in itertools.product(*axes):
            settings = dict(self.base)
            for part in combo:
                settings.update(part)
            settings = normalise(settings, self.base_dir)
            pid = point_id(settings)
            if pid in seen:  # e.g. two random samples alike: run once
                continue
            seen.add(pid)
            out.append(Point(pid, settings))
        return tuple(out)


# --- loading -----------------------------------------------------------------------------
def preset_names() -> list[str]:
    """Names of the sweep presets shipped in ``tools/sweeps/``."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def resolve_spec_path(path_or_name: str | Path) -> Path:
    """A spec file: an existing path, else a preset name; FileNotFoundError otherwise."""
    p = Path(path_or_name).expanduser()
    if p.is_file():
        return p.resolve()
    name = str(path_or_name)
    if "/" not in name and (PRESET_DIR / f"{Path(name).stem}.toml").is_file() and (
            name == Path(name).stem or name.endswith(".toml")):
        return PRESET_DIR / f"{Path(name).stem}.toml"
    raise FileNotFoundError(f"sweep spec not found: {path_or_name} (not a file, nor a preset: "
                            f"{', '.join(preset_names())})")


def load_spec(path_or_name: str | Path) -> SweepSpec:
    """The validated spec in a TOML file or a preset (``k1-tuning``, ``paper-grid``, ...)."""
    path = resolve_spec_path(path_or_name)
    d = read_toml(path, "sweep spec")
    try:
        return parse_spec(d, base_dir=path.parent, default_name=path.stem, source=str(path))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def parse_spec(d: Mapping[str, Any], base_dir: str | Path = ".", default_name: str = "sweep",
               source: str = "") -> SweepSpec:
    """A :class:`SweepSpec` from the table of a spec file; errors name the key."""
    if not isinstance(d, Mapping):
        raise ValueError("a sweep spec must be a table")
    unknown = sorted(set(d) - set(TOP_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)} (known: {', '.join(TOP_KEYS)})")
    name = _string(d.get("name", default_name), "name")
    description = _string(d.get("description", ""), "description")
    base = _settings(d.get("base", {}), "base")
    cases = d.get("cases", [])
    if not isinstance(cases, list) or not all(isinstance(c, Mapping) for c in cases):
        raise ValueError("cases must be an array of tables ([[cases]])")
    cases = tuple(_settings(c, f"cases[{i}]") for i, c in enumerate(cases))
    for i, c in enumerate(cases):
        if c in cases[:i]:
            raise ValueError(f"cases[{i}] is cases[{cases.index(c)}] again")
    case_keys: set[str] = set().union(*(set(c) for c in cases)) if cases else set()
    zips = tuple(_zip(n, t) for n, t in _table(d.get("zip", {}), "zip").items())
    grid = tuple((k, _values(v, f"grid.{k}"))
                 for k, v in _flatten(_table(d.get("grid", {}), "grid"), "",
                                      _range_like).items())
    random = _random(d["random"]) if "random" in d else None
    seeds = tuple(_values(d.get("seeds", [1]), "seeds"))
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int):
            raise ValueError(f"seeds must be integers, got {s!r}")
    owners: dict[str, str] = {}
    for where, keys in ([("cases", case_keys)] + [(f"zip.{n}", set(r[0])) for n, r in zips]
                        + [("grid", {k for k, _ in grid})]
                        + [("random", {k for k, _, _ in random.dists} if random else set())]):
        for k in keys:
            _check_key(k, where)
            if k == "seed":
                raise ValueError(f"{where}: sweep seeds with the top-level seeds list")
            if k in owners:
                raise ValueError(f"{k} is swept by both {owners[k]} and {where}")
            owners[k] = where
    for k in base:
        _check_key(k, "base")
    select = _select(d["select"]) if "select" in d else None
    spec = SweepSpec(name=name, description=description, base=base, cases=cases, zips=zips,
                     grid=grid, random=random, seeds=seeds, select=select,
                     base_dir=str(Path(base_dir).resolve()), source=source)
    if select and select.by not in spec.swept_keys:
        raise ValueError(f"select.by: {select.by} is not a swept key "
                         f"({', '.join(spec.swept_keys)})")
    spec.points()  # validate every point now, before anything runs
    return spec


# --- helpers -----------------------------------------------------------------------------
def _string(v, key: str) -> str:
    if not isinstance(v, str):
        raise ValueError(f"{key} must be a string, got {v!r}")
    return v


def _table(v, key: str) -> dict:
    if not isinstance(v, Mapping):
        raise ValueError(f"{key} must be a table, got {v!r}")
    return dict(v)


def _is_range(v) -> bool:
    return isinstance(v, Mapping) and set(v) == RANGE_KEYS


def _range_like(v) -> bool:
    """A leaf of [grid] or [zip.*]: a range, or a table that tries to be one."""
    return isinstance(v, Mapping) and bool(RANGE_KEYS & set(v))


def _flatten(d: Mapping, prefix: str, is_leaf) -> dict[str, Any]:
    """Nested tables → dotted keys (TOML ``a.b = 1`` and ``"a.b" = 1`` mean the same)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping) and not is_leaf(v):
            out.update(_flatten(v, key, is_leaf))
        else:
            out[key] = v
    return out


def _settings(d, where: str) -> dict[str, Any]:
    flat = _flatten(_table(d, where), "", lambda v: False)
    for k, v in flat.items():
        if isinstance(v, list):
            raise ValueError(f"{where}.{k} is a list: sweep a key in [grid], [zip.*] or "
                             f"[[cases]], and give one value in [base] and [[cases]]")
    return flat


def _check_key(key: str, where: str) -> None:
    top = key.split(".")[0]
    if top in RESERVED:
        raise ValueError(f"{where}.{key}: {top} is set by the sweep itself, not by the spec")
    if top in LINK_DIRECTIONS:
        parts = key.split(".")
        if len(parts) != 3 or parts[1] not in LINK_TABLES:
            raise ValueError(f"{where}.{key}: a link key is <downlink|uplink>.<table>.<field> "
                             f"with a table in {list(LINK_TABLES)}")
        return
    if key == "seed":
        return
    names = {f.name: f for f in dataclasses.fields(RunConfig)}
    if top not in names:
        raise ValueError(f"{where}.{key}: unknown setting (run settings: "
                         f"{', '.join(n for n in names if n not in RESERVED)}; link settings: "
                         f"downlink.*, uplink.*)")


def _range(v: Mapping, key: str) -> list:
    start, stop, step = v["start"], v["stop"], v["step"]
    for n, x in (("start", start), ("stop", stop), ("step", step)):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ValueError(f"{key}.{n} must be a number, got {x!r}")
    if step <= 0 or stop < start:
        raise ValueError(f"{key}: need step > 0 and stop >= start, got {dict(v)}")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n > 100_000:
        raise ValueError(f"{key}: {n} values is too many")
    last = start + (n - 1) * step
    if abs(last - stop) > 1e-9 * max(1.0, abs(stop)):  # the stop is included: on a step
        raise ValueError(f"{key}: stop {stop!r} is not start + a whole number of steps "
                         f"(the last value would be {round(last, 12)!r})")
    if all(isinstance(x, int) for x in (start, stop, step)):
        return [start + i * step for i in range(n)]
    # round away the binary residue of start + i·step (0.17 + 3·0.002 = 0.17600000000000002)
    return [round(start + i * step, 12) for i in range(n)]


def _values(v, key: str) -> tuple:
    if _is_range(v):
        return tuple(_range(v, key))
    if isinstance(v, Mapping) and RANGE_KEYS & set(v):
        raise ValueError(f"{key}: a range needs exactly start, stop and step, got {dict(v)}")
    if not isinstance(v, list) or not v:
        raise ValueError(f"{key} must be a non-empty list or a range {{start, stop, step}}, "
                         f"got {v!r}")
    for i, x in enumerate(v):
        if isinstance(x, list | Mapping):
            raise ValueError(f"{key}: values must be numbers, strings or booleans, got {x!r}")
        if any(x == y and type(x) is type(y) for y in v[:i]):
            raise ValueError(f"{key}: {x!r} is listed twice")
    return tuple(v)


def _zip(name: str, t) -> tuple[str, tuple[dict[str, Any], ...]]:
    flat = _flatten(_table(t, f"zip.{name}"), "", _range_like)
    if not flat:
        raise ValueError(f"zip.{name} is empty")
    cols = {k: _values(v, f"zip.{name}.{k}") for k, v in flat.items()}
    lengths = {k: len(v) for k, v in cols.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"zip.{name}: the lists must have equal lengths, got {lengths}")
    n = next(iter(lengths.values()))
    return name, tuple({k: cols[k][i] for k in cols} for i in range(n))


def _random(t) -> RandomSpec:
    t = _table(t, "random")
    n, seed = t.pop("n", None), t.pop("seed", None)
    for key, v in (("n", n), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "n" else 0):
            raise ValueError(f"random.{key} must be an integer{' >= 1' if key == 'n' else ''}"
                             f", got {v!r}")
    flat = _flatten(t, "", lambda v: isinstance(v, Mapping) and len(v) == 1
                    and next(iter(v)) in RANDOM_KINDS)
    if not flat:
        raise ValueError("random: no key to draw (e.g. \"downlink.delay.loc_s\" = "
                         "{uniform = [0.1, 0.4]})")
    dists = []
    for key, v in sorted(flat.items()):
        if not (isinstance(v, Mapping) and len(v) == 1 and next(iter(v)) in RANDOM_KINDS):
            raise ValueError(f"random.{key} must be one of {{uniform = [lo, hi]}}, "
                             f"{{loguniform = [lo, hi]}}, {{randint = [lo, hi]}}, "
                             f"{{choice = [...]}}, got {v!r}")
        kind, args = next(iter(v.items()))
        if not isinstance(args, list) or not args:
            raise ValueError(f"random.{key}.{kind} must be a non-empty list, got {args!r}")
        if kind != "choice":
            if len(args) != 2 or not all(isinstance(a, int | float) and not isinstance(a, bool)
                                         for a in args) or not args[0] < args[1]:
                raise ValueError(f"random.{key}.{kind} must be [lo, hi] with lo < hi, "
                                 f"got {args!r}")
            if kind == "loguniform" and args[0] <= 0:
                raise ValueError(f"random.{key}.loguniform needs lo > 0, got {args!r}")
            if kind == "randint" and not all(isinstance(a, int) for a in args):
                raise ValueError(f"random.{key}.randint needs integers, got {args!r}")
        dists.append((key, kind, tuple(args)))
    return RandomSpec(n=n, seed=seed, dists=tuple(dists))


def random_samples(r: RandomSpec) -> list[dict[str, Any]]:
    """The ``r.n`` samples, reproducible from ``r.seed``."""
    import numpy as np

    rng = np.random.default_rng(r.seed)
    out = []
    for _ in range(r.n):
        sample: dict[str, Any] = {}
        for key, kind, args in r.dists:
            if kind == "uniform":
                sample[key] = float(rng.uniform(args[0], args[1]))
            elif kind == "loguniform":
                sample[key] = float(math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))))
            elif kind == "randint":
                sample[key] = int(rng.integers(args[0], args[1] + 1))
            else:
                sample[key] = args[int(rng.integers(len(args)))]
        out.append(sample)
    return out


def _select(t) -> Selection:
    t = _table(t, "select")
    unknown = sorted(set(t) - {"by", "minimise"})
    if unknown:
        raise ValueError(f"select: unknown key(s) {', '.join(unknown)} (known: by, minimise)")
    by = _string(t.get("by"), "select.by")
    mins = t.get("minimise", ["dy_rms_m", "dy_max_m"])
    if not isinstance(mins, list) or not mins or not all(isinstance(m, str) for m in mins):
        raise ValueError(f"select.minimise must be a list of result columns, got {mins!r}")
    return Selection(by=by, minimise=tuple(mins))


# --- one point's settings ----------------------------------------------------------------
def _resolve_path(value: str, base_dir: str) -> str:
    p = Path(value).expanduser()
    if not p.is_absolute() and (Path(base_dir) / p).is_file():
        return str((Path(base_dir) / p).resolve())
    return value


def normalise(settings: dict[str, Any], base_dir: str) -> dict[str, Any]:
    """Settings with relative paths resolved, validated by building the point's config.

    The values come back coerced the way the config stores them (an integer 0 given for a
    float setting becomes 0.0), so that equal settings hash equally.
    """
    s = dict(settings)
    s.setdefault("seed", 1)
    for k in ("track", "delay"):  # (a delay that is no file is a preset's name)
        v = s.get(k)
        if isinstance(v, str) and v and (k == "track" or v.endswith(".toml")):
            s[k] = _resolve_path(v, base_dir)
    try:
        if s.get("track") and not Path(s["track"]).expanduser().is_file():
            raise FileNotFoundError(f"track file not found: {s['track']}")
        cfg, link = point_config(s, base_dir)
    except (ValueError, FileNotFoundError) as exc:
        shown = ", ".join(f"{k}={v!r}" for k, v in s.items())
        raise ValueError(f"point ({shown}): {exc}") from None
    out = {}
    for k in s:
        if k.split(".")[0] in LINK_DIRECTIONS:
            d, t, f = k.split(".")
            out[k] = link[d][t].get(f, s[k])
        else:
            out[k] = _get(cfg, k)
    return out


def _get(cfg, key: str):
    v = cfg
    for part in key.split("."):
        v = getattr(v, part)
    return v


def point_config(settings: dict[str, Any], base_dir: str = ".",
                 **direct: Any) -> tuple[RunConfig, dict | None]:
    """(run config, link-pair dict or None) of a point; ``direct``: run_id, out_dir, ...

    The link dict is None when the point sets no link key (``delay`` is used as it is);
    otherwise it is the validated (downlink, uplink) table to write as the point's link
    file (:func:`netem.presets.link_pair_to_dict` form, trace paths absolute).
    """
    from netem.presets import link_pair_config, link_pair_from_dict, link_pair_to_dict

    run: dict[str, Any] = {}
    link_keys = {}
    for k, v in settings.items():
        if k.split(".")[0] in LINK_DIRECTIONS:
            link_keys[k] = v
        else:
            merge_override(run, k.split("."), v)
    for k, v in direct.items():
        run[k] = v
    cfg = build(RunConfig, run)
    if not link_keys:
        link_pair_config(cfg.delay)  # a bad preset name fails here, not in a worker
        return cfg, None
    d = link_pair_to_dict(*link_pair_config(cfg.delay))
    fresh = {tuple(k.split(".")[:2]) for k in link_keys if k.endswith(".model")}
    for direction, table in fresh:
        d[direction][table] = {}
    for k, v in link_keys.items():
        direction, table, name = k.split(".")
        d[direction][table][name] = v
    down, up = link_pair_from_dict(d, base_dir=base_dir)
    return cfg, link_pair_to_dict(down, up)


def point_id(settings: dict[str, Any]) -> str:
    """``p`` + 12 hex digits of SHA-256 over the settings as canonical JSON, with the
    contents of the track and link files they name: a file edited between two runs of a
    sweep gives its points new ids, so the resumed sweep runs them again instead of keeping
    results of the old file (a trace file a link file names is not followed)."""
    files = {k: hashlib.sha256(Path(v).read_bytes()).hexdigest() for k in ("track", "delay")
             if isinstance(v := settings.get(k), str) and v and Path(v).is_file()}
    text = json.dumps({**settings, **{f"{k}#sha256": d for k, d in files.items()}},
                      sort_keys=True, separators=(",", ":"), default=str)
    return "p" + hashlib.sha256(text.encode()).hexdigest()[:12]
