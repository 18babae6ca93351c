"""Named link presets and the loader of (downlink, uplink) link configurations.

A link-pair configuration is a preset name, a TOML file or a dict, with an optional
``[downlink]`` and ``[uplink]`` table (each with the sub-tables ``delay``, ``loss``,
``duplicate``, ``reorder``, ``rate`` of :class:`netem.models.LinkConfig`) and an optional
``description`` string. A missing direction or sub-table means "no impairment".

Built-in presets (:data:`PRESETS`):

``none``   zero delay both ways, nothing else (lookahead 0).
``paper``  SPEC §1: downlink GEV(ξ = 0.29, μ = 0.200 s, σ = 0.009 s) truncated to
           [0.169, 0.300] s by redrawing; uplink constant 0.060 s.

Bundled example files in ``netem/data/`` are found by their stem as well (``lossy``, and the
trace presets ``urban5g``, ``w2s5g``, ``rural5g``). Trace paths in a file are relative to that
file's folder (a user's own file may also use the ``${SRPT_SHARED_DATA}`` placeholder, see
:mod:`netem.models`, or an absolute path). The bundled trace presets replay the three CICV5G
traces shipped as package data in ``netem/data/cicv5g/`` (CC BY 4.0; attribution and
citation in the README there), so they work from a plain ``pip install``.

Example
-------
>>> down, up = link_pair_config("paper")
>>> down.delay.model, up.delay.value_s
('gev', 0.06)
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from common.config import read_toml
from netem.models import DelayConfig, LinkConfig

DATA_DIR = Path(__file__).resolve().parent / "data"  #: bundled example link files
DIRECTIONS = ("downlink", "uplink")

PAPER_DOWNLINK = LinkConfig(delay=DelayConfig(
    model="gev", shape=0.29, loc_s=0.200, scale_s=0.009, low_s=0.169, high_s=0.300))
PAPER_UPLINK = LinkConfig(delay=DelayConfig(model="constant", value_s=0.060))

#: name → (downlink, uplink); read-only
PRESETS: Mapping[str, tuple[LinkConfig, LinkConfig]] = MappingProxyType({
    "none": (LinkConfig(), LinkConfig()),
    "paper": (PAPER_DOWNLINK, PAPER_UPLINK),
})


def bundled_names() -> list[str]:
    """Stems of the example files in ``netem/data/``."""
    return sorted(p.stem for p in DATA_DIR.glob("*.toml"))


def link_pair_from_dict(d: Mapping[str, Any], base_dir: str | Path | None = None
                        ) -> tuple[LinkConfig, LinkConfig]:
    """(downlink, uplink) from a dict shaped like the TOML file; errors name the field."""
    if not isinstance(d, Mapping):
        raise ValueError(f"a link-pair config must be a table, got {type(d).__name__}")
    for key, value in d.items():
        if key == "description":
            if not isinstance(value, str):
                raise ValueError(f"description must be a string, got {value!r}")
        elif key not in DIRECTIONS:
            raise ValueError(f"{key} is not a link direction (expected {list(DIRECTIONS)})")
        elif not isinstance(value, Mapping):
            raise ValueError(f"{key} must be a table, got {value!r}")
    down, up = (LinkConfig.from_dict(d.get(k, {}), base_dir, name=k) for k in DIRECTIONS)
    return down, up


def link_pair_to_dict(down: LinkConfig, up: LinkConfig) -> dict[str, Any]:
    """The inverse of :func:`link_pair_from_dict` (for run logs)."""
    return {"downlink": down.to_dict(), "uplink": up.to_dict()}


def load_link_pair(path: str | Path) -> tuple[LinkConfig, LinkConfig]:
    """(downlink, uplink) from a TOML file; its trace paths are relative to its folder."""
    path = Path(path).expanduser().resolve()
    d = read_toml(path, "link config")
    try:
        return link_pair_from_dict(d, base_dir=path.parent)
    except (ValueError, FileNotFoundError) as exc:  # a missing trace names its field too
        raise type(exc)(f"{path}: {exc}") from exc


def link_pair_config(spec: str | Path | Mapping[str, Any], base_dir: str | Path | None = None
                     ) -> tuple[LinkConfig, LinkConfig]:
    """(downlink, uplink) from a preset name, a bundled example name, a TOML path or a dict.

    A string is looked up in :data:`PRESETS`, then in ``netem/data/<spec>.toml``, and is
    otherwise taken as a file path. ``base_dir`` resolves relative trace paths of a dict.
    """
    if isinstance(spec, Mapping):
        return link_pair_from_dict(spec, base_dir)
    if isinstance(spec, str) and spec in PRESETS:
        return PRESETS[spec]
    if isinstance(spec, str) and (DATA_DIR / f"{spec}.toml").is_file() and "/" not in spec:
        return load_link_pair(DATA_DIR / f"{spec}.toml")
    if isinstance(spec, Path) or (isinstance(spec, str) and
                                  (spec.endswith(".toml") or Path(spec).is_file())):
        return load_link_pair(spec)
    raise ValueError(f"unknown link preset {spec!r}: expected one of "
                     f"{list(PRESETS) + bundled_names()}, a TOML file or a table")
