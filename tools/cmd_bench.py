"""``srpt bench``: benchmarks, run on purpose (never by the tests).

``srpt bench plant`` records 60 s of a drive along the track (the lane keeper at V_Ref;
10 RK4 steps of 1 ms per call, 100 Hz inputs) and times the plant's step from each of its
states, in one process, as a realtime factor: simulated seconds per wall second. Side by
side in the same run it measures the plant alone (compiled C), the plant with the track
lookups a vehicle node makes in the same compiled call (the CG's projection, μ under each
wheel, wind: ``RoadPlant.step``), and the plant through CasADi's interpreter, and prints
their ratios.

``srpt bench run`` drives one whole lap per transport on the virtual clock and prints its
real-time factor overall — the wall time of ``tools.runner.run``: building the nodes
(the plant's and the NMPC's compiled code loaded from the cache), the tick loop, the
results — and in the tick loop alone, with the NMPC's solve times and the wall time of
each numerical core. In-process the Python modules are imported before the timing; over
Zenoh "overall" includes starting the three node processes.

``srpt bench wall`` times the whole ``srpt run`` command (launch to exit, as a user types
it) over Zenoh and in-process, alternately in a random order per round, and prints the
medians, the ranges and the ratio (the renovation's three-process target, issue 12).

``srpt bench startup`` imports, in a fresh interpreter per try, what each node process
(``srpt netem|operator|vehicle``) imports before its loop, and ``srpt --help``'s parser,
then builds the role's node as the process does (track, compiled code from the cache; on
an in-memory bus instead of a Zenoh session), and prints the best wall time of the
imports and of the build and the best CPU time of the whole interpreter (less sensitive to
other load on the machine) with the heavy packages loaded.

``srpt bench proxy`` sends vehicle states through a wall-clock proxy over Zenoh on
loopback and prints how late they arrive against their send time plus the applied delay
(:mod:`tools.proxy_accuracy`).

``srpt bench auth`` prints the cost per message of the tags (keyed BLAKE2b, the chosen
primitive, beside HMAC-SHA256 and Ed25519) and of each hop's whole path with them;
``srpt bench fuzz N`` feeds N mutated samples to the proxy's and a receiver's decoder and
verifier and prints the outcomes by kind (:mod:`tools.auth_bench`).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

from tools.cli_common import add_config_args, at_least
from tools.node_process import ROLE_MODULES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (figures printed, never asserted)",
                       description=__doc__)
    bsub = p.add_subparsers(dest="bench", metavar="WHAT")
    bsub.required = True
    bp = bsub.add_parser("plant", help="realtime factor of the 14-dof plant")
    bp.add_argument("--sim-seconds", type=float, default=60.0,
                    help="simulated time per measurement, s (default 60; at most one lap "
                         "of the track, ~72 s)")
    bp.add_argument("--repeat", type=at_least(1), default=3,
                    help="repetitions; the best is reported (default 3)")
    bp.add_argument("--json", action="store_true", help="print the figures as JSON")
    bp.set_defaults(func=bench_plant)
    br = bsub.add_parser("run", help="realtime factor of a whole lap, in-process and over Zenoh")
    br.add_argument("--mode", default="srpt-actual",
                    help="teleoperation mode (default srpt-actual)")
    br.add_argument("--delay", default="paper", help="link preset or file (default paper)")
    br.add_argument("--noise-set", type=int, default=None, choices=range(1, 6), metavar="1..5",
                    help="srpt-ekf: measurement-noise set (default 1)")
    br.add_argument("--seed", type=int, default=1)
    br.add_argument("--transports", default="inprocess,zenoh",
                    help="comma-separated transports to measure (default inprocess,zenoh)")
    br.add_argument("--out-dir", default=None,
                    help="run folders (default: a temporary folder, removed afterwards)")
    br.add_argument("--json", action="store_true", help="print the figures as JSON")
    br.set_defaults(func=bench_run)
    bw = bsub.add_parser("wall", help="wall time of the whole srpt run command, over Zenoh "
                         "against in-process")
    bw.add_argument("--rounds", type=at_least(1), default=5,
                    help="rounds of one command per transport (default 5)")
    bw.add_argument("--mode", default="srpt-actual", help="teleoperation mode (default "
                    "srpt-actual)")
    bw.add_argument("--delay", default="paper", help="link preset or file (default paper)")
    bw.add_argument("--seed", type=int, default=1)
    add_config_args(bw)
    bw.add_argument("--json", action="store_true", help="print the figures as JSON")
    bw.set_defaults(func=bench_wall)
    bs = bsub.add_parser("startup", help="import and build time of each node process "
                         "before its loop")
    bs.add_argument("--repeat", type=at_least(1), default=5,
                    help="fresh interpreters per role; the best is reported (default 5)")
    bs.add_argument("--json", action="store_true", help="print the figures as JSON")
    bs.set_defaults(func=bench_startup)
    bx = bsub.add_parser("proxy", help="wall-clock delivery accuracy of the delay proxy over "
                         "Zenoh on loopback")
    bx.add_argument("--delay", default="paper", help="link preset or file whose downlink is "
                    "used (default paper)")
    bx.add_argument("--n", type=at_least(1), default=400, help="messages (default 400)")
    bx.add_argument("--rate-hz", type=float, default=100.0, help="send rate (default 100)")
    bx.add_argument("--json", action="store_true", help="print the figures as JSON")
    bx.set_defaults(func=bench_proxy)
    ba = bsub.add_parser("auth", help="cost per message of signing and verifying")
    ba.add_argument("--n", type=at_least(1), default=20000,
                    help="messages per timing (default 20000)")
    ba.add_argument("--json", action="store_true", help="print the figures as JSON")
    ba.set_defaults(func=bench_auth)
    bf = bsub.add_parser("fuzz", help="fuzz the decoder and verifier of the proxy and the "
                         "receivers; counts by outcome")
    bf.add_argument("n", type=at_least(1), help="inputs, e.g. 1000000")
    bf.add_argument("--seed", type=int, default=0, help="seed of the mutations (default 0)")
    bf.add_argument("--json", action="store_true", help="print the counts as JSON")
    bf.set_defaults(func=bench_fuzz)


def bench_auth(args: argparse.Namespace) -> int:
    from tools.auth_bench import tag_costs

    out = tag_costs(args.n)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"per {out.pop('message_bytes')}-byte state message, µs (best of 5 × {args.n}):")
    for k, v in out.items():
        print(f"  {k.removesuffix('_us'):<24} {v:8.2f}")
    return 0


def bench_fuzz(args: argparse.Namespace) -> int:
    from tools.auth_bench import fuzz

    out = fuzz(args.n, args.seed, report_every=0 if args.json else 100_000)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['inputs']} inputs in {out['seconds']:.0f} s:")
        for k, v in sorted(out["outcomes"].items()):
            print(f"  {k:<24} {v}")
        print(f"exceptions: {out['exceptions']}")
    return 1 if out["exceptions"] else 0


def _track_drive(road, sim_seconds: float) -> list[tuple]:
    """``sim_seconds`` of a drive along the track from its start (at most to its end), one
    ``(x, u, env, hint)`` per plant step: the vehicle's lane keeper (:mod:`common.lookahead`)
    on the actual pose and the speed hold at V_Ref, so that the lookups search near the hint
    as in a lap (past the end every lookup would be a global search)."""
    import numpy as np

    from common.config import VehicleNodeConfig
    from common.lookahead import LookaheadParams, lookahead_steer
    from vehicle_side.actuator import SpeedHold
    from vehicle_side.plant import S, initial_state, target_input
    from vehicle_side.stack import side_slip_rad

    v_ref = VehicleNodeConfig.speed_kph / 3.6
    p = road.params
    hold = SpeedHold(accel_min_mps2=p.accel_min_mps2, accel_max_mps2=p.accel_max_mps2)
    keeper = LookaheadParams()
    x0, y0, yaw0, _ = road.track.pose_at(0.0)
    x = initial_state(v_ref, float(x0), float(y0), float(yaw0), p)
    hint = lk_hint = None
    drive = []
    for _ in range(int(round(sim_seconds / road.plant.dt_s))):
        xl = x.tolist()
        steer, la = lookahead_steer(road.track, xl[S.X], xl[S.Y], xl[S.YAW], xl[S.U],
                                    side_slip_rad(xl[S.U], xl[S.V]), keeper, lk_hint)
        lk_hint = la.index
        u = target_input(steer, hold.accel(xl[S.U], v_ref), p=p)
        env, _ = road.environment(x, hint)
        drive.append((x, u, env, hint))
        x, _, proj = road.step(x, u, hint)
        hint = proj.index
        if proj.s_m >= road.track.length_m - 0.5:  # where a lap ends (vehicle.s_end_m)
            break
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("plant state not finite during the benchmark")
    return drive


def _time_drives(steps, drive: list[tuple], repeat: int) -> list[float]:
    """Best-of-``repeat`` wall time of each ``step(x, u, env, hint)`` over the drive's steps
    (each from the recorded state: the calls are independent, as the plant is pure); the
    steps take turns within each repetition, so that the machine's load hits them alike."""
    best = [float("inf")] * len(steps)
    for _ in range(repeat):
        for i, step in enumerate(steps):
            t0 = time.perf_counter()
            for x, u, env, hint in drive:
                step(x, u, env, hint)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def bench_plant(args: argparse.Namespace) -> int:
    from common.track import Track
    from vehicle_side.environment import RoadPlant
    from vehicle_side.plant import Plant

    if not args.sim_seconds > 0:
        raise ValueError("--sim-seconds must be positive")
    compiled = Plant()
    interpreted = Plant(compile=False)
    road = RoadPlant(Track.default(), compiled)
    is_compiled = compiled.compiled  # (loads its compiled step before the timing)
    drive = _track_drive(road, args.sim_seconds)
    sim = len(drive) * compiled.dt_s
    wall_plant, wall_road = _time_drives([lambda x, u, env, hint: compiled.step(x, u, env),
                                          lambda x, u, env, hint: road.step(x, u, hint)],
                                         drive, args.repeat)
    calls = len(drive)
    few = drive[:max(1, int(round(5.0 / compiled.dt_s)))]  # the interpreter is slow: 5 s, scaled
    wall_interp = (_time_drives([lambda x, u, env, hint: interpreted.step(x, u, env)], few,
                                1)[0] * calls / len(few))
    result = {
        "realtime_factor": sim / wall_road,
        "realtime_factor_plant_only": sim / wall_plant,
        "realtime_factor_interpreted": sim / wall_interp,
        "compiled": is_compiled,
        "us_per_sim_ms_plant_only": 1e6 * wall_plant / (sim * 1000.0),
        "us_per_step_call": 1e6 * wall_plant / calls,
        "us_per_road_step_call": 1e6 * wall_road / calls,
        "us_per_env_lookup": 1e6 * (wall_road - wall_plant) / calls,
        "track_lookups_vs_plant": (wall_road - wall_plant) / wall_plant,
        "speedup_compiled_vs_interpreted": wall_interp / wall_plant,
        "sim_seconds": sim,
        "step_ms": compiled.dt_s * 1000.0,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"plant on the road (RoadPlant.step): {result['realtime_factor']:.0f}x real time "
              f"({sim:g} s along the track, {result['step_ms']:g} ms per call)")
        print(f"plant alone (compiled): {result['realtime_factor_plant_only']:.0f}x, "
              f"{result['us_per_sim_ms_plant_only']:.2f} us per simulated ms")
        print(f"plant alone (interpreted): {result['realtime_factor_interpreted']:.1f}x; "
              f"compiled is {result['speedup_compiled_vs_interpreted']:.0f}x faster")
        print(f"track lookups: {100 * result['track_lookups_vs_plant']:+.0f} % of the plant's "
              f"time (RoadPlant.step {result['us_per_road_step_call']:.1f} us per call against "
              f"Plant.step {result['us_per_step_call']:.1f} us, which stages the environment "
              f"as a third input)")
    return 0


def bench_run(args: argparse.Namespace) -> int:
    """One whole lap per transport, virtual clock, measured in this one invocation."""
    import shutil
    import tempfile

    from common.config import load_config
    from tools import runner

    transports = [t.strip() for t in args.transports.split(",") if t.strip()]
    for t in transports:
        if t not in ("inprocess", "zenoh"):
            raise ValueError(f"unknown transport {t!r}")
    # The modules the nodes are built from, imported before any lap is timed (runner
    # imports them lazily, which would put ~0.3 s of imports into the first lap only).
    # Building the plant and the NMPC (their compiled code loaded from the cache) is timed.
    import netem.proxy  # noqa: F401
    import operator_side.node  # noqa: F401
    import vehicle_side.node  # noqa: F401
    out = args.out_dir or tempfile.mkdtemp(prefix="srpt-bench-")
    result: dict = {"mode": args.mode, "delay": args.delay, "seed": args.seed,
                    "noise_set": args.noise_set, "runs": {}}
    try:
        for t in transports:
            s = runner.run(load_config(None, [], mode=args.mode, delay=args.delay,
                                       seed=args.seed, noise_set=args.noise_set, transport=t,
                                       out_dir=out))
            result["runs"][t] = {k: s[k] for k in ("completed", "sim_time_s", "wall_time_s",
                                                    "realtime_factor", "loop_wall_time_s",
                                                    "loop_realtime_factor", "dy_max_m", "nmpc",
                                                    "compute_s")}
            core = sum(s["compute_s"].values())
            result["runs"][t]["core_realtime_factor"] = s["sim_time_s"] / core
            result["runs"][t]["core_share_of_loop"] = core / s["loop_wall_time_s"]
    finally:
        if args.out_dir is None:
            shutil.rmtree(out, ignore_errors=True)
    runs = result["runs"]
    if "inprocess" in runs and "zenoh" in runs:
        result["zenoh_vs_inprocess"] = (runs["zenoh"]["realtime_factor"]
                                        / runs["inprocess"]["realtime_factor"])
        result["zenoh_vs_inprocess_loop"] = (runs["zenoh"]["loop_realtime_factor"]
                                             / runs["inprocess"]["loop_realtime_factor"])
        result["identical"] = runs["zenoh"]["dy_max_m"] == runs["inprocess"]["dy_max_m"]
    result["realtime_factor"] = {t: r["realtime_factor"] for t, r in runs.items()}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for t, r in runs.items():
            print(f"{t:>9}: {r['sim_time_s']:.1f} s simulated, {r['realtime_factor']:.1f}x real "
                  f"time overall, {r['loop_realtime_factor']:.1f}x in the tick loop"
                  + ("" if r["completed"] else " (lap not completed)"))
            nm = r["nmpc"]
            if nm.get("solves"):
                print(f"{'':>9}  NMPC: {nm['solves']} solves, {nm['solve_ms_p50']:.3f} ms "
                      f"median, {nm['solve_ms_p99']:.3f} ms p99, {nm['solve_ms_max']:.3f} ms "
                      f"max, {nm['failures']} failures")
            cs = r["compute_s"]
            print(f"{'':>9}  numerical cores "
                  + ", ".join(f"{k} {v:.2f} s" for k, v in cs.items() if v > 0)
                  + f": {100 * r['core_share_of_loop']:.0f} % of the loop, alone "
                    f"{r['core_realtime_factor']:.0f}x real time; the rest is the runtime "
                    f"(messages, proxy, operator, logs)")
        if "zenoh_vs_inprocess" in result:
            print(f"zenoh / inprocess: {result['zenoh_vs_inprocess']:.2f} overall, "
                  f"{result['zenoh_vs_inprocess_loop']:.2f} in the loop")
    return 0


def bench_wall(args: argparse.Namespace) -> int:
    """``srpt run`` as a child process per transport and round, timed from launch to exit."""
    import random
    import shutil
    import statistics
    import subprocess
    import sys
    import tempfile

    out = tempfile.mkdtemp(prefix="srpt-bench-wall-")
    cmd = [sys.executable, "-m", "tools.cli", "run", "--mode", args.mode, "--delay",
           args.delay, "--seed", str(args.seed), "--out-dir", out,
           *(["--config", str(args.config)] if args.config else []),
           *(a for kv in args.overrides for a in ("--set", kv))]
    times: dict[str, list[float]] = {"zenoh": [], "inprocess": []}
    order = random.Random(0)  # the same orders on every machine
    try:
        for _ in range(args.rounds):
            transports = list(times)
            order.shuffle(transports)
            for t in transports:
                t0 = time.perf_counter()
                p = subprocess.run([*cmd, "--transport", t], stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, text=True)
                times[t].append(time.perf_counter() - t0)
                if p.returncode not in (0, 1):  # 1: the lap did not complete, still timed
                    raise RuntimeError(f"srpt run --transport {t} exited with "
                                       f"{p.returncode}: {p.stderr.strip()[-400:]}")
    finally:
        shutil.rmtree(out, ignore_errors=True)
    med = {t: statistics.median(v) for t, v in times.items()}
    result = {"rounds": args.rounds, "wall_s": times, "median_s": med,
              "zenoh_vs_inprocess": med["zenoh"] / med["inprocess"],
              "per_round": [z / i for z, i in zip(times["zenoh"], times["inprocess"],
                                                  strict=True)]}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for t, v in times.items():
        print(f"{t:>9}: srpt run {med[t]:.2f} s median ({min(v):.2f}–{max(v):.2f} s, "
              f"{len(v)} runs)")
    per = result["per_round"]
    print(f"zenoh / inprocess: {result['zenoh_vs_inprocess']:.2f} of the medians; per round "
          f"{min(per):.2f}–{max(per):.2f} (median {statistics.median(per):.2f})")
    return 0


#: What ``srpt ROLE`` imports before its loop (started on its own: ``srpt run`` forks its
#: nodes with these imported, tools/node_process.py).
STARTUP_IMPORTS = {"srpt --help": (),
                   **{role: (*ROLE_MODULES["base"], *ROLE_MODULES[role])
                      for role in ("netem", "operator", "vehicle")}}
STARTUP_BUILD = {"netem": "make_proxy", "operator": "make_operator",
                 "vehicle": "make_vehicle"}
HEAVY = ("scipy", "scipy.stats", "scipy.optimize", "scipy.spatial", "casadi", "matplotlib",
         "rerun", "zenoh")


def bench_startup(args: argparse.Namespace) -> int:
    """Best-of-``repeat`` import and build time per node role, each in a fresh interpreter."""
    import subprocess
    import sys

    result: dict = {}
    for role, modules in STARTUP_IMPORTS.items():
        build = (f"from common.config import load_config; from common.transport import "
                 f"InMemoryBus; from common.auth import Keyring; "
                 f"tools.runner.{STARTUP_BUILD[role]}(load_config(None, []), "
                 f"InMemoryBus().transport(), None, Keyring.generate()); "
                 if role in STARTUP_BUILD else "")
        code = ("import sys, time; t0 = time.perf_counter(); import tools.cli; "
                "tools.cli.build_parser(); "
                + "".join(f"import {m}; " for m in modules)
                + "t1 = time.perf_counter(); " + build + "t2 = time.perf_counter(); "
                f"print(t1 - t0, t2 - t1, time.process_time(), "
                f"*[m for m in {HEAVY!r} if m in sys.modules])")
        best, built, cpu, heavy = float("inf"), float("inf"), float("inf"), []
        for _ in range(args.repeat):
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout.split()
            best, built = min(best, float(out[0])), min(built, float(out[1]))
            cpu, heavy = min(cpu, float(out[2])), out[3:]
        result[role] = {"import_s": best, "build_s": built, "process_cpu_s": cpu,
                        "heavy": heavy}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    base = result["srpt --help"]["import_s"]
    for role, r in result.items():
        print(f"{role:>12}: imports {r['import_s']:.3f} s ({r['import_s'] / base:.1f}x srpt "
              f"--help), builds its node {r['build_s']:.3f} s, process CPU "
              f"{r['process_cpu_s']:.3f} s, loads "
              f"{', '.join(r['heavy']) or 'none of ' + ', '.join(HEAVY)}")
    return 0


def bench_proxy(args: argparse.Namespace) -> int:
    """Lateness of wall-clock deliveries: arrival − (send + the delay the proxy applied)."""
    from tools.proxy_accuracy import measure_wall_delivery

    res = measure_wall_delivery(args.delay, n=args.n, rate_hz=args.rate_hz)
    out = dict(res.summary(), delay=args.delay, rate_hz=args.rate_hz,
               applied_delay_ms_mean=float(res.delay_ms.mean()))
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    sch = out["scheduler_late_ms"]
    print(f"{out['arrived']} of {out['n']} frames arrived{'' if out['intact'] else ' (CORRUPTED)'}"
          f", applied delay {out['applied_delay_ms_mean']:.1f} ms mean ({args.delay} downlink)")
    print(f"lateness over Zenoh loopback: p50 {out['late_ms_p50']:.3f} ms, p99 "
          f"{out['late_ms_p99']:.3f} ms, max {out['late_ms_max']:.3f} ms, min "
          f"{out['late_ms_min']:.3f} ms")
    if sch:
        print(f"of which the proxy's scheduler (publish - due): p50 {sch['p50']:.3f} ms, p99 "
              f"{sch['p99']:.3f} ms, max {sch['max']:.3f} ms")
    return 0
