"""The vehicle stack as a pure step, its named types, the layering, one source per parameter."""

from __future__ import annotations

import ast
import math
import tomllib
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.config import (
    Q_PAPER_DIAG,
    EkfConfig,
    NmpcWeights,
    load_config,
    to_toml,
    toml_dumps,
)
from common.lookahead import LookaheadParams
from common.messages import ReferencePose, VehicleState
from common.pose import Pose2
from common.track import Track
from operator_side.human_model import HumanModelParams
from vehicle_side import stack as stack_mod
from vehicle_side.actuator import SpeedHold
from vehicle_side.nmpc import NS, Nmpc, NmpcParams
from vehicle_side.params import VehicleParams
from vehicle_side.stack import Estimate, VehicleStack, nmpc_start

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_vehicle_side_imports_nothing_from_operator_side():
    files = sorted((ROOT / "vehicle_side").rglob("*.py"))
    assert len(files) > 10
    bad = {f.name: sorted(m for m in imported_modules(f) if m.split(".")[0] == "operator_side")
           for f in files}
    assert not {k: v for k, v in bad.items() if v}


def test_common_imports_neither_side():
    for f in sorted((ROOT / "common").rglob("*.py")):
        sides = {m.split(".")[0] for m in imported_modules(f)} & {"operator_side", "vehicle_side"}
        assert not sides, f"{f.name} imports {sides}"


def test_estimate_names_the_state_message_fields():
    est = Estimate(*range(9))
    fields = set(VehicleState.__struct_fields__)
    assert set(est.message()) <= fields
    assert est.message()["est_beta_rad"] == 4 and est.message()["est_steer_rad"] == 8


def test_nmpc_start_from_an_estimate():
    est = Estimate(1.0, 2.0, 0.3, 5.0, 0.1, 0.2, 0.0, 0.0, 0.05)
    z = nmpc_start(est)
    assert z[NS.VY] == 5.0 * math.tan(0.1)  # the EKF's kinematics: v = V_x tan β
    assert (z[NS.X], z[NS.Y], z[NS.YAW], z[NS.VX], z[NS.R], z[NS.STEER]) == (
        1.0, 2.0, 0.3, 5.0, 0.2, 0.05)
    assert nmpc_start(est, 0.49)[NS.VY] == 0.49  # the actual lateral speed, where known


def run_ticks(stack, state, n, t0_us, command, seed):
    rng = np.random.default_rng(seed)
    outs = []
    for k in range(n):
        est = stack.estimate(state)
        state, out = stack.step(state, t0_us + 10_000 * k, est, command, False, rng)
        outs.append((est, out.steer_cmd, out.accel, out.proj.dy_m))
    return state, outs


@pytest.mark.parametrize("mode", ["srpt-ekf", "lad"])
def test_step_is_pure(mode, plant, nmpc):
    """Same state, inputs and generator seed → the same step; the input state untouched."""
    cfg = load_config(None, [], mode=mode, noise_set=5)
    stack = VehicleStack.from_config(cfg, Track.default(), plant, nmpc)
    x0, y0, yaw0, _ = Track.default().pose_at(30.0)
    ref = ReferencePose(sender="operator", seq=0, t_send_us=0, frame="global",
                        x_m=float(x0), y_m=float(y0), yaw_rad=float(yaw0), speed_mps=6.0,
                        basis_seq=0, basis_t_us=0)
    mid, _ = run_ticks(stack, stack.initial(), 30, 0, ref, seed=3)
    snapshot = (mid.x.copy(), None if mid.ekf is None else mid.ekf.x.copy(), mid.history)
    a_state, a = run_ticks(stack, mid, 25, 300_000, ref, seed=4)
    b_state, b = run_ticks(stack, mid, 25, 300_000, ref, seed=4)
    assert a == b
    np.testing.assert_array_equal(a_state.x, b_state.x)
    np.testing.assert_array_equal(mid.x, snapshot[0])
    if mid.ekf is not None:
        np.testing.assert_array_equal(mid.ekf.x, snapshot[1])
    assert mid.history == snapshot[2]
    assert len(a_state.history) == (55 if mode == "srpt-ekf" else 0)


def test_relative_reference_is_composed_onto_the_estimate_at_its_basis(plant, nmpc):
    cfg = load_config(None, [], mode="srpt-actual")
    stack = VehicleStack.from_config(cfg, Track.default(), plant, nmpc)
    history = ((10_000, 1.0, 2.0, 0.5), (20_000, 3.0, 4.0, 1.0))
    rel = Pose2(6.0, 0.5, 0.1)
    cmd = ReferencePose(sender="operator", seq=0, t_send_us=30_000, frame="relative",
                        x_m=rel.x_m, y_m=rel.y_m, yaw_rad=rel.yaw_rad, speed_mps=99.0,
                        basis_seq=0, basis_t_us=10_000)
    est = Estimate(0.0, 0.0, 0.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    want = Pose2(1.0, 2.0, 0.5).compose(rel)
    assert stack.reference(est, cmd, history) == (want.x_m, want.y_m, want.yaw_rad,
                                                  stack.v_ref)
    late = msgspec.structs.replace(cmd, basis_t_us=5_000)  # older than the history
    assert stack.reference(est, late, history) is None


# --- one source per parameter ---------------------------------------------------------------
def test_parameters_have_one_source():
    vp, cfg = VehicleParams(), load_config()
    assert cfg.vehicle.speed_kph == 22.0  # V_Ref: the run config only
    assert (cfg.operator.k1_radpm, cfg.operator.k2_s) == (LookaheadParams().k1_radpm,
                                                          LookaheadParams().k2_s)
    assert HumanModelParams().l_front_m == vp.l_front_m
    hold = SpeedHold()
    assert (hold.accel_min_mps2, hold.accel_max_mps2) == (vp.accel_min_mps2, vp.accel_max_mps2)
    assert (vp.accel_min_mps2, vp.accel_max_mps2) == (-3.0, 1.0)  # paper eq. inputConstraints2
    assert not any(hasattr(NmpcParams(), n) for n in (
        "steer_rate_max_radps", "accel_min_mps2", "accel_max_mps2", "steer_max_rad"))
    with pytest.raises(ValueError, match="accel_min_mps2"):
        VehicleParams(accel_min_mps2=0.5)


def test_nmpc_limits_come_from_the_vehicle(plant):
    """The QP's input bounds are the car's: a looser car lets the NMPC steer faster."""
    fast = Nmpc(plant.params.replace(steer_rate_max_radps=math.radians(40.0)), NmpcParams())
    assert fast.vp.steer_rate_max_radps == math.radians(40.0)
    from vehicle_side.nmpc import NmpcState
    x0 = np.array([0.0, 0.0, 0.0, 6.0, 0.0, 0.0, 0.0])
    _, res = fast.solve(NmpcState(), x0, (6.0, 3.0, 1.0), 6.0)
    assert math.radians(20.0) < abs(res.steer_rate_radps) <= math.radians(40.0) + 1e-9


def test_nmpc_weights_and_ekf_q_from_the_toml_config(monkeypatch, plant, tmp_path):
    q = list(Q_PAPER_DIAG)
    q[0] *= 4.0
    f = tmp_path / "run.toml"
    f.write_text(f'mode = "srpt-ekf"\n[vehicle.nmpc]\nsigma_lat_m = 0.2\n'
                 f'[vehicle.ekf]\nq_diag = {q!r}\n')
    cfg = load_config(f, ["vehicle.nmpc.sigma_yaw_rad=0.1"])
    assert cfg.vehicle.nmpc == NmpcWeights(sigma_lat_m=0.2, sigma_yaw_rad=0.1)
    assert cfg.vehicle.ekf.q_diag == tuple(q)
    assert load_config().vehicle.ekf == EkfConfig(Q_PAPER_DIAG)  # the paper's Q by default
    built = []
    monkeypatch.setattr(stack_mod, "Nmpc", lambda vp, p: built.append(p) or p)
    stack = VehicleStack.from_config(cfg, Track.default(), plant)
    assert built[0].weights == cfg.vehicle.nmpc
    assert stack.ekf_params.q_diag == tuple(q)
    assert tomllib.loads(to_toml(cfg))["vehicle"]["ekf"]["q_diag"] == q  # written back
    for bad, what in ((["vehicle.nmpc.sigma_lat_m=0"], "sigma_lat_m"),
                      (["vehicle.ekf.q_diag=[1.0, 2.0]"], "q_diag"),
                      (["vehicle.ekf.q_diag=[1, 1, 1, 1, 1, 1, 1, 1, -1]"], "q_diag"),
                      (['vehicle.ekf.q_diag=["a"]'], "q_diag"),
                      (["vehicle.nmpc.sigma_x=1"], "sigma_x")):
        with pytest.raises(ValueError, match=what):
            load_config(None, bad)


def test_one_toml_writer_round_trips_inf_and_lists():
    d = {"a": math.inf, "b": -math.inf, "c": [1.5, 2, [0.1, math.inf]], "n": 7, "t": True,
         "s": 'quote " back \\ new\nline ü \x7f', "skip": None,
         "x": {"y": {"z": 1e-300, "w": [0.1, 0.2]}, "empty": {}}, "q-key": (1.0, 2.0)}
    back = tomllib.loads(toml_dumps(d))
    want = {k: v for k, v in d.items() if v is not None}
    want["q-key"] = [1.0, 2.0]
    assert back == want
    nan = tomllib.loads(toml_dumps({"v": math.nan}))["v"]
    assert math.isnan(nan)
    cfg = load_config(None, ["vehicle.max_time_s=12.5"])
    assert load_config(None, [], **{}) != cfg
    from common.config import RunConfig, build
    assert build(RunConfig, tomllib.loads(to_toml(cfg))) == cfg
