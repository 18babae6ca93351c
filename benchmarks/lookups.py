"""Per-call costs of the plant, the track lookups and the sensors, for PERFORMANCE.md.

    python benchmarks/lookups.py REPO [laps]

REPO goes first on ``sys.path``, so two trees (e.g. a checkout before a change and this
one) can be measured alternately by the same script; prints one JSON object. Figures:

* warm: best of 5 loops of 2000 calls over states recorded on a drive along the course;
* tick: the vehicle's per-tick pair ``env_of(x, hint)`` then ``plant.step`` with the
  caches disturbed between ticks (a 3 MB array summed), as the rest of a tick does;
* laps (optional): the vehicle's ``compute_s`` split of two in-process laps
  (srpt-actual and srpt-ekf noise set 5, ``--delay paper``, seed 1).

A benchmark, not a test: it prints, it asserts nothing.
"""

import json
import math
import sys
import time

sys.path.insert(0, sys.argv[1])

import numpy as np  # noqa: E402

from common.track import Track  # noqa: E402
from operator_side.lookahead_driver import LookaheadParams, lookahead_steer  # noqa: E402
from vehicle_side.actuator import V_REF_MPS, SpeedHold  # noqa: E402
from vehicle_side.environment import RoadEnvironment  # noqa: E402
from vehicle_side.plant import Plant, S, initial_state, target_input  # noqa: E402
from vehicle_side.sensors import measure, noise_set  # noqa: E402


def best_us(fn, n, rep=5):
    b = math.inf
    for _ in range(rep):
        t0 = time.perf_counter()
        fn(n)
        b = min(b, time.perf_counter() - t0)
    return 1e6 * b / n


track = Track.default()
plant = Plant()
env_of = RoadEnvironment(track, plant.params)
hold = SpeedHold()
N = 2000
rec = []  # (state array, state list, hint, env) along a look-ahead drive
x0, y0, h0, _ = track.pose_at(0.0)
x, hint = initial_state(V_REF_MPS, float(x0), float(y0), float(h0)), None
for _ in range(N):
    env, proj = env_of(x, hint)
    rec.append((x.copy(), x.tolist(), hint, env.copy()))
    hint = proj.index
    steer, _ = lookahead_steer(track, float(x[S.X]), float(x[S.Y]), float(x[S.YAW]),
                               float(x[S.U]), LookaheadParams())
    x, _ = plant.step(x, target_input(steer, hold.accel(x[S.U], V_REF_MPS)), env)
u = target_input(0.05, 0.0)
ss = np.linspace(1.0, 400.0, N).tolist()
cfg, rng = noise_set(5), np.random.default_rng(1)
truth = np.array([0.5, 0.1, 6.0, 0.02])


def f_plant(n):
    for i in range(n):
        plant.step(rec[i][0], u, rec[i][3])


def f_env(n):
    for i in range(n):
        env_of(rec[i][1], rec[i][2])


def f_project(n):
    for i in range(n):
        xl = rec[i][1]
        track.project(xl[0], xl[1], rec[i][2])


def f_pose(n):
    for i in range(n):
        track.pose_at(ss[i])


def f_measure(n):
    for _ in range(n):
        measure(truth, cfg, rng)


out = {}
for _ in range(2):
    for k, f in (("plant_step_us", f_plant), ("env_projection_us", f_env),
                 ("track_project_us", f_project), ("pose_at_scalar_us", f_pose),
                 ("sensors_measure_us", f_measure)):
        out[k] = min(out.get(k, math.inf), best_us(f, N))
out["env_over_plant"] = out["env_projection_us"] / out["plant_step_us"]

junk = np.ones(400_000)
x, hint, te, tp = initial_state(V_REF_MPS, float(x0), float(y0), float(h0)), None, 0.0, 0.0
for _ in range(N):
    junk.sum()
    xl = x.tolist()
    t0 = time.perf_counter()
    env, proj = env_of(xl, hint)
    t1 = time.perf_counter()
    hint = proj.index
    uu = target_input(-0.3 * proj.dy_m, hold.accel(x[S.U], V_REF_MPS))
    t2 = time.perf_counter()
    x, _ = plant.step(x, uu, env)
    te, tp = te + t1 - t0, tp + time.perf_counter() - t2
out["tick_env_us"], out["tick_plant_us"] = 1e6 * te / N, 1e6 * tp / N
out["tick_env_over_plant"] = te / tp

if len(sys.argv) > 2 and sys.argv[2] == "laps":
    import tempfile

    from common.config import load_config
    from tools import runner

    with tempfile.TemporaryDirectory() as tmp:
        for mode, ns in (("srpt-actual", None), ("srpt-ekf", 5)):
            t0 = time.perf_counter()
            s = runner.run(load_config(None, [], mode=mode, delay="paper", seed=1,
                                       noise_set=ns, transport="inprocess", out_dir=tmp))
            cs = {k: round(v, 3) for k, v in s["compute_s"].items()}
            out[f"lap_{mode}_{ns or 0}"] = {"wall_s": round(time.perf_counter() - t0, 2),
                                           "compute_s": cs,
                                           "track_over_plant": cs["track"] / cs["plant"]}
print(json.dumps(out))
