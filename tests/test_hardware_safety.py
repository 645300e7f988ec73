"""The bridge's safety guarantees in-process: liveness, plausible replies, a close that a second
Ctrl-C cannot abort, checked limits and configs, the log's durability off the control thread."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.importorskip("serial")

from formation_env.hardware.clock import RealClock  # noqa: E402
from formation_env.hardware.emulator import Emulated3pi  # noqa: E402
from formation_env.hardware.harness import emulated_run  # noqa: E402
from formation_env.hardware.link import BATTERY_PLAUSIBLE_MV, STOP_BYTES, Link, LinkError, motor_bytes  # noqa: E402
from formation_env.hardware.log import RunLog, read_log  # noqa: E402
from formation_env.hardware.safety import SafetyLimits, SafetyStop  # noqa: E402
from formation_env.hardware.wheels import NO_PORT, load_config, parse_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def drive(run, steps):
    from baselines import NavigationFunctionPolicy

    env = run.env
    policy = NavigationFunctionPolicy.for_env(env)
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(steps):
        obs, *_ = env.step(policy(obs))
    return policy, obs


def all_stopped(run):
    for emu, link in zip(run.fleet.robots, run.links):
        assert emu.wait_received(link.bytes_written, 2.0), emu.name
        assert not emu.moving, emu.name


# --- liveness ------------------------------------------------------------------------------------
def test_a_silent_robot_is_stopped_within_a_quarter_second_at_the_default_rate(tmp_path):
    """Real time, default limits (20 Hz): the radio of follower_1 goes quiet mid-run."""
    with emulated_run(leader="circle", clock=RealClock(), max_cycles=400, log_path=tmp_path / "run.jsonl") as run:
        policy, obs = drive(run, 10)
        link = run.links[1]
        run.fleet.robots[1].silent = True
        last_good = link.last_reply
        with pytest.raises(SafetyStop, match="follower_1") as stop:
            for _ in range(40):  # 2 s: far more than the bound
                obs, *_ = run.env.step(policy(obs))
        detected = time.monotonic()
        assert "no good reply" in stop.value.reason
        assert detected - last_good <= 0.25, f"detected {detected - last_good:.3f} s after the last good reply"
        all_stopped(run)
    end = read_log(tmp_path / "run.jsonl")[-1]
    assert end["kind"] == "end" and end["why"].startswith("safety stop: link error on follower_1")


def test_liveness_queries_are_logged_as_nothing_but_cost_one_reply_per_robot(tmp_path):
    """Each step's liveness query is one 0xB1 per robot (2 reply bytes): count them on the wire."""
    limits = SafetyLimits(arena=3.0, liveness_interval=0.0, battery_every=0)
    with emulated_run(leader="circle", max_cycles=50, limits=limits) as run:
        drive(run, 20)
        for emu in run.fleet.robots:
            queries = sum(1 for _, b in emu.events if b == 0xB1)
            assert queries == 20 + 1, emu.name  # one per step, one at reset


@pytest.mark.parametrize(("kwargs", "match"), [({"timeout": math.nan}, "timeout"), ({"timeout": 0}, "timeout"),
                                               ({"timeout": -1}, "timeout"), ({"retries": -1}, "retries"),
                                               ({"retries": 1.5}, "retries")])
def test_link_settings_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=f"link 'r'.*{match}"):
        Link("loop://", "r", **kwargs)


# --- plausible replies ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def robot():
    emu = Emulated3pi()
    link = Link(emu.start_pty(), "r", timeout=0.05, retries=1).open()
    yield emu, link
    link.close()
    emu.close()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 0xFFFF))
def test_battery_replies_outside_what_4_aaa_cells_read_are_rejected(robot, mv):
    emu, link = robot
    emu.battery_mv = mv
    lo, hi = BATTERY_PLAUSIBLE_MV
    if lo <= mv <= hi:
        assert link.battery_mv() == mv
    else:
        with pytest.raises(LinkError, match=f"implausible battery reading {mv} mV"):
            link.battery_mv()
    emu.battery_mv = 4900


def test_a_junk_battery_reply_stops_the_run_naming_the_robot():
    with emulated_run(leader="circle", max_cycles=50, limits=SafetyLimits(arena=3.0, liveness_interval=0.0)) as run:
        policy, obs = drive(run, 3)
        run.fleet.robots[2].battery_mv = 65535
        with pytest.raises(SafetyStop, match="follower_2.*implausible battery reading 65535 mV"):
            for _ in range(5):
                obs, *_ = run.env.step(policy(obs))
        all_stopped(run)


# --- close: complete, re-entrant, not aborted by a second Ctrl-C ---------------------------------
def test_a_ctrl_c_during_close_is_held_until_every_robot_is_stopped(tmp_path):
    with emulated_run(leader="circle", max_cycles=100, log_path=tmp_path / "run.jsonl") as run:
        drive(run, 10)
        link = run.links[1]
        real_stop = link.stop

        def stop_and_ctrl_c():
            signal.raise_signal(signal.SIGINT)  # the operator presses Ctrl-C again, mid-stop
            real_stop()

        link.stop = stop_and_ctrl_c
        with pytest.raises(KeyboardInterrupt):
            run.env.close()
        link.stop = real_stop
        all_stopped(run)
        recs = read_log(tmp_path / "run.jsonl")
        assert recs[-1]["kind"] == "end" and recs[-1]["why"].endswith("close()")
        stop = [r for r in recs if r["kind"] == "stop"][-1]
        assert stop["failed"] == [] and stop["confirmed"] == ["leader", "follower_1", "follower_2"]


def test_a_close_interrupted_half_way_is_completed_by_the_next_one(tmp_path):
    with emulated_run(leader="circle", max_cycles=100, log_path=tmp_path / "run.jsonl") as run:
        drive(run, 5)
        camera = run.camera
        real_close, calls = camera.close, []

        def close_once_interrupted():
            calls.append(1)
            if len(calls) == 1:
                raise KeyboardInterrupt
            real_close()

        camera.close = close_once_interrupted
        with pytest.raises(KeyboardInterrupt):
            run.env.close()
        all_stopped(run)
        run.env.close()  # completes what the first one could not
        assert len(calls) == 2 and run.env._world.closed
        recs = read_log(tmp_path / "run.jsonl")
        assert [r["kind"] for r in recs].count("end") == 1 and recs[-1]["kind"] == "end"


def test_with_block_names_the_exception_in_the_last_record(tmp_path):
    with pytest.raises(ZeroDivisionError):
        with emulated_run(leader="circle", max_cycles=100, log_path=tmp_path / "run.jsonl") as run:
            with run.env:
                drive(run, 5)
                1 / 0  # noqa: B018 - an error between steps
    recs = read_log(tmp_path / "run.jsonl")
    assert recs[-1]["kind"] == "end" and recs[-1]["why"] == "with, on ZeroDivisionError: division by zero"
    assert not any(emu.moving for emu in run.fleet.robots)


# --- the failing step's bytes are logged ------------------------------------------------------------
def test_the_step_where_a_port_vanishes_logs_what_reached_the_others(tmp_path):
    with emulated_run(leader="circle", max_cycles=100, log_path=tmp_path / "run.jsonl") as run:
        policy, obs = drive(run, 5)
        leader = run.fleet.robots[0]
        run.fleet.robots[1].vanish()
        mark = len(leader.received)
        with pytest.raises(SafetyStop, match="follower_1"):
            run.env.step(policy(obs))
        assert leader.wait_received(run.links[0].bytes_written, 2.0)
        got = bytes(leader.received[mark:])
    recs = read_log(tmp_path / "run.jsonl")
    command = [r for r in recs if r["kind"] == "command"][-1]
    failed = [r for r in recs if r["kind"] == "event" and r["what"] == "command failed"]
    assert command["step"] == 6 and failed and failed[0]["reached"] == ["leader"]
    assert "follower_1" in failed[0]["failed"]
    assert got.startswith(motor_bytes(*command["robots"][0]["bytes"]))


# --- the run log ---------------------------------------------------------------------------------------
def test_the_log_never_fsyncs_in_the_writing_thread_and_syncs_within_its_interval(tmp_path, monkeypatch):
    threads = []
    real_fsync = os.fsync

    def spy(fd):
        threads.append(threading.current_thread() is threading.main_thread())
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", spy)
    log = RunLog(tmp_path / "a.jsonl", fsync_interval=0.02)
    t0 = time.time()
    for k in range(50):
        log.write("command", float(k), step=k)
    deadline = time.monotonic() + 10.0
    while not threads and time.monotonic() < deadline:
        time.sleep(0.005)
    assert threads and not any(threads), "fsync ran in the control thread"
    log.close()
    recs = read_log(tmp_path / "a.jsonl")
    assert len(recs) == 50 and all(t0 - 1 <= r["wall"] <= time.time() for r in recs)


@pytest.mark.parametrize("interval", [0.0, -1.0, math.nan, "1"])
def test_the_log_rejects_a_bad_fsync_interval(tmp_path, interval):
    with pytest.raises(ValueError, match="fsync_interval"):
        RunLog(tmp_path / "a.jsonl", fsync_interval=interval)


# --- limits ----------------------------------------------------------------------------------------------
LIMIT_FIELDS = ["v_max", "omega_max", "pose_timeout", "arena", "arena_margin", "battery_min_mv",
                "watchdog_timeout", "link_silence", "liveness_interval", "max_missed_frames", "battery_every"]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(LIMIT_FIELDS),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10), st.booleans(),
                 st.text(max_size=3), st.none()))
def test_limits_are_finite_in_range_or_refused_by_name(name, value):
    """A limit that cannot trip (NaN, negative, a string) is refused, naming the field."""
    try:
        limits = SafetyLimits(**{"arena": 3.0, name: value})
    except ValueError as err:
        assert name in str(err)
        return
    v = getattr(limits, name)
    if name == "arena" and v is None:
        return
    assert not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v >= 0
    if name in ("v_max", "omega_max", "pose_timeout", "watchdog_timeout", "link_silence", "arena"):
        assert v > 0
    if name == "battery_min_mv":
        assert v <= BATTERY_PLAUSIBLE_MV[1]


# --- configs ------------------------------------------------------------------------------------------------
def good_config():
    return {"arena": 1.2, "robots": [{"name": "leader", "port": "/dev/ttyUSB0", "marker_id": 0},
                                     {"name": "follower_1", "port": "/dev/ttyUSB1", "marker_id": 1}]}


@pytest.mark.parametrize(("change", "match"), [
    (lambda c: c.update(robots=[1, 2, 3]), r"robots\[0\] must be a table"),
    (lambda c: c.update(arena=[1]), "arena .* must be a number"),
    (lambda c: c.update(arena=math.nan), "arena .* must be finite"),
    (lambda c: c.update(camera=5), "camera must be a table"),
    (lambda c: c.update(battery_min_mv=math.nan), "battery_min_mv must be finite"),
    (lambda c: c.update(pose_timeout=math.nan), "unknown top-level keys.*pose_timeout"),
    (lambda c: c.update(limits={"pose_timeout": math.nan}), "limits: SafetyLimits.pose_timeout must be finite"),
    (lambda c: c.update(limits={"arena_margin": math.nan}), "limits: SafetyLimits.arena_margin must be finite"),
    (lambda c: c.update(limits={"arena_margin": 2.0}), "arena_margin .* must be below the arena"),
    (lambda c: c.update(limits={"link_silence": -1}), "link_silence must be > 0"),
    (lambda c: c.update(limits={"pose_timout": 0.3}), "limits: unknown keys"),
    (lambda c: c.update(limits=[1]), "limits must be a table"),
    (lambda c: c["robots"][1].update(marker_id=[1]), "follower_1.*marker_id must be an integer"),
    (lambda c: c["robots"][1].update(marker_id=1.7), "follower_1.*marker_id must be an integer"),
    (lambda c: c["robots"][1].update(left_direction=True), "follower_1.*left_direction must be 1 or -1"),
    (lambda c: c["robots"][1].update(b0="8"), "follower_1.*b0 must be a number"),
    (lambda c: c["robots"][1].pop("port"), "follower_1.* has no 'port'"),
    (lambda c: c["robots"][1].update(port=None), "follower_1.*port must be a serial URL"),
    (lambda c: c["robots"].append(None), r"robots\[2\] must be a table"),
    (lambda c: c["robots"][1].update(name="leader"), "names must be distinct"),
])
def test_bad_configs_are_refused_naming_the_key(change, match):
    config = good_config()
    change(config)
    with pytest.raises(ValueError, match=match):
        parse_config(config)


def test_the_limits_table_reaches_the_run(tmp_path):
    import argparse

    from formation_env.apps.robots import _limits

    path = tmp_path / "robots.toml"
    path.write_text("[limits]\npose_timeout = 0.2\nv_max = 0.2\n[[robots]]\nport = 'x'\n")
    config = load_config(path)
    args = argparse.Namespace(arena=None, emulate=False, battery_min=None, v_max=None, omega_max=None)
    assert _limits(args, config).pose_timeout == 0.2 and _limits(args, config).v_max == 0.2
    args.v_max = 0.25  # the command line wins
    assert _limits(args, config).v_max == 0.25


def test_robots_check_says_which_robot_is_not_driven(tmp_path, capsys):
    path = tmp_path / "robots.toml"
    path.write_text("[[robots]]\nname = 'leader'\nport = 'none'\n[[robots]]\nname = 'follower_1'\nport = 'a'\n"
                    "[[robots]]\nname = 'follower_2'\nport = 'b'\n")
    assert cli("check", "--config", str(path), "--emulate") == 0
    out = capsys.readouterr().out
    assert 'leader: no link (port = "none")' in out and "follower_1: link a" in out


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=8), st.floats().map(repr), st.integers().map(str)))
def test_command_line_numbers_are_finite_in_range_or_refused(text):
    import argparse

    from formation_env.apps.robots import NON_NEGATIVE, POSITIVE, _number

    for parse, low, strict in ((POSITIVE, 0.0, True), (NON_NEGATIVE, 0.0, False),
                               (_number(minimum=0.0, maximum=7000.0), 0.0, False)):
        try:
            value = parse(text)
        except argparse.ArgumentTypeError as err:
            assert str(err)
            continue
        assert math.isfinite(value) and (value > low if strict else value >= low)


def test_port_none_declares_a_robot_the_bridge_does_not_drive():
    config = good_config()
    config["robots"][0]["port"] = NO_PORT
    fleet = parse_config(config)
    assert fleet.robots[0].port is None and fleet.robots[1].port == "/dev/ttyUSB1"
    assert parse_config(json.loads(json.dumps(fleet.as_dict()))) == fleet  # round trip keeps "none"


JSONISH = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 200), st.floats(), st.text(max_size=4)),
                       lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                  max_size=3), max_leaves=6)
ROBOT_KEYS = ["name", "port", "marker_id", "wheel_base", "b0", "speed_per_byte", "left_direction",
              "right_direction", "v_stop", "marker_heading_offset", "wheel_speed_max"]
TOP_KEYS = ["arena", "battery_min_mv", "camera", "defaults", "robots", "limits"]


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.tuples(st.just("robot"), st.sampled_from(ROBOT_KEYS)),
                 st.tuples(st.just("top"), st.sampled_from(TOP_KEYS))), JSONISH)
def test_any_value_anywhere_in_a_config_parses_cleanly_or_is_a_value_error(where, value):
    """Never a TypeError or a silently coerced value: what parses is what was written."""
    config = good_config()
    kind, key = where
    (config["robots"][1] if kind == "robot" else config)[key] = value
    try:
        fleet = parse_config(config)
    except ValueError:
        return
    r = fleet.robots[1]
    if kind == "robot" and key == "marker_id":
        assert r.marker_id == value and (value is None or type(value) is int)
    if kind == "robot" and key in ("left_direction", "right_direction"):
        assert getattr(r.calibration, key) == value and type(value) is int
    for cal in (x.calibration for x in fleet.robots):
        assert all(math.isfinite(v) for v in vars(cal).values())
    assert fleet.arena is None or (math.isfinite(fleet.arena) and fleet.arena > 0)
    assert math.isfinite(fleet.battery_min_mv)


# --- the command line --------------------------------------------------------------------------------------------
def cli(*argv):
    from formation_env.apps.cli import main

    return main(["robots", *argv])


@pytest.mark.parametrize(("argv", "option"), [
    (["run", "--emulate", "--battery-min", "nan"], "--battery-min"),
    (["run", "--emulate", "--battery-min", "-5"], "--battery-min"),
    (["run", "--emulate", "--latency", "-1"], "--latency"),
    (["run", "--emulate", "--noise", "-1"], "--noise"),
    (["run", "--emulate", "--heading-noise", "inf"], "--heading-noise"),
    (["run", "--emulate", "--dt", "0"], "--dt"),
    (["run", "--emulate", "--max-cycles", "0"], "--max-cycles"),
    (["run", "--emulate", "--v-max", "nan"], "--v-max"),
    (["run", "--emulate", "--arena", "-1"], "--arena"),
    (["check", "--emulate", "--margin", "-0.1"], "--margin"),
    (["check", "--emulate", "--omega-max", "x"], "--omega-max"),
])
def test_bad_numbers_on_the_command_line_name_the_option(tmp_path, capsys, monkeypatch, argv, option):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        cli(*argv, "--log-dir", str(tmp_path)) if argv[0] == "run" else cli(*argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())  # no log left behind


@pytest.mark.parametrize(("text", "match"), [
    ("robots = [1, 2, 3]", "robots\\[0\\] must be a table"),
    ("arena = [1]\n[[robots]]\nport = 'x'", "arena"),
    ("camera = 5\n[[robots]]\nport = 'x'", "camera"),
    ("[[robots]]\nname = 'a'\nport = 'x'\nmarker_id = 1.7", "marker_id"),
    ("[[robots]]\nname = 'a'\nport = 'x'\nleft_direction = true", "left_direction"),
    ("[[robots]]\nname = 'a'", "no 'port'"),
    ("[[robots]\nname = ", "not valid TOML"),
])
def test_robots_check_reports_a_bad_config_without_traceback(tmp_path, capsys, text, match):
    path = tmp_path / "robots.toml"
    path.write_text(text)
    assert cli("check", "--config", str(path)) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "Traceback" not in err
    assert __import__("re").search(match, err), err


@pytest.mark.parametrize("text", ["20,abc", "20", "20,20", "0,40", "20,200", ""])
def test_calibrate_bytes_are_checked_by_name(capsys, text):
    assert cli("calibrate", "--emulate", "--bytes", text) == 2
    assert "--bytes" in capsys.readouterr().err


def test_a_camera_that_cannot_be_opened_is_named_and_leaves_no_log(tmp_path, capsys):
    pytest.importorskip("cv2")
    logs = tmp_path / "logs"
    assert cli("run", "--config", str(REPO / "examples" / "robots.toml"), "--homography",
               str(REPO / "examples" / "homography.json"), "--camera", str(tmp_path / "none.avi"),
               "--log-dir", str(logs)) == 2
    err = capsys.readouterr().err
    assert "--camera" in err and "Traceback" not in err
    assert not logs.exists() or not any(logs.iterdir())


def test_robots_run_refuses_a_config_whose_robot_has_no_port(tmp_path, capsys):
    path = tmp_path / "robots.toml"
    path.write_text("[[robots]]\nname = 'leader'\nport = '/dev/null'\n[[robots]]\nname = 'follower_1'\n"
                    "[[robots]]\nname = 'follower_2'\nport = '/dev/null'\n")
    assert cli("run", "--config", str(path), "--log-dir", str(tmp_path / "logs")) == 2
    err = capsys.readouterr().err
    assert "follower_1" in err and "port" in err
    assert not (tmp_path / "logs").exists()


# --- the shipped examples -----------------------------------------------------------------------------------------
def test_the_example_configs_pass_robots_check(capsys):
    assert cli("check", "--config", str(REPO / "examples" / "robots.toml"),
               "--homography", str(REPO / "examples" / "homography.json"), "--emulate") == 0
    out = capsys.readouterr().out
    assert "the run fits the hardware" in out and "homography" in out


def test_the_example_config_passes_robots_check_on_emulated_robots(tmp_path, capsys):
    """The example's robots.toml with its ports pointed at emulated robots over TCP: the real check
    path (handshake, battery, round trip) accepts it."""
    robots = [Emulated3pi(name=n) for n in ("leader", "follower_1", "follower_2")]
    try:
        text = (REPO / "examples" / "robots.toml").read_text()
        for k, emu in enumerate(robots):
            text = text.replace(f'"/dev/ttyUSB{k}"', f'"{emu.start_tcp()}"')
        path = tmp_path / "robots.toml"
        path.write_text(text)
        assert cli("check", "--config", str(path), "--homography", str(REPO / "examples" / "homography.json")) == 0
        out = capsys.readouterr().out
        assert out.count("battery 4900 mV") == 3
        assert all(bytes(emu.received).startswith(b"\x81") for emu in robots)
    finally:
        for emu in robots:
            emu.close()


@pytest.mark.parametrize(("content", "match"), [
    ("[[1, 0], [0, 1]]", "3 rows of 3"), ("[[1, 0, 0], [0, 1, 0], [0, 0, NaN]]", "finite"),
    ("[[0, 0, 0], [0, 0, 0], [0, 0, 0]]", "singular"), ("{", "cannot read"),
])
def test_a_bad_homography_file_is_named(tmp_path, capsys, content, match):
    path = tmp_path / "H.json"
    path.write_text(content)
    assert cli("check", "--emulate", "--homography", str(path)) == 2
    err = capsys.readouterr().err
    assert str(path) in err and match in err


def test_stop_bytes_are_what_close_leaves_on_the_wire():
    with emulated_run(leader="circle", max_cycles=20) as run:
        drive(run, 3)
        run.env.close()
        for emu in run.fleet.robots:
            # the last command is 0x81 (confirming the stop) after C1 00 C5 00
            assert bytes(emu.received).rstrip(b"\x81").endswith(STOP_BYTES) or bytes(emu.received).endswith(
                STOP_BYTES)
