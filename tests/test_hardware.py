"""The real-robot bridge against emulated 3pi robots, a simulated camera and synthetic images."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

serial = pytest.importorskip("serial")

from formation_env.hardware.camera import ReplaySource, SimulatedCamera  # noqa: E402
from formation_env.hardware.clock import SimulatedClock  # noqa: E402
from formation_env.hardware.emulator import Emulated3pi, parse_commands, stops_in  # noqa: E402
from formation_env.hardware.env import LeaderInput  # noqa: E402
from formation_env.hardware.harness import emulated_run  # noqa: E402
from formation_env.hardware.link import STOP_BYTES, Link, LinkError, LinkTimeout, motor_bytes  # noqa: E402
from formation_env.hardware.log import RunLog, read_log  # noqa: E402
from formation_env.hardware.safety import SafetyLimits, SafetyStop  # noqa: E402
from formation_env.hardware.wheels import WheelCalibration, WheelMapper, load_config  # noqa: E402
from formation_env.robot import saturate_common, wheel_speeds  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def robot():
    emu = Emulated3pi()
    url = emu.start_pty()
    link = Link(url, "r", timeout=0.1).open()
    yield emu, link
    link.close()
    emu.close()


def settled(emu, link):
    assert emu.wait_received(link.bytes_written, 1.0)
    return bytes(emu.received)


# --- the protocol, byte for byte ------------------------------------------------------------
def test_motor_commands_byte_for_byte(robot):
    emu, link = robot
    assert motor_bytes(10, 20) == bytes([0xC1, 10, 0xC5, 20])
    assert motor_bytes(-10, 20) == bytes([0xC2, 10, 0xC5, 20])
    assert motor_bytes(10, -127) == bytes([0xC1, 10, 0xC6, 127])
    assert motor_bytes(-1, -2) == bytes([0xC2, 1, 0xC6, 2])
    assert STOP_BYTES == bytes([0xC1, 0, 0xC5, 0])
    with pytest.raises(ValueError):
        motor_bytes(128, 0)
    link.motors(-30, 45)
    link.stop()
    assert settled(emu, link) == bytes([0xC2, 30, 0xC5, 45, 0xC1, 0, 0xC5, 0])
    assert (emu.left_byte, emu.right_byte) == (0, 0)
    assert link.stops_sent == 1


def test_handshake_and_battery_byte_for_byte(robot):
    emu, link = robot
    emu.battery_mv = 0x1234
    assert link.handshake() == "3pi1.1"
    assert link.battery_mv() == 0x1234  # u16 little-endian
    assert settled(emu, link) == bytes([0x81, 0xB1])
    assert emu.replies == b"3pi1.1" + bytes([0x34, 0x12])


def test_old_signature_accepted_and_wrong_signature_refused():
    for signature, ok in ((b"3pi1.0", True), (b"xyz9.9", False)):
        with Emulated3pi(signature=signature) as emu:
            with Link(emu.start_pty(), timeout=0.05, retries=0) as link:
                if ok:
                    assert link.handshake() == "3pi1.0"
                else:
                    with pytest.raises(LinkError, match="no 3pi signature"):
                        link.handshake()


def test_reply_timeout_is_link_timeout(robot):
    emu, link = robot
    emu.silent = True
    with pytest.raises(LinkTimeout):
        link.battery_mv()
    with pytest.raises(LinkTimeout):
        link.handshake()
    emu.silent = False
    emu.reply_delay = 0.02  # slow but within the timeout
    assert link.battery_mv() == 4900


def test_resynchronisation_after_garbage(robot):
    emu, link = robot
    emu.send_garbage(b"\x00\x7f3pi\xff garbage")  # unasked bytes in the input buffer
    time.sleep(0.02)
    assert link.battery_mv() == 4900
    emu.garbage_before_reply = b"\x01\x02noise3pi1"  # garbage in front of the signature
    assert link.handshake() == "3pi1.1"
    emu.drop_next(1)  # the robot loses a motor command's command byte: the data byte is ignored
    link.motors(50, 50)
    link.motors(20, -20)  # the next command byte re-frames the robot's parser
    settled(emu, link)
    assert (emu.left_byte, emu.right_byte) == (20, -20)
    emu.drop_next(2)  # a lost data byte: the next command byte is a new command
    link.motors(60, 60)
    link.motors(5, 6)
    settled(emu, link)
    assert (emu.left_byte, emu.right_byte) == (5, 6)


def test_tcp_transport_and_loop_url():
    with Emulated3pi() as emu:
        url = emu.start_tcp()
        assert url.startswith("socket://")
        with Link(url) as link:
            assert link.handshake() == "3pi1.1"
            assert link.battery_mv() == 4900
    with Link("loop://", timeout=0.05, retries=0) as link:  # an echo is not a robot
        link.motors(3, 4)
        with pytest.raises(LinkError):
            link.handshake()


def test_parse_commands_like_the_firmware():
    stream = bytes([0x00, 0xC1, 5, 0xC5, 0xB8, 2, 65, 66, 0xC6, 7, 0x81])
    assert parse_commands(stream) == [(0xC1, b"\x05"), (0xB8, b"\x02AB"), (0xC6, b"\x07"), (0x81, b"")]
    assert stops_in(STOP_BYTES * 2) == 2


# --- wheel bytes and calibration -----------------------------------------------------------
def test_wheel_bytes_follow_the_calibration():
    cal = WheelCalibration(wheel_base=0.08, speed_per_byte=0.0075, b0=8, v_stop=0.004, right_direction=-1)
    m = WheelMapper(cal)
    assert m.bytes_for(0.0, 0.0) == (0, 0)
    assert m.bytes_for(0.003, 0.0) == (0, 0)  # stop zone
    left, right = m.bytes_for(0.15, 0.0)
    assert left == round(8 + 0.15 / 0.0075) == 28 and right == -28  # right motor wired backwards
    vr, vl = wheel_speeds(0.1, 2.0, 0.08)
    c = m.command(0.1, 2.0)
    assert (c.left, -c.right) == (cal.byte_for(vl), cal.byte_for(vr))
    big = m.command(2.0, 10.0)  # saturates by one common factor, curvature kept
    vr, vl, f = saturate_common(*wheel_speeds(2.0, 10.0, 0.08), cal.wheel_limit)
    assert big.factor == pytest.approx(f) and abs(big.right) == 127 or abs(big.right) <= 127
    assert big.v_right / big.v_left == pytest.approx(vr / vl)
    assert m.bytes_for(-0.15, 0.0) == (-28, 28)


def test_config_files_toml_and_json(tmp_path):
    toml = tmp_path / "robots.toml"
    toml.write_text(textwrap.dedent("""
        arena = 1.2
        [defaults]
        speed_per_byte = 0.007
        [[robots]]
        name = "leader"
        port = "/dev/ttyUSB0"
        marker_id = 3
        [[robots]]
        name = "f1"
        port = "socket://127.0.0.1:7001"
        marker_id = 4
        b0 = 9.5
        right_direction = -1
        marker_heading_offset = 0.1
    """))
    cfg = load_config(toml)
    assert cfg.arena == 1.2 and [r.marker_id for r in cfg.robots] == [3, 4]
    assert cfg.robots[1].calibration.b0 == 9.5 and cfg.robots[1].calibration.speed_per_byte == 0.007
    js = tmp_path / "robots.json"
    js.write_text(json.dumps(cfg.as_dict()))
    assert load_config(js) == cfg
    js.write_text(json.dumps({"robots": [{"name": "a", "wheel_bas": 0.08}]}))
    with pytest.raises(ValueError, match="unknown keys"):
        load_config(js)


# --- the env on emulated robots ---------------------------------------------------------------
def nf_episode(run, steps=None, on_step=None):
    from baselines import NavigationFunctionPolicy

    env = run.env
    policy = NavigationFunctionPolicy.for_env(env)
    obs, infos = env.reset(seed=0)
    policy.reset()
    k = 0
    while env.agents and (steps is None or k < steps):
        if on_step is not None:
            on_step(k)
        obs, rewards, terms, truncs, infos = env.step(policy(obs))
        k += 1
    return infos


def test_nf_baseline_forms_the_triangle_through_emulated_robots(tmp_path):
    with emulated_run(leader="stop", init="random", max_cycles=500, noise=0.002, heading_noise=0.01,
                      latency=0.1, log_path=tmp_path / "run.jsonl") as run:
        from formation_env.hardware.env import RealFormationEnv
        from formation_env.leader_follower_v0 import LeaderFollowerEnv

        assert isinstance(run.env, RealFormationEnv) and isinstance(run.env, LeaderFollowerEnv)
        assert run.env.spec.dynamics == "real" and run.env.spec.robot.motor_lag == 0.0
        start = run.env.poses()
        infos = nf_episode(run)
        errors = [i["local_error"] for i in infos.values()]
        assert max(errors) < 0.05, errors
        # the robots really moved (reset does not teleport): from the random start
        assert max(math.dist(a[:2], b[:2]) for a, b in zip(start, run.env.poses())) > 0.05
    for emu in run.fleet.robots:
        assert bytes(emu.received).endswith(STOP_BYTES)
    records = read_log(tmp_path / "run.jsonl")
    assert sum(r["kind"] == "poses" for r in records) == 500
    assert sum(r["kind"] == "command" for r in records) == 500
    assert records[0]["kind"] == "header" and records[-1]["kind"] == "end"


def ends_stopped(run):
    for emu, link in zip(run.fleet.robots, run.links):
        if link is not None:
            assert emu.wait_received(link.bytes_written, 1.0)
            assert bytes(emu.received).endswith(STOP_BYTES), emu.name
            assert not emu.moving


def moving_run(**kw):
    kw.setdefault("leader", "straight")
    kw.setdefault("init", "random")
    kw.setdefault("max_cycles", 200)
    return emulated_run(**kw)


def test_stops_on_close():
    run = moving_run()
    nf_episode(run, steps=20)
    assert any(emu.moving for emu in run.fleet.robots)
    run.env.close()
    ends_stopped(run)
    run.fleet.close()


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_stops_on_exception_and_ctrl_c(error):
    class Exploding(LeaderInput):
        calls = 0

        def poll(self):
            Exploding.calls += 1
            if Exploding.calls > 15:
                raise error("boom")
            return 0.1, 0.0

    with moving_run(leader="external", leader_input=Exploding()) as run:
        with pytest.raises(error):
            nf_episode(run)
        ends_stopped(run)
        assert "boom" in run.env.safety.tripped


def test_stops_on_a_bad_action():
    with moving_run() as run:
        nf_episode(run, steps=10)
        with pytest.raises(ValueError):
            run.env.step({"follower_1": np.array([np.nan, 0.0]), "follower_2": np.zeros(2)})
        ends_stopped(run)


@pytest.mark.parametrize("fault", ["stale", "lost_marker", "link_error", "arena", "battery"])
def test_safety_stops(fault):
    limits = SafetyLimits(arena=3.0, battery_every=5 if fault in ("battery", "link_error") else 0)
    with moving_run(limits=limits) as run:
        emu = run.fleet.robots[1]

        def inject(k):
            if k != 12:
                return
            if fault == "stale":
                run.camera.latency = 1.0
            elif fault == "lost_marker":
                run.camera.hide(2)
            elif fault == "link_error":
                emu.silent = True
            elif fault == "arena":
                emu.set_pose((2.99, 0.0, 0.0))
            elif fault == "battery":
                emu.battery_mv = 3500

        with pytest.raises(SafetyStop) as info:
            nf_episode(run, on_step=inject)
        reason = info.value.reason
        expected = {"stale": "stale", "lost_marker": "lost", "link_error": "link error", "arena": "arena",
                    "battery": "low battery"}[fault]
        assert expected in reason
        ends_stopped(run)
        with pytest.raises(SafetyStop):  # stays stopped until reset
            run.env.step({a: np.zeros(2, dtype=np.float32) for a in run.env.agents})


def test_watchdog_stops_robots_when_step_is_late():
    clock = SimulatedClock()
    with moving_run(clock=clock, limits=SafetyLimits(arena=3.0, watchdog_timeout=0.2)) as run:
        nf_episode(run, steps=10)
        assert any(emu.moving for emu in run.fleet.robots)
        clock.advance(0.5)  # the loop hangs
        deadline = time.monotonic() + 2.0
        while run.env._world.watchdog.fired == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert run.env._world.watchdog.fired == 1
        ends_stopped(run)
        with pytest.raises(SafetyStop, match="watchdog"):
            run.env.step({a: np.zeros(2, dtype=np.float32) for a in run.env.agents})


def test_simulated_camera_noise_and_latency():
    clock = SimulatedClock()
    truth = [(0.0, 0.0, 0.0)]
    cam = SimulatedCamera(lambda: truth, clock, noise=0.01, latency=0.1, seed=1)
    frames = []
    for k in range(10):
        truth[0] = (0.1 * k, 0.0, 0.0)
        frames.append(cam.read())
        clock.advance(0.05)
    assert frames[-1].t == pytest.approx(0.45 - 0.1)
    assert frames[-1].poses[0][0] == pytest.approx(0.7, abs=0.05)


def test_replay_source_reproduces_a_log(tmp_path):
    with moving_run(log_path=tmp_path / "a.jsonl", max_cycles=30, noise=0.0, latency=0.0) as run:
        nf_episode(run)
        recorded = [list(p) for p in run.env.poses()]
    replay = ReplaySource(tmp_path / "a.jsonl", clock=SimulatedClock())
    frames = [replay.read() for _ in range(len(replay))]
    assert np.allclose(np.array(frames[-1].poses), np.array(recorded))


# --- the log survives a crash ------------------------------------------------------------------
CRASH = """
import os, signal, sys
from formation_env.hardware.harness import emulated_run
from baselines import NavigationFunctionPolicy
run = emulated_run(leader="straight", max_cycles=400, log_path=sys.argv[1])
env = run.env
policy = NavigationFunctionPolicy.for_env(env)
obs, _ = env.reset(seed=0)
while env.agents:
    obs, *_ = env.step(policy(obs))
    if env.cycle == 57:
        os.kill(os.getpid(), signal.SIGKILL)
"""


def test_log_survives_a_kill_mid_run(tmp_path):
    path = tmp_path / "crash.jsonl"
    proc = subprocess.run([sys.executable, "-c", CRASH, str(path)], cwd=ROOT, timeout=60)
    assert proc.returncode == -9
    records = read_log(path)
    steps = [r["step"] for r in records if r["kind"] == "poses"]
    assert steps == list(range(1, 58))
    assert [r["step"] for r in records if r["kind"] == "command"] == list(range(1, 58))


def test_log_survives_an_exception_mid_run(tmp_path):
    path = tmp_path / "raise.jsonl"
    with pytest.raises(ZeroDivisionError):
        with moving_run(log_path=path) as run:  # the user's loop crashes; leaving the block stops all
            nf_episode(run, on_step=lambda k: 1 / 0 if k == 33 else None)
    ends_stopped(run)
    records = read_log(path)
    assert [r["step"] for r in records if r["kind"] == "poses"] == list(range(1, 34))
    assert [r["reason"] for r in records if r["kind"] == "stop"][-1] == "close"
    assert records[-1]["kind"] == "end"


def test_read_log_skips_a_cut_line(tmp_path):
    path = tmp_path / "cut.jsonl"
    with RunLog(path) as log:
        log.write("event", 0.0, what="a")
        log.write("event", 0.1, what="b")
    with open(path, "a") as f:
        f.write('{"kind": "poses", "t": 0.2, "po')
    assert [r["what"] for r in read_log(path)] == ["a", "b"]


# --- the command line and imports ----------------------------------------------------------------
def test_cli_run_emulate(tmp_path, capsys):
    from formation_env.apps.robots import main

    assert main(["run", "--emulate", "--max-cycles", "200", "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "final formation error" in out and "stops sent" in out
    logs = list(tmp_path.glob("robots-run-*.jsonl"))
    assert len(logs) == 1 and sum(r["kind"] == "poses" for r in read_log(logs[0])) == 200


def test_cli_check(capsys):
    from formation_env.apps.robots import main

    assert main(["check", "--emulate", "--leader", "stop", "--arena", "2"]) == 0
    assert main(["check", "--emulate", "--leader", "circle", "--arena", "1.0"]) == 1
    assert "FAIL  arena" in capsys.readouterr().out


def test_importing_formation_env_does_not_import_serial_or_cv2():
    code = ("import sys, formation_env, formation_env.hardware, formation_env.apps.robots;"
            "print('serial' in sys.modules, 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_calibrating_real_robots_needs_the_camera_and_names_what_is_missing(tmp_path, capsys):
    from formation_env.apps.robots import main as robots_main

    config = tmp_path / "robots.toml"
    config.write_text('[[robots]]\nname = "f1"\nport = "socket://127.0.0.1:9"\nmarker_id = 4\n')
    assert robots_main(["calibrate", "--config", str(config)]) == 2
    assert "homography" in capsys.readouterr().err
    assert robots_main(["calibrate", "--config", str(config), "--robot", "nobody"]) == 2
    assert "no robot" in capsys.readouterr().err


def test_calibration_recovers_the_emulated_motors(capsys):
    from formation_env.apps.robots import main as robots_main

    assert robots_main(["calibrate", "--emulate"]) == 0
    line = capsys.readouterr().out
    k = float(line.split("speed per byte ")[1].split(" mm/s")[0])
    base = float(line.split("wheel base ")[1].split(" mm")[0])
    assert k == pytest.approx(7.2, rel=0.03) and base == pytest.approx(83.0, rel=0.05)
