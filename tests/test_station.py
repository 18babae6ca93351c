"""The operator station without a browser: the person's input, the dead-man, what is sent,
the settings, the server's access rule, the wall-clock-only rule."""

from __future__ import annotations

import json
import math
import urllib.error
import urllib.request

import pytest

from common.config import load_config
from common.pose import Pose2
from operator_side.human_model import HumanModelParams, decide_reference, reference_pose
from operator_side.station.config import (
    StationConfig,
    is_loopback,
    load_station_config,
    page_url,
)
from operator_side.station.pilot import (
    PilotParams,
    arc,
    engaged,
    parse_input,
    person_look_ahead,
    speed_cap,
    steer_command,
    usable,
)
from operator_side.station.server import StationServer
from tools.cli import main

SAMPLE = {"type": "input", "seq": 3, "steer": 0.5, "throttle": 1.0, "brake": 0.0,
          "active": True, "visible": True, "source": "keyboard", "page_t_ms": 1234.5,
          "key_epoch_ms": 1.7e12, "fps": 60.0}


def test_parse_input_takes_a_page_sample_and_names_a_bad_field():
    inp = parse_input(SAMPLE)
    assert (inp.seq, inp.steer, inp.throttle, inp.source) == (3, 0.5, 1.0, "keyboard")
    for key, bad in (("steer", 1.5), ("steer", float("nan")), ("throttle", -0.1),
                     ("seq", -1), ("seq", 1.0), ("active", 1), ("source", "mouse"),
                     ("fps", "60")):
        with pytest.raises(ValueError, match=f"input.{key}"):
            parse_input({**SAMPLE, key: bad})
    with pytest.raises(ValueError, match="JSON object"):
        parse_input([1, 2])
    with pytest.raises(ValueError, match="input.steer must be a finite number"):
        parse_input({**SAMPLE, "steer": 10**400})  # no float of it (was an OverflowError)


def test_dead_man_needs_an_active_control_on_a_visible_page_within_the_time():
    p = PilotParams(deadman_s=0.5)
    assert usable(parse_input(SAMPLE))
    assert not usable(parse_input({**SAMPLE, "active": False}))
    assert not usable(parse_input({**SAMPLE, "visible": False}))
    assert engaged(10.0, 9.5, p) and not engaged(10.0, 9.49, p)
    assert not engaged(10.0, -math.inf, p)


def test_lad_steer_is_the_axis_scaled_and_the_speed_the_throttle():
    p = PilotParams(steer_max_rad=0.6)
    steer, speed = steer_command(parse_input({**SAMPLE, "steer": -0.5, "throttle": 0.5}), 6.0,
                                 p)
    assert steer == pytest.approx(0.3) and speed == pytest.approx(3.0)  # left axis: + δ
    steer, speed = steer_command(parse_input({**SAMPLE, "steer": 1.0, "brake": 1.0}), 6.0, p)
    assert steer == pytest.approx(-0.6) and speed == 0.0
    assert speed_cap(parse_input(SAMPLE), 6.0) == 6.0  # full throttle: V_Ref, as the model


def test_arc_is_a_circle_and_a_straight_line_at_zero_curvature():
    q = arc(Pose2(1.0, 2.0, math.pi / 2), math.pi * 5.0 / 2, 1 / 5.0)  # a quarter, R = 5
    assert (q.x_m, q.y_m, q.yaw_rad) == pytest.approx((1.0 - 5.0, 2.0 + 5.0, math.pi))
    s = arc(Pose2(0.0, 0.0, 0.0), 7.0, 0.0)
    assert (s.x_m, s.y_m, s.yaw_rad) == (7.0, 0.0, 0.0)
    near = arc(Pose2(0.0, 0.0, 0.0), 7.0, 1e-12)
    assert (near.x_m, near.y_m) == pytest.approx((7.0, 0.5e-12 * 49.0), abs=1e-15)


def test_person_look_ahead_lies_l_ind_ahead_on_a_straight_and_bends_with_the_axis():
    human, p = HumanModelParams(), PilotParams(curvature_max_1pm=0.2)
    c = Pose2(10.0, 0.0, 0.0)
    look = person_look_ahead(c, 6.0, 0.0, 0.25, 0.0, human, p)
    assert look.predicted.x_m == pytest.approx(10.0 + 6.0 * 0.25)  # V_x·τ
    assert look.d.x_m == pytest.approx(10.0 + 6.0 * 0.25 + 6.0 * 1.0)  # + V_x·Δt_Horizon
    assert look.d.y_m == pytest.approx(0.0)
    right = person_look_ahead(c, 6.0, 0.0, 0.25, 1.0, human, p)
    assert right.curvature_1pm == -0.2 and right.d.y_m < -1.0 and right.d.yaw_rad < 0
    slow = person_look_ahead(c, 0.0, 0.0, 0.25, 0.0, human, p)
    assert slow.d.x_m == pytest.approx(10.0 + human.l_front_m)  # the l_F floor


def test_reference_pose_is_the_human_models_for_the_same_d():
    from common.track import Track

    track = Track.default()
    actual, est = Pose2(20.0, 1.0, 0.1), Pose2(20.3, 0.8, 0.12)
    for frame in ("global", "relative"):
        dec = decide_reference(track, actual, est, 6.0, 0.27, HumanModelParams(frame=frame))
        assert reference_pose(actual, est, dec.d, frame) == dec.pose


def test_station_config_requires_a_token_when_exposed_and_names_bad_settings(tmp_path):
    assert not StationConfig().exposed and StationConfig().resolved().token == ""
    exposed = StationConfig(host="0.0.0.0").resolved()
    assert exposed.exposed and len(exposed.token) >= 16
    assert StationConfig(host="0.0.0.0").resolved().token != exposed.token  # per run
    assert not StationConfig(host="::1").exposed and StationConfig(host="host.lan").exposed
    assert page_url("0.0.0.0", 8765, "abc") == "http://127.0.0.1:8765/?token=abc"
    f = tmp_path / "station.toml"
    f.write_text('port = 9000\n[gamepad]\nthrottle = "axis:2:invert"\n[pilot]\ndeadman_s = 0.3\n')
    cfg = load_station_config(f, host="0.0.0.0")
    assert (cfg.port, cfg.host, cfg.pilot.deadman_s) == (9000, "0.0.0.0", 0.3)
    assert cfg.gamepad.page()["throttle"] == {"kind": "axis", "index": 2, "invert": True}
    for text, match in (('[gamepad]\nbrake = "pedal"\n', "gamepad.brake"),
                        ("[pilot]\ndeadman_s = 0\n", "deadman_s"),
                        ("colour = 1\n", "unknown setting"),
                        ('token = "short"\n', "token")):
        f.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_station_config(f)
    written = tmp_path / "written.toml"
    exposed.write(written)
    assert written.stat().st_mode & 0o077 == 0
    assert load_station_config(written) == exposed


def _get(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_server_with_a_token_refuses_requests_without_it():
    server = StationServer("127.0.0.1", 0, "t" * 24, lambda obj, t: None, lambda: {})
    server.start()
    try:
        base = f"http://127.0.0.1:{server.port}/"
        assert _get(base)[0] == 403
        assert _get(base + "static/station.js")[0] == 403
        assert _get(base + "?token=" + "x" * 24)[0] == 403
        status, text = _get(server.url)
        assert status == 200 and "station.js" in text
        assert _get(base + "static/station.js?token=" + "t" * 24)[0] == 200
        assert _get(base + "static/nothing.js?token=" + "t" * 24)[0] == 404
        assert server.refused == 3
    finally:
        server.close()


def test_loopback_server_answers_only_for_a_loopback_host():
    """No token on loopback, so no other name: a page elsewhere whose name resolves to
    127.0.0.1 (DNS rebinding) is refused."""
    server = StationServer("127.0.0.1", 0, "", lambda obj, t: None, lambda: {})
    server.start()
    try:
        base = f"http://127.0.0.1:{server.port}/"
        for host, status in ((f"127.0.0.1:{server.port}", 200),
                             (f"localhost:{server.port}", 200),
                             (f"[::1]:{server.port}", 200),
                             (f"evil.example:{server.port}", 403), ("10.0.0.1", 403)):
            req = urllib.request.Request(base, headers={"Host": host})
            try:
                with urllib.request.urlopen(req, timeout=5) as r:
                    got = r.status
            except urllib.error.HTTPError as exc:
                got = exc.code
            assert got == status, host
        assert server.refused == 2
    finally:
        server.close()
    assert is_loopback("127.0.0.2") and is_loopback("[::1]") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("car.local")  # noqa: S104


def test_the_page_may_not_be_framed_and_bad_json_keeps_the_socket():
    """Every response forbids framing (keys typed into a frame would drive the car); a
    websocket message nested 5000 deep (a RecursionError in json) is a bad message, and the
    socket stays open: a ping after it is answered."""
    import asyncio

    import aiohttp

    server = StationServer("127.0.0.1", 0, "", lambda obj, t: None, lambda: {})
    server.start()
    base = f"http://127.0.0.1:{server.port}/"

    async def talk():
        async with aiohttp.ClientSession() as s:
            async with s.get(base) as r:
                headers = dict(r.headers)
            async with s.ws_connect(base + "ws", origin=base.rstrip("/")) as ws:
                assert json.loads((await ws.receive()).data)["type"] == "hello"
                await ws.send_str("[" * 5000 + "]" * 5000)
                await ws.send_str(json.dumps({"type": "ping", "t": 7}))
                while True:
                    msg = json.loads((await ws.receive(timeout=10)).data)
                    if msg["type"] == "pong":
                        return headers, msg

    try:
        headers, pong = asyncio.run(talk())
    finally:
        server.close()
    assert headers["X-Frame-Options"] == "DENY"
    assert headers["Content-Security-Policy"] == "frame-ancestors 'none'"
    assert pong["t"] == 7 and server.bad_messages == 1


def test_server_publishes_from_another_thread_without_a_page():
    server = StationServer("127.0.0.1", 0, "", lambda obj, t: None, lambda: {})
    server.start()
    try:
        server.publish({"type": "view", "t_s": 1.0})  # no page: nothing waits
        assert _get(server.url)[0] == 200
    finally:
        server.close()
    server.publish({"type": "view", "t_s": 2.0})  # after close: still no error


def test_station_refuses_the_virtual_clock(capsys, tmp_path):
    from common.transport import InMemoryBus
    from operator_side.station.node import StationNode

    cfg = load_config(None, (), clock="virtual")
    with pytest.raises(ValueError, match="wall clock"):
        StationNode(cfg, InMemoryBus().transport(), None, None, StationConfig(port=0))
    assert main(["station", "--clock", "virtual"]) == 2
    assert "wall clock only" in capsys.readouterr().err
    conf = tmp_path / "run.toml"
    conf.write_text('clock = "virtual"\n')
    assert main(["station", "--config", str(conf)]) == 2
    assert main(["run", "--operator", "human", "--clock", "virtual"]) == 2
    assert "wall clock only" in capsys.readouterr().err


def test_hello_geometry_is_json_and_has_the_courses_features():
    from common.track import Track
    from operator_side.station.node import track_geometry

    g = json.loads(json.dumps(track_geometry(Track.default())))
    assert [r["name"] for r in g["regions"]] == list("ABCDEFGH")
    assert len(g["cones"]) == 7 and g["edges"] is None  # the paper's course has no width
    assert len(g["wind"]) > 5 and all(len(w) == 4 for w in g["wind"])
    assert g["regions"][6]["mu"] == 0.33


def test_hello_geometry_has_road_edges_where_the_track_has_a_width():
    from importlib import resources

    from common.track_csv import load_csv_track
    from operator_side.station.node import track_geometry

    with resources.as_file(resources.files("common").joinpath(
            "data", "survey_example.csv")) as path:
        track = load_csv_track(path)
    g = track_geometry(track)
    left, right = (g["edges"][k] for k in ("left", "right"))
    assert len(left) == len(right) > 10
    (lx, ly), (rx, ry) = left[5], right[5]
    assert math.hypot(lx - rx, ly - ry) == pytest.approx(3.5, abs=0.05)  # width_m = 3.5
