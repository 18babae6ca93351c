"""Reports of a sweep's results table: figures against the swept parameters, thresholds, a pick.

Input: a sweep folder (``results.parquet`` and ``sweep.json``, :mod:`tools.sweep`) or a
results table (``.parquet`` or ``.csv``; the swept keys are then guessed from the columns
that vary). Output, in ``--out`` (default ``<sweep folder>/report``):

- ``<param>.png`` for every swept numeric parameter (delay parameters first, e.g.
  ``downlink.delay.loc_s``; also others such as ``operator.k1_radpm``): two rows of axes,
  max |ΔY| and RMS ΔY, one column per region that has data plus the whole run; one line per
  mode (a "mode" is every other swept setting except the seed: ``lad``,
  ``srpt-ekf/3``, ...). The line is the mean over seeds; the band spans the **min-max
  over seeds** (shown only with two seeds or more). Points that did not complete the run
  (off the road) are drawn as crosses.
- ``report.md``: for each parameter and mode, the first value at which the run's
  max |ΔY| exceeds a threshold (1 m by default) or the run does not complete, and the
  spec's selection if it has one.

Selection (``[select]`` in the spec; :func:`select_best`): for each value of ``by``, the
figures in ``minimise`` are averaged over the other points with that value (seeds); only
values whose every run completed compete. Each figure is divided by its smallest value
over the competing values, and the value with the smallest sum of these ratios wins: the
paper asks for "less ΔY_RMS and less ΔY_max" without weights, and the ratios weigh a 1 %
change of either equally. A figure whose smallest value is 0 (a count: safe stops,
dropped messages) is divided by its largest instead (by 1 if that is 0 too). The
individual minimisers are reported too; without a selection (a name that is no result
column, no value whose runs all completed) ``best`` is None and ``why`` says why.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections import defaultdict
from pathlib import Path
from typing import Any

LAP = "lap"
FIGURES = (("dy_max_m", "max |ΔY| (m)"), ("dy_rms_m", "RMS ΔY (m)"))


def read_results(path: str | Path) -> tuple[list[dict], dict]:
    """(rows, manifest) from a sweep folder or a results table; manifest {} if none."""
    p = Path(path).expanduser()
    if p.is_dir():
        folder, table = p, p / "results.parquet"
        if not table.exists() and (p / "results.csv").exists():
            table = p / "results.csv"
    else:
        folder, table = p.parent, p
    if not table.exists():
        raise FileNotFoundError(f"no sweep results at {p} (expected results.parquet or "
                                f"results.csv)")
    if table.suffix == ".parquet":
        import pyarrow.parquet as pq

        rows = pq.read_table(table).to_pylist()
    elif table.suffix == ".csv":
        rows = _read_csv(table)
    else:
        raise ValueError(f"{table}: expected a .parquet or .csv results table")
    manifest_path = folder / "sweep.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    return rows, manifest


def _read_csv(path: Path) -> list[dict]:
    import csv

    def parse(v: str):
        if v == "":
            return None
        if v in ("True", "False"):
            return v == "True"
        try:
            return int(v)
        except ValueError:
            pass
        try:
            return float(v)
        except ValueError:
            return v

    with path.open(newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def swept_keys(rows: list[dict], manifest: dict) -> list[str]:
    if manifest.get("swept_keys"):
        return list(manifest["swept_keys"])
    settings = [c for c in rows[0] if "." in c or c in ("mode", "noise_set", "delay", "seed")]
    return [c for c in settings if len({json.dumps(r.get(c)) for r in rows}) > 1]


def axes_of(keys: list[str], manifest: dict) -> list[list[str]]:
    """The sweep's axes as key groups (keys of one zip or of the cases move together)."""
    if manifest.get("axes"):
        return [list(a) for a in manifest["axes"]]
    return [[k] for k in keys]


def _numeric(rows: list[dict], key: str) -> bool:
    vals = [r.get(key) for r in rows if r.get(key) is not None]
    return bool(vals) and all(isinstance(v, int | float) and not isinstance(v, bool)
                              for v in vals)


def x_params(rows: list[dict], axes: list[list[str]]) -> list[str]:
    """Parameters to plot against: the first numeric key of each axis other than the cases
    and the seeds, delay parameters first."""
    cand = []
    for axis in axes:
        if "mode" in axis or "seed" in axis or "noise_set" in axis:
            continue
        num = [k for k in axis if _numeric(rows, k)]
        if num:
            cand.append(num[0])
    return sorted(cand, key=lambda k: (not k.startswith(("downlink.", "uplink.")), cand.index(k)))


def line_label(row: dict, keys: list[str], x: str, axes: list[list[str]] | None = None) -> str:
    """The "mode" of a row: its mode (``srpt-ekf/<noise set>``) and the other swept
    settings, except ``x``, the keys that move with it and the seed."""
    along = next((a for a in (axes or []) if x in a), [x])
    mode = row.get("mode")
    parts = [f"srpt-ekf/{row.get('noise_set')}" if mode == "srpt-ekf" else str(mode)]
    last = [k.rsplit(".", 1)[-1] for k in keys]
    for k, name in zip(keys, last, strict=True):
        if k in along or k in ("seed", "mode", "noise_set"):
            continue
        parts.append(f"{name if last.count(name) == 1 else k}={row.get(k)}")  # (unique)
    return " ".join(parts)


def _value(row: dict, region: str, fig: str):
    v = row.get(fig if region == LAP else f"{region}_{fig}")
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def regions_with_data(rows: list[dict]) -> list[str]:
    """Regions some run has figures for, in the track's order (the columns'), except those
    that begin where the runs end (``vehicle.s_end_m``: a run that stops at a region's
    boundary projects a few samples into the next one)."""
    names = list(dict.fromkeys(c[:-len("_dy_max_m")] for r in rows for c in r
                               if c.endswith("_dy_max_m") and not c.startswith("ekf_")))
    names = [n for n in names if any(_value(r, n, "dy_max_m") is not None for r in rows)]
    ends = [r.get("vehicle.s_end_m") for r in rows]
    if names and ends and all(isinstance(e, int | float) and e > 0 for e in ends):
        from common.track import Track

        tracks = {r.get("track") or "" for r in rows}
        if len(tracks) == 1:
            t = tracks.pop()
            track = Track.from_file(t) if t else Track.default()
            start = {g.name: g.s_start_m for g in track.regions}
            names = [n for n in names if start.get(n, 0.0) < max(ends) - 1.0]
    return names


Curve = list[tuple[float, float, float, float, bool]]


def curves(rows: list[dict], keys: list[str], x: str, region: str, fig: str,
           axes: list[list[str]] | None = None) -> dict[str, Curve]:
    """label → sorted [(x, mean, min, max, all completed)] over seeds."""
    groups: dict[str, dict[float, list]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r.get("status") != "ok" or r.get(x) is None:
            continue
        v = _value(r, region, fig)
        if v is None:
            continue
        groups[line_label(r, keys, x, axes)][float(r[x])].append((v, bool(r.get("completed"))))
    out = {}
    for label, by_x in groups.items():
        pts = []
        for xv in sorted(by_x):
            vals = [v for v, _ in by_x[xv]]
            pts.append((xv, sum(vals) / len(vals), min(vals), max(vals),
                        all(c for _, c in by_x[xv])))
        out[label] = pts
    return out


def thresholds(rows: list[dict], keys: list[str], x: str, limit_m: float = 1.0,
               axes: list[list[str]] | None = None) -> dict[str, dict[str, Any]]:
    """Per line: the first ``x`` where some seed's max |ΔY| > ``limit_m`` or a run did not
    complete, and the last ``x`` below it (None when never exceeded)."""
    per: dict[str, dict[float, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r.get("status") == "ok" and r.get(x) is not None:
            per[line_label(r, keys, x, axes)][float(r[x])].append(r)
    out = {}
    for label, by_x in per.items():
        first, last_ok = None, None
        for xv in sorted(by_x):
            bad = any(not r.get("completed") or (r.get("dy_max_m") or 0.0) > limit_m
                      for r in by_x[xv])
            if bad:
                first = xv
                break
            last_ok = xv
        out[label] = {"first_exceeding": first, "last_below": last_ok,
                      "values": len(by_x)}
    return out


def select_best(rows: list[dict], by: str, minimise: list[str] | tuple[str, ...]
                ) -> dict[str, Any]:
    """The value of ``by`` minimising the normalised sum of ``minimise`` (module doc)."""
    none = {"by": by, "minimise": list(minimise), "best": None, "argmin": {},
            "at_edge": False, "table": []}
    unknown = [f for f in minimise if not any(f in r for r in rows)]
    if rows and unknown:
        return {**none, "why": f"not a result column: {', '.join(unknown)}"}
    groups: dict[Any, list[dict]] = defaultdict(list)
    for r in rows:
        if r.get("status") == "ok" and r.get(by) is not None:
            groups[r[by]].append(r)
    table = []
    for value in sorted(groups):
        rs = groups[value]
        figs = {}
        for f in minimise:
            vals = [r.get(f) for r in rs]
            figs[f] = (None if any(v is None for v in vals) else sum(vals) / len(vals))
        table.append({"value": value, "completed": all(r.get("completed") for r in rs),
                      **figs})
    comp = [t for t in table if t["completed"] and all(t[f] is not None for f in minimise)]
    if not comp:
        return {**none, "table": table, "why": f"no value of {by} completed all its runs"}
    scale = {}
    for f in minimise:
        lo, hi = min(t[f] for t in comp), max(t[f] for t in comp)
        scale[f] = lo if lo > 0 else hi if hi > 0 else 1.0
    for t in table:
        t["score"] = sum(t[f] / scale[f] for f in minimise) if t in comp else None
    best = min(comp, key=lambda t: t["score"])
    argmin = {f: min(comp, key=lambda t, f=f: t[f])["value"] for f in minimise}
    values = [t["value"] for t in table]
    return {"by": by, "minimise": list(minimise), "best": best["value"], "best_row": best,
            "argmin": argmin, "at_edge": best["value"] in (values[0], values[-1]),
            "table": table}


def plot_param(rows: list[dict], keys: list[str], x: str, path: Path,
               axes_keys: list[list[str]] | None = None) -> Path:
    import matplotlib.pyplot as plt

    regions = regions_with_data(rows) + [LAP]
    fig, axes = plt.subplots(2, len(regions), figsize=(2.6 * len(regions) + 1.5, 6.2),
                             squeeze=False, sharex=True)
    cmap = plt.get_cmap("tab10")
    labels: list[str] = []
    for j, region in enumerate(regions):
        for i, (fig_key, ylabel) in enumerate(FIGURES):
            ax = axes[i][j]
            for label, pts in curves(rows, keys, x, region, fig_key, axes_keys).items():
                if label not in labels:
                    labels.append(label)
                c = cmap(labels.index(label) % 10)
                xs = [p[0] for p in pts]
                ax.plot(xs, [p[1] for p in pts], "-", color=c, lw=1.4, label=label)
                if any(p[2] != p[3] for p in pts):
                    ax.fill_between(xs, [p[2] for p in pts], [p[3] for p in pts], color=c,
                                    alpha=0.2, lw=0)
                bad = [p for p in pts if not p[4]]
                if bad:
                    ax.plot([p[0] for p in bad], [p[1] for p in bad], "x", color=c, ms=6)
            if i == 0:
                ax.set_title("whole run" if region == LAP else f"region {region}")
            if j == 0:
                ax.set_ylabel(ylabel)
            if i == 1:
                ax.set_xlabel(x)
            ax.grid(alpha=0.3)
    handles, names = axes[0][0].get_legend_handles_labels()
    for ax in axes.flat:
        for h, n in zip(*ax.get_legend_handles_labels(), strict=True):
            if n not in names:
                handles.append(h)
                names.append(n)
    fig.legend(handles, names, loc="upper center", ncol=min(len(names), 7), fontsize=8,
               frameon=False)
    note = (f"ΔY against {x}: line = mean over seeds, band = min-max over seeds, x = run did "
            f"not complete")
    width = int(fig.get_figwidth() * 72 / 9 * 1.6)  # characters of 9 pt across the figure
    lines = textwrap.wrap(note, width)  # (a narrow figure cut it at both edges)
    fig.suptitle("\n".join(lines), y=0.005, va="bottom", fontsize=9)
    fig.tight_layout(rect=(0, 0.015 + 0.018 * len(lines), 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


MAX_TABLE_ROWS = 200
"""report.md lists every point up to this many (a bigger sweep: see results.csv)."""


def point_table(rows: list[dict], keys: list[str]) -> list[str]:
    """Markdown lines: one row per point, max |ΔY| / RMS ΔY per region and for the run."""
    regions = regions_with_data(rows)
    shown = [k for k in keys if k != "noise_set" or "mode" not in keys]  # (mode shows it)
    head = ["mode" if k == "mode" else k for k in shown] + ["completed", "run"] + regions
    md = ["## Points (max |ΔY| / RMS ΔY, m)", "", "| " + " | ".join(head) + " |",
          "|" + "---|" * len(head)]
    for r in rows:
        cells = [line_label(r, [], "") if k == "mode" else _fmt(r.get(k)) for k in shown]
        cells.append("yes" if r.get("completed") else "no")
        for region in [LAP] + regions:
            mx, rms = _value(r, region, "dy_max_m"), _value(r, region, "dy_rms_m")
            cells.append("–" if mx is None else f"{mx:.3f} / {rms:.3f}")
        md.append("| " + " | ".join(cells) + " |")
    return md + [""]


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_sweep_report(results: str | Path, out: str | Path | None = None,
                       limit_m: float = 1.0) -> dict[str, Path]:
    """Figures and ``report.md`` for a sweep; returns {name: path}."""
    import matplotlib

    matplotlib.use("Agg")
    rows, manifest = read_results(results)
    if not rows:
        raise ValueError(f"{results}: the results table is empty")
    src = Path(results).expanduser()
    out = Path(out) if out else (src if src.is_dir() else src.parent) / "report"
    out.mkdir(parents=True, exist_ok=True)
    keys = swept_keys(rows, manifest)
    axes = axes_of(keys, manifest)
    ok = [r for r in rows if r.get("status") == "ok"]
    failed = [r for r in rows if r.get("status") != "ok"]
    paths: dict[str, Path] = {}
    md = [f"# Sweep {manifest.get('name', src.stem)}", ""]
    if manifest.get("description"):
        md += [manifest["description"], ""]
    md += [f"{len(rows)} points: {len(ok)} ok, {len(failed)} failed; swept: "
           f"{', '.join(keys)}.", ""]
    for x in x_params(ok, axes) if ok else []:
        name = f"{x}.png"
        paths[name] = plot_param(ok, keys, x, out / name, axes)
        md += [f"## Against {x}", "", f"![{x}]({name})", "",
               f"First {x} at which max |ΔY| over the run exceeds {limit_m:g} m (any seed) "
               f"or a run does not complete:", "",
               "| mode | first exceeding | last below | values |", "|---|---|---|---|"]
        for label, t in thresholds(ok, keys, x, limit_m, axes).items():
            md.append(f"| {label} | {_fmt(t['first_exceeding'])} | {_fmt(t['last_below'])} "
                      f"| {t['values']} |")
        md.append("")
    if ok and len(ok) <= MAX_TABLE_ROWS:
        md += point_table(ok, keys)
    sel = manifest.get("select")
    if sel and ok:
        res = select_best(ok, sel["by"], sel["minimise"])
        paths["selection.json"] = out / "selection.json"
        paths["selection.json"].write_text(json.dumps(res, indent=1, default=str) + "\n")
        md += [f"## Selection of {sel['by']}", ""]
        md += ([f"No selection: {res['why']}.", ""] if res["best"] is None else [
               f"Minimising {' and '.join(sel['minimise'])} (each divided by its smallest "
               f"value over the completed runs, summed): **{sel['by']} = "
               f"{_fmt(res['best'])}**; minimisers of each alone: "
               + ", ".join(f"{f}: {_fmt(v)}" for f, v in res["argmin"].items()) + "."
               + (" The best value is at the edge of the swept range: the minimum may lie "
                  "outside it." if res["at_edge"] else ""), ""])
    if failed:
        md += ["## Failed points", "", "| point | error |", "|---|---|"]
        md += [f"| {r['point_id']} | {str(r.get('error'))[:200]} |" for r in failed]
        md.append("")
    paths["report.md"] = out / "report.md"
    paths["report.md"].write_text("\n".join(md))
    return paths
