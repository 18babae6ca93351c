"""The distributed runtime: determinism across transports, safety, links (issue 3)."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import msgspec
import pytest

from common import keys
from common.auth import Auth
from common.config import load_config
from common.runtime import read_log
from tools import runner

V_REF = 22 / 3.6
SHORT = ["vehicle.s_end_m=75.0"]  # A, B and the start of C: ~12 s simulated


def same(a, b) -> bool:
    """Equal values, NaN equal to NaN (a region the lap did not reach has NaN scores)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return a == b


def compare_runs(a: dict, b: dict) -> None:
    """Two summaries and trajectories are identical but for wall time and naming."""
    skip = set(runner.WALL_FIELDS) | {"transport", "run_id", "run_dir"}
    for key in a:
        if key not in skip:
            assert same(a[key], b[key]), key
    ta = (Path(a["run_dir"]) / "vehicle_traj.csv").read_bytes()
    tb = (Path(b["run_dir"]) / "vehicle_traj.csv").read_bytes()
    assert ta == tb


def test_inprocess_lap_without_delay(tmp_path):
    cfg = load_config(None, [], mode="lad",
                      transport="inprocess", delay="none", out_dir=str(tmp_path))
    s = runner.run(cfg)
    assert s["completed"] and not s["off_course"]
    assert set(s["regions"]) == set("ABCDEFGH")
    assert s["dy_max_m"] < 1.0  # the look-ahead driver cuts corners by < 1 m
    assert s["steer_rate_max_radps"] <= math.radians(20.0) + 1e-9
    assert s["speed_max_mps"] < V_REF + 0.05
    assert s["safe_stops"] == 0
    m = s["messages"]
    assert m["dropped"] == 0 and m["rejected"] == 0
    # 30 Hz both ways over ~71 s, nothing lost below the proxy.
    assert m["sent"] == pytest.approx(2 * 30 * s["sim_time_s"], rel=0.02)
    never_late = {"overruns": 0, "worst_late_ms": 0.0}  # the virtual clock does not wait
    assert s["clock_stats"] == {"vehicle": never_late, "operator": never_late}
    run_dir = Path(s["run_dir"])
    for name in ("config.toml", "vehicle.log", "operator.log", "netem.log",
                 "vehicle_traj.csv", "summary.json", "netem_stats.json"):
        assert (run_dir / name).stat().st_size > 0, name
    sent = [r for r in read_log(run_dir / "vehicle.log") if r[1] == "tx" and "/state" in r[2]]
    assert len(sent) == s["messages"]["sent"] // 2


def test_same_seed_same_run_and_seed_matters(tmp_path):
    runs = [runner.run(load_config(None, SHORT, mode="lad", transport="inprocess", delay="paper",
                                   seed=seed, out_dir=str(tmp_path))) for seed in (7, 7, 8)]
    compare_runs(runs[0], runs[1])
    assert runs[0]["dy_rms_m"] != runs[2]["dy_rms_m"]


@pytest.mark.slow
def test_zenoh_processes_equal_inprocess(tmp_path):
    """Three processes over Zenoh on loopback give exactly the in-process run."""
    common = dict(delay="paper", seed=3, out_dir=str(tmp_path))
    a = runner.run(load_config(None, SHORT, mode="lad", transport="inprocess", **common))
    b = runner.run(load_config(None, SHORT, mode="lad", transport="zenoh", **common))
    assert b["transport"] == "zenoh" and b["messages"]["sent"] > 600
    compare_runs(a, b)
    stats_a = json.loads((Path(a["run_dir"]) / "netem_stats.json").read_text())
    stats_b = json.loads((Path(b["run_dir"]) / "netem_stats.json").read_text())
    for d in ("downlink", "uplink"):
        assert stats_a[d]["delay_s"] == stats_b[d]["delay_s"]


def test_reordered_deliveries_keep_the_newest(tmp_path):
    link = tmp_path / "reorder.toml"
    link.write_text("""
[downlink.delay]
model = "constant"
value_s = 0.2
[downlink.reorder]
prob = 0.3
extra_delay_s = 0.05
[uplink.delay]
model = "constant"
value_s = 0.06
[uplink.reorder]
prob = 0.3
extra_delay_s = 0.05
""")
    s = runner.run(load_config(None, ["vehicle.s_end_m=40.0"], mode="lad", transport="inprocess",
                               delay=str(link), out_dir=str(tmp_path)))
    assert s["messages"]["stale"] > 20  # overtaken messages are counted and not applied
    assert s["completed"]


def test_lossy_uplink_triggers_safe_stop_and_resume(tmp_path):
    # The uplink goes dark for a stretch: a Gilbert-Elliott channel with long bad bursts.
    link = tmp_path / "outage.toml"
    link.write_text("""
[uplink.delay]
model = "constant"
value_s = 0.06
[uplink.loss]
model = "gilbert_elliott"
p_good_to_bad = 0.01
p_bad_to_good = 0.01
""")
    s = runner.run(load_config(None, ["vehicle.max_time_s=40.0", "vehicle.off_course_m=0.0"],
                               mode="lad", transport="inprocess", delay=str(link), seed=2,
                               out_dir=str(tmp_path)))
    assert s["safe_stops"] >= 1 and s["messages"]["dropped"] > 0
    events = json.loads((Path(s["run_dir"]) / "vehicle_result.json").read_text())["events"]
    kinds = [e[1] for e in events]
    assert "safe_stop" in kinds and "resume" in kinds
    assert s["accel_min_mps2"] >= -3.0  # a safe stop never brakes harder than a_min


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown setting"):
        load_config(None, ["vehicle.sped_kph=3"])
    with pytest.raises(ValueError, match="clock"):
        load_config(None, [], mode="lad", clock="sundial")
    with pytest.raises(ValueError, match="unknown link preset"):
        runner.run(load_config(None, [], mode="lad", transport="inprocess", delay="warp",
                               out_dir=str(tmp_path)))


@pytest.mark.slow
def test_killed_operator_stops_the_car_and_restart_resumes(tmp_path):
    """Wall clock, three processes: kill -9 the operator mid-run, then start a new one."""
    import signal
    import subprocess

    cfg = load_config(None, ["vehicle.max_time_s=14.0", "vehicle.off_course_m=0.0"],
                      mode="lad", clock="wall", delay="paper",
                      out_dir=str(tmp_path))
    cfg, run_dir = runner.prepare_run(cfg)
    ring = runner.run_keyring(cfg)
    procs = {r: subprocess.Popen(runner.node_command(r, run_dir), env=runner.node_env(ring, r),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for r in ("netem", "vehicle", "operator")}
    try:
        traj = run_dir / "vehicle_traj.csv"

        def sim_time() -> float:
            lines = traj.read_text().splitlines() if traj.exists() else []
            return float(lines[-1].split(",")[0]) if len(lines) > 1 else 0.0

        deadline = time.monotonic() + 40
        while sim_time() < 3.0:
            assert time.monotonic() < deadline, "vehicle did not start"
            time.sleep(0.1)
        procs["operator"].send_signal(signal.SIGKILL)
        t_kill = time.time() - cfg.wall_origin_unix_us / 1e6  # on the run's timeline
        procs["operator"].wait()
        while sim_time() < 7.0:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        t_restart = time.time() - cfg.wall_origin_unix_us / 1e6
        procs["operator"] = subprocess.Popen(runner.node_command("operator", run_dir),
                                             env=runner.node_env(ring, "operator"),
                                             stdout=subprocess.DEVNULL,
                                             stderr=subprocess.DEVNULL)
        assert procs["vehicle"].wait(timeout=40) == 0
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    result = json.loads((run_dir / "vehicle_result.json").read_text())
    late = result["clock_stats"]  # the wall loop's count
    assert late["overruns"] >= 0 and late["worst_late_ms"] >= 0.0
    events = result["events"]
    # After the kill (the vehicle sees the operator's liveliness token go): exactly one safe
    # stop, by the watchdog on the first 10 ms tick more than 0.5 s after the last valid
    # uplink message (its event says how long), then the resume once the new operator
    # sends. Before the kill, a starved run on an overloaded machine may have had a stop
    # and resume of its own (the watchdog doing its job); an idle machine has none.
    i_lost = next(i for i, e in enumerate(events)
                  if e[1] == "peer_lost" and e[2].startswith("operator"))
    i_resume = next(i for i in range(i_lost, len(events)) if events[i][1] == "resume")
    stops = [e for e in events[i_lost - 1:i_resume] if e[1] == "safe_stop"]
    assert len(stops) == 1
    t_stop, t_resume = stops[0][0] / 1e6, events[i_resume][0] / 1e6
    assert 3.0 < t_stop < t_resume  # killed at t ≥ 3 s, restarted at t ≥ 7 s
    print(f"\n[figure] operator SIGKILLed: safe stop {t_stop - t_kill:.3f} s after the kill; "
          f"restarted: resume {t_resume - t_restart:.3f} s after the new process started")
    silent_ms = int(re.search(r"no valid uplink message for (\d+) ms", stops[0][2]).group(1))
    assert 500 < silent_ms <= 510
    import numpy as np

    d = np.genfromtxt(run_dir / "vehicle_traj.csv", delimiter=",", names=True)
    stopped = d["speed_mps"][(d["t_s"] > t_stop + 3.5) & (d["t_s"] < t_resume)]
    assert stopped.size and np.max(stopped) < 0.2  # standing still while unattended
    assert np.max(d["speed_mps"][d["t_s"] > t_resume + 3.0]) > 3.0  # and driving again
    assert np.max(np.abs(d["dy_m"])) < 2.0  # holding the lane meanwhile


# --- run logs and telemetry (no wall-clock assertions) -------------------------------------
def test_run_log_loses_nothing_on_close_flush_or_garbage_collection(tmp_path):
    from common.runtime import RunLog

    recs = [(i, "tx", f"k/{i}", bytes([i]) * i) for i in range(50)]
    log = RunLog(tmp_path / "a.log", flush_interval_s=3600.0)
    for r in recs[:20]:
        log.write(*r)
    log.flush()
    assert read_log(tmp_path / "a.log") == recs[:20]  # on disk before the close
    for r in recs[20:]:
        log.write(*r)
    log.close()
    log.close()  # idempotent
    log.write(*recs[0])  # after the close: ignored
    assert read_log(tmp_path / "a.log") == recs

    log = RunLog(tmp_path / "b.log", flush_interval_s=3600.0)
    for r in recs:
        log.write(*r)
    del log  # never closed: written when collected
    assert read_log(tmp_path / "b.log") == recs

    log = RunLog(tmp_path / "c.log", flush_interval_s=0.0)  # every record at once
    for i, r in enumerate(recs):
        log.write(*r)
        assert len(read_log(tmp_path / "c.log")) == i + 1
    log.close()
    RunLog(None).write(*recs[0])  # no file: nothing to do


def test_killed_process_keeps_every_record_written_before_its_last_flush(tmp_path):
    import subprocess
    import sys

    code = ("import os, signal\nfrom common.runtime import RunLog\n"
            f"log = RunLog({str(tmp_path / 'k.log')!r}, flush_interval_s=3600.0)\n"
            "for i in range(30): log.write(i, 'rx', 'k', b'x' * i)\n"
            "log.flush()\n"
            "for i in range(30, 40): log.write(i, 'rx', 'k', b'x' * i)\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], cwd=root, check=False,
                   env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
    assert [r[0] for r in read_log(tmp_path / "k.log")] == list(range(30))


def test_telemetry_is_built_only_for_a_listener_and_counts_every_sample():
    from common import keys
    from common.clock import VirtualClock
    from common.messages import decode
    from common.runtime import Node
    from common.transport import InMemoryBus

    class Quiet(Node):
        name = "vehicle"

        def next_tick_us(self):
            return None

        def tick(self, t_us, delivered):
            pass

    bus = InMemoryBus()
    node = Quiet(bus.transport(), "r1", VirtualClock(), None, Auth.for_tests("r1"))
    calls = []

    def values():
        calls.append(1)
        return {"a": 1.0}

    assert not node.wants_telemetry("ch")
    node.telemetry(0, "ch", values)
    node.telemetry(1, "ch", {"a": 2.0})
    assert calls == []
    got = []
    bus.transport().subscribe(keys.telemetry("r1"), lambda k, p: got.append((k, decode(p))))
    assert node.wants_telemetry("ch")
    node.telemetry(2, "ch", values)
    node.telemetry(3, "ch", {"a": 3})
    assert calls == [1]
    assert [(k, m.seq, m.t_send_us, m.values) for k, m in got] == [
        ("srpt/r1/telemetry/vehicle/ch", 2, 2, {"a": 1.0}),
        ("srpt/r1/telemetry/vehicle/ch", 3, 3, {"a": 3.0})]


def test_outbox_carries_the_steps_promise_in_its_last_data_message():
    """Virtual clock: a queued data message waits for the end of its step and carries the
    promise (no clock after it); an earlier one in the same step goes as it is; a step
    without data sends a clock only when the promise moves on; the wall clock sends at
    once."""
    from common.messages import Clock, SteerCommand, decode
    from common.runtime import Outbox, RunLog
    from common.transport import InMemoryBus

    bus = InMemoryBus()
    got = []
    auth = Auth.for_tests("r", "operator")
    bus.transport().subscribe(keys.stream("r", keys.UP, keys.TX),
                              lambda k, p: got.append(decode(p[:-32])))  # its two tags off

    def cmd(seq):
        return SteerCommand(sender="operator", seq=seq, t_send_us=1000 * seq, steer_rad=0.0,
                            speed_mps=6.0, basis_seq=-1, basis_t_us=0)

    box = Outbox(bus.transport(), "r", keys.UP, "operator", RunLog(None), auth,
                 hold_for_promise=True)
    box.queue(cmd(0))
    assert got == []
    box.end_step(0, 33_333)
    assert got == [msgspec.structs.replace(cmd(0), next_send_us=33_333)]
    box.end_step(33_333, 33_333)  # nothing sent, the promise unchanged: no clock
    assert len(got) == 1
    box.end_step(33_333, 66_667)  # nothing sent, the promise moved on: a clock
    assert isinstance(got[-1], Clock) and got[-1].next_send_us == 66_667
    box.queue(cmd(1))
    box.queue(cmd(2))
    assert got[-1] == cmd(1)  # the earlier message of the step goes without a promise
    box.end_step(66_667, 100_000)
    assert got[-1] == msgspec.structs.replace(cmd(2), next_send_us=100_000)
    box.queue(cmd(3))
    box.flush()
    assert got[-1] == cmd(3) and (box.sent, box.clocks) == (4, 1)
    wall = Outbox(bus.transport(), "r", keys.UP, "operator", RunLog(None), auth)
    wall.queue(cmd(4))
    assert got[-1] == cmd(4)


# --- clocks and synchronisation as objects ---------------------------------------------------
def test_wall_clock_counts_ticks_that_start_late_and_the_virtual_clock_never_waits():
    from common.clock import VirtualClock, WallClock, make_clock

    wall = WallClock(tolerance_us=10**9)  # nothing counts as late but the past below
    wall.start()
    assert wall.origin_unix_us > 0
    wall.wait_until(wall.now_us() - 5 * 10**8)  # a tick 500 s in the past: returns at once
    assert wall.stats()["overruns"] == 0 and wall.stats()["worst_late_ms"] >= 5e5
    strict = WallClock(origin_unix_us=wall.origin_unix_us, tolerance_us=0)
    strict.wait_until(-1_000_000)
    strict.wait_until(-2_000_000)
    assert strict.stats()["overruns"] == 2 and strict.ticks == 2
    v = VirtualClock()
    v.wait_until(10**12)  # at once
    v.advance(40_000)
    assert v.now_us() == 40_000 and v.stats() == {"overruns": 0, "worst_late_ms": 0.0}
    assert (make_clock("virtual").conservative, make_clock("wall").conservative) == (True, False)
    with pytest.raises(ValueError, match="clock"):
        make_clock("sundial")


def test_sync_horizons_promises_and_peer_loss():
    from common.messages import Clock
    from common.sync import NEVER, Horizon, LinkHorizon, Promise, due, released

    link = LinkHorizon(200_000)
    assert (link.horizon(33_333), link.horizon(NEVER)) == (233_333, NEVER)
    h = Horizon()
    assert not h.reached(0)
    h.on_clock(link.clock("netem", 0, 0, 33_333, False))
    assert h.reached(233_333) and not h.reached(233_334)
    h.on_clock(Clock(sender="netem", seq=1, t_send_us=0, next_send_us=0, horizon_us=5,
                     final=False))
    assert h.horizon_us == 233_333  # a horizon never goes back
    h.on_clock(link.clock("netem", 2, 0, NEVER, True))
    assert h.final and h.reached(NEVER)
    p = Promise()
    assert p.moved_on(0)
    p.clock("vehicle", 0, 0, 10_000)
    assert not p.moved_on(10_000) and p.moved_on(20_000)

    class D:
        def __init__(self, t):
            self.t_deliver_us = t

    now, later = due([D(5), D(10), D(11)], 10)
    assert [d.t_deliver_us for d in now] == [5] and [d.t_deliver_us for d in later] == [10, 11]

    class Watch:
        seen = {"a", "b"}
        alive_now = {"a"}

        def alive(self, n):
            return n in self.alive_now

    assert released(Watch(), ("a", "b")) and not released(Watch(), ("a", "c"))
    assert not released(None, ("a",))


def test_the_runtime_knows_no_node_names():
    """Two nodes named freely, with a relay of their own in the middle: the inboxes depend
    on the peers their node names, and the virtual run is ready, ticks and ends."""
    from common.clock import VirtualClock
    from common.messages import SteerCommand
    from common.runtime import Node, run_virtual_inprocess
    from common.transport import InMemoryBus
    from netem.models import LinkConfig
    from netem.proxy import ProxyNode

    class Mid(ProxyNode):  # the proxy under another name, zero delay both ways
        name = "mid"

    class Ping(Node):
        def __init__(self, transport, name, peer, rx, tx):
            self.name, self.peers, self.relays = name, (peer, "mid"), ("mid",)
            super().__init__(transport, "r", VirtualClock(), None, Auth.for_tests("r"))
            self.inbox = self.add_inbox(rx, (SteerCommand,))
            self.out = self.add_outbox(tx)
            self.k, self.got = 0, []

        def next_tick_us(self):
            return None if self.k >= 5 else self.k * 10_000

        def tick(self, t_us, delivered):
            self.got += [d.msg.seq for ds in delivered.values() for d in ds]
            self.out.queue(SteerCommand(sender=self.name, seq=self.out.next_seq(),
                                        t_send_us=t_us, steer_rad=0.0, speed_mps=1.0,
                                        basis_seq=-1, basis_t_us=0))
            self.k += 1

    bus = InMemoryBus()
    mid = Mid(bus.transport(), "r", VirtualClock(), LinkConfig(), LinkConfig(), 1,
              auth=Auth.for_tests("r", "netem"))
    a = Ping(bus.transport(), "alpha", "beta", keys.DOWN, keys.UP)
    b = Ping(bus.transport(), "beta", "alpha", keys.UP, keys.DOWN)
    mid.start()
    run_virtual_inprocess([a, b])
    for n in (a, b, mid):
        n.close()
    # (seq 0 is the first promise, a clock) each message taken at the tick after its stamp
    assert a.got == [1, 2, 3, 4] and b.got == [1, 2, 3, 4]
    assert a.inbox.depends_on == ("beta", "mid") and a.clock_stats()["overruns"] == 0


def test_a_stop_ends_the_virtual_run_even_while_one_node_runs_ahead():
    """A node that is always ready (as an operator whose downlink delay is long: it may run
    that far ahead) does not keep the round-robin from seeing the stop."""
    import threading

    from common.runtime import run_virtual_inprocess

    stop = threading.Event()

    class Ahead:  # the part of Node that run_virtual_inprocess uses
        steps = 0
        start = announce = finish = lambda self: None
        peers_present = ready = lambda self, *a: True

        def next_tick_us(self):  # (a run the stop did not end ends here: fails, no hang)
            return self.steps * 10_000 if self.steps < 100_000 else None

        def step(self, t_us):
            self.steps += 1
            if self.steps == 1000:
                stop.set()

    node = Ahead()
    run_virtual_inprocess([node], stop)
    assert node.steps == 1000


@pytest.mark.parametrize("mode", ["lad", "srpt-actual"])
def test_the_operator_keeps_its_promises_and_sends_few_clocks(tmp_path, mode):
    """The operator promises its next decision, not its next tick (it decides only on a
    newer state): every data message comes at or after the promise of the message before
    it, and clocks are rare (a promise of the next tick would need one per tick
    without a decision: ~550 a lap for ~1650 references). A clock may go out any time."""
    s = runner.run(load_config(None, SHORT, mode=mode, transport="inprocess", delay="paper",
                               seed=1, out_dir=str(tmp_path)))
    decoder = msgspec.msgpack.Decoder()
    up = [decoder.decode(p) for _, d, k, p in read_log(Path(s["run_dir"]) / "operator.log")
          if d == "tx" and "/up/" in k]
    clocks = [m for m in up if m["type"] == "clock"]
    data = len(up) - len(clocks)
    assert data > 200
    promised = 0
    for m in up:
        if m["type"] != "clock":  # data comes no earlier than the last promise said
            assert m["t_send_us"] >= promised, (promised, m)
        promised = m["next_send_us"]
    assert len(clocks) < data / 10
