"""``srpt tune-q``: tune the EKF's process noise Q the paper's way (see tools/tune_q.py).

Records one lap with actual states (srpt-actual, in-process, virtual clock), adds Gaussian
measurement noise (noise set 1), and minimises J of eq. ``costFmincon`` over the variances
of β, ψ̇, F_yF, F_yR, δ, V_x with scipy.optimize; prints the tuned diagonal beside the
paper's and both costs, and the ``[vehicle.ekf]`` table that runs with it.
"""

from __future__ import annotations

import argparse
import json

from tools.cli_common import at_least


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune-q", help="tune the EKF's Q on a recorded lap (paper §2)",
                       description=__doc__)
    p.add_argument("--seed", type=int, default=1, help="seed of the lap and the noise")
    p.add_argument("--maxiter", type=at_least(1), default=80,
                   help="Nelder-Mead iterations (default 80)")
    p.add_argument("--start", choices=("paper", "poor"), default="paper",
                   help="start from the paper's Q or from a deliberately poor one (std ×0.1)")
    p.add_argument("--out-dir", default=None, help="run folder for the recorded lap")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import shutil
    import tempfile
    from pathlib import Path

    import numpy as np

    from common.config import load_config
    from tools import runner
    from tools.tune_q import record, tune

    out = args.out_dir or tempfile.mkdtemp(prefix="srpt-tune-")
    try:
        s = runner.run(load_config(None, [], mode="srpt-actual", transport="inprocess",
                                   seed=args.seed, out_dir=out))
        traj = np.genfromtxt(Path(s["run_dir"]) / "vehicle_traj.csv", delimiter=",",
                             names=True)
        rec = record({n: traj[n] for n in traj.dtype.names}, seed=args.seed)
        start = None
        if args.start == "poor":
            from tools.tune_q import TUNED
            from vehicle_side.ekf import Q_PAPER_STD

            start = [0.1 * Q_PAPER_STD[i] for i in TUNED]
        result = tune(rec, start, args.maxiter)
    finally:
        if args.out_dir is None:
            shutil.rmtree(out, ignore_errors=True)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{'state':<10}{'paper std':>12}{'start std':>12}{'tuned std':>12}")
        for name, p, s0, t in zip(result["states"], result["paper_std"], result["start_std"],
                                  result["tuned_std"], strict=True):
            print(f"{name:<10}{p:>12.4g}{s0:>12.4g}{t:>12.4g}")
        print(f"J: paper {result['J_paper']:.5f}, start {result['J_start']:.5f}, tuned "
              f"{result['J_tuned']:.5f} ({result['evaluations']} evaluations)")
        from common.config import toml_dumps

        print("for a run config (--config FILE):\n"
              + toml_dumps({"vehicle": {"ekf": {"q_diag": result["q_diag"]}}}).strip())
    return 0
