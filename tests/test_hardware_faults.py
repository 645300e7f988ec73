"""The hardware fault matrix: link faults × the moment they strike, on emulated 3pi robots.

Every cell runs the real bridge (links over ptys or TCP, :class:`RealFormationEnv`,
safety, run log) against :class:`Emulated3pi` robots, puts one fault on ``follower_1``
and checks the same four promises:

1. **no hang**: the cell ends within ``CELL_SECONDS`` of wall time (a hard alarm ends a real hang);
2. **the caller is told**: a fatal fault raises :class:`SafetyStop` naming the robot and the
   error; a recoverable one raises nothing;
3. **the robots are stopped**: every robot still reachable has received a stop after the fault
   and is not moving; a robot whose port vanished cannot be reached (no watchdog in the
   firmware) and is then exactly the set of robots the summary calls ``unstopped``;
4. **the log is complete**: every line is one JSON record, all written lines are in the file,
   steps are consecutive, the last record is ``end`` and names the trip reason, the robots left
   unstopped and the link retries; a fatal fault's ``stop`` record precedes the ``close`` one.
"""

from __future__ import annotations

import json
import re
import signal
import time

import numpy as np
import pytest

serial = pytest.importorskip("serial")

from formation_env.hardware.clock import SimulatedClock  # noqa: E402
from formation_env.hardware.emulator import Emulated3pi, stops_in  # noqa: E402
from formation_env.hardware.harness import emulated_run  # noqa: E402
from formation_env.hardware.link import STOP_BYTES, Link, LinkError, LinkTimeout  # noqa: E402
from formation_env.hardware.safety import SafetyLimits, SafetyStop  # noqa: E402

TIMEOUT = 0.1  #: the links' reply timeout (s); 2 retries: a query gives up after ≈ 3 · TIMEOUT
BUDGET = 3 * TIMEOUT
CELL_SECONDS = 4.0  #: wall-time bound of one cell (s); TCP links alone take 0.3 s each to close
HARD_SECONDS = 15.0  #: the alarm that turns a hang into a failure (s)
FAULTY = 1  #: index of the robot given the fault (follower_1)
BATTERY_EVERY = 5  #: steps between battery reads: the mid-run queries
INJECT_AFTER = 7  #: mid-run faults strike after this step; the next battery read is step 10
GARBAGE = b"\x13\x37\xfe\x00garbage"


# --- the faults ------------------------------------------------------------------------------------
def _silence(emu):
    emu.silent = True


def _partial(emu):
    emu.reply_limit = 1  # every reply cut to its first byte


def _partial_once(emu):
    emu.truncate_next(1)


def _garbage(emu):
    emu.garbage_every_reply = GARBAGE


def _garbage_once(emu):
    emu.send_garbage(GARBAGE)  # unasked, now
    emu.garbage_before_reply = GARBAGE  # and in front of the next reply


def _vanish(emu):
    emu.vanish()


def _slow(emu):
    emu.reply_delay = BUDGET + 0.2  # later than every attempt of a query


def _slow_within(emu):
    emu.reply_delay = 0.2 * TIMEOUT


FAULTS = {
    "silence": _silence,
    "partial": _partial,
    "partial_once": _partial_once,
    "garbage": _garbage,
    "garbage_once": _garbage_once,
    "vanish_pty": _vanish,
    "vanish_tcp": _vanish,
    "slow": _slow,
    "slow_within": _slow_within,
}
MOMENTS = ("handshake", "mid_run", "shutdown")

#: what the design promises (see the docstrings of ``link`` and ``env``):
#: ``stop``: SafetyStop to the caller; ``retry``: recovers, the retry is logged; ``clean``: nothing
#: to recover from (close never waits for a reply); ``unstopped``: close returns, the robot whose
#: port vanished is reported as not stopped.
EXPECT = {
    #                handshake  mid_run  shutdown
    "silence":      ("stop",    "stop",  "clean"),
    "partial":      ("stop",    "stop",  "clean"),
    "partial_once": ("retry",   "retry", "clean"),
    "garbage":      ("stop",    "stop",  "clean"),      # the handshake skips it; the battery read cannot
    "garbage_once": ("clean",   "retry", "clean"),      # before a signature it is skipped, not retried
    "vanish_pty":   ("stop",    "stop",  "unstopped"),
    "vanish_tcp":   ("stop",    "stop",  "unstopped"),
    "slow":         ("stop",    "stop",  "clean"),
    "slow_within":  ("clean",   "clean", "clean"),
}

#: what a fatal fault's SafetyStop says after "link error on follower_1: "
WHY = {
    ("silence", "handshake"): r"no reply to the signature command",
    ("silence", "mid_run"): r"0xB1: 0 of 2 reply bytes",
    ("partial", "handshake"): r"no 3pi signature in reply b'3'",
    ("partial", "mid_run"): r"0xB1: 1 of 2 reply bytes",
    ("garbage", "handshake"): r"0xB1: extra bytes after the reply",
    ("garbage", "mid_run"): r"0xB1: extra bytes after the reply",
    ("vanish_pty", "handshake"): r"cannot open",
    ("vanish_pty", "mid_run"): r"write failed",
    ("vanish_tcp", "handshake"): r"cannot open",
    ("vanish_tcp", "mid_run"): r"the port was closed",  # seen before the write, not by it
    ("slow", "handshake"): r"no reply to the signature command",
    ("slow", "mid_run"): r"0xB1: 0 of 2 reply bytes",
}
#: the error class under the SafetyStop (its ``__cause__``)
CAUSE = {"silence": LinkTimeout, "slow": LinkTimeout}

CELLS = [(fault, moment) for fault in FAULTS for moment in MOMENTS]


@pytest.fixture
def hard_limit():
    """A real hang (a blocking read, a deadlock) fails the test instead of stalling the suite."""

    def on_alarm(signum, frame):
        raise TimeoutError(f"hung for more than {HARD_SECONDS} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, HARD_SECONDS)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# --- helpers -----------------------------------------------------------------------------------------
def drive(env):
    """One step: the followers drive forward and turn (the leader follows its program)."""
    return env.step({a: np.array([0.1, 0.3], dtype=np.float32) for a in env.agents})


def strict_records(path):
    """Every line of the log as JSON; fails on any line that is not one whole record."""
    text = path.read_text(encoding="utf-8")
    assert text.endswith("\n"), "the last line was not completed"
    return [json.loads(line) for line in text.splitlines()]


def make_run(tmp_path, transport="pty"):
    return emulated_run(leader="straight", init="random", max_cycles=200, noise=0.0, heading_noise=0.0,
                        latency=0.0, transport=transport, link_timeout=TIMEOUT,
                        # liveness query every step: a simulated clock outruns the wall-time interval
                        limits=SafetyLimits(arena=3.0, battery_every=BATTERY_EVERY, liveness_interval=0.0),
                        log_path=tmp_path / "run.jsonl")


def run_cell(tmp_path, fault, moment):
    """Build a run, strike ``fault`` at ``moment`` on follower_1, close; returns what happened."""
    transport = "tcp" if fault.endswith("_tcp") else "pty"
    run = make_run(tmp_path, transport)
    env, robots = run.env, run.fleet.robots
    faulty = robots[FAULTY]
    raised, raised_at, marks = None, None, [0] * len(robots)
    try:
        if moment == "handshake":
            for emu in robots:  # left moving by an earlier run: the firmware has no watchdog
                emu.left_byte = emu.right_byte = 30
            FAULTS[fault](faulty)
            try:
                env.reset(seed=0)
            except SafetyStop as err:
                raised = err
            if raised is None:
                for _ in range(3):
                    drive(env)
        else:
            env.reset(seed=0)
            for _ in range(INJECT_AFTER):
                drive(env)
            run.fleet.sync()
            assert all(emu.moving for emu in robots)
            marks = [len(emu.received) for emu in robots]
            FAULTS[fault](faulty)
            if moment == "mid_run":
                try:
                    for _ in range(6):
                        drive(env)
                except SafetyStop as err:
                    raised, raised_at = err, env.cycle + 1
    finally:
        run.close()
    return run, raised, raised_at, marks


# --- the matrix ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(("fault", "moment"), CELLS, ids=[f"{f}-{m}" for f, m in CELLS])
def test_fault_matrix(tmp_path, hard_limit, fault, moment):
    expect = EXPECT[fault][MOMENTS.index(moment)]
    start = time.monotonic()
    run, raised, raised_at, marks = run_cell(tmp_path, fault, moment)
    elapsed = time.monotonic() - start
    robots, links, summary = run.fleet.robots, run.links, run.env.summary()
    vanished = fault.startswith("vanish")

    # 1. no hang
    assert elapsed < CELL_SECONDS, f"the cell took {elapsed:.2f} s"

    # 2. the caller is told (fatal) or nothing is raised (recovered, clean, unstopped)
    if expect == "stop":
        assert raised is not None, "a fatal fault must raise SafetyStop"
        assert re.search(r"link error on follower_1: .*" + WHY[fault, moment], raised.reason), raised.reason
        assert isinstance(raised.__cause__, CAUSE.get(fault, LinkError))
        assert summary["tripped"] == raised.reason
        if moment == "mid_run":  # at the first step whose I/O meets the fault
            first = INJECT_AFTER + 1  # a motor write, or the liveness query after it
            assert raised_at == first
    else:
        assert raised is None, f"{fault} at {moment} should not be fatal: {raised}"
        assert summary["tripped"] is None
        if moment != "shutdown":
            assert run.env.cycle == (3 if moment == "handshake" else INJECT_AFTER + 6)

    # 3. the robots are stopped, or the summary names exactly those that could not be
    for emu, link, mark in zip(robots, links, marks):
        if emu.vanished:
            continue
        assert emu.wait_received(link.bytes_written, 1.0), emu.name
        assert stops_in(bytes(emu.received[mark:])) >= 1, f"{emu.name}: no stop after the fault"
        assert bytes(emu.received).endswith(STOP_BYTES), emu.name
    moving = {emu.name for emu in robots if emu.moving}
    assert moving == set(summary["unstopped"]) == ({"follower_1"} if vanished else set())

    # 4. the log is complete
    path = run.log.path
    records = strict_records(path)
    assert run.log.closed and len(records) == run.log.lines
    assert records[0]["kind"] == "header" and records[-1]["kind"] == "end"
    assert [r for r in records if r["kind"] == "end"] == records[-1:]
    assert records[-1]["summary"]["tripped"] == summary["tripped"]
    assert records[-1]["summary"]["unstopped"] == summary["unstopped"]
    commands = [r["step"] for r in records if r["kind"] == "command"]
    assert commands == list(range(1, len(commands) + 1))
    # the step that failed is logged with what it sent, but read no poses
    failed_step = expect == "stop" and moment == "mid_run"
    assert [r["step"] for r in records if r["kind"] == "poses"] == (commands[:-1] if failed_step else commands)
    stops = [r for r in records if r["kind"] == "stop"]
    assert stops[-1]["reason"] == "close"
    assert stops[-1]["robots"] == ["leader", "follower_1", "follower_2"]
    if expect == "stop":
        trip = [k for k, r in enumerate(stops) if r["reason"] == raised.reason]
        assert trip and trip[0] < len(stops) - 1, "the trip's stop must be logged before the close"
    if vanished and moment != "handshake":  # handshake: the port was never opened, mid-run: it failed
        assert stops[-1]["failed"] == ["follower_1"]
        assert "LinkError" in stops[-1]["errors"]["follower_1"]
    elif not vanished:
        assert all(r["failed"] == [] for r in stops)
    retries = [r for r in records if r["kind"] == "event" and r["what"] == "link retry"]
    per_robot = {name: sum(r["robot"] == name for r in retries) for name in summary["link_retries"]}
    assert per_robot == summary["link_retries"] == records[-1]["summary"]["link_retries"]
    if expect == "retry":
        assert per_robot["follower_1"] >= 1 and "retrying after" in retries[0]["error"]
    if expect in ("clean", "unstopped"):
        assert retries == [], retries
    assert per_robot["leader"] == per_robot["follower_2"] == 0


# --- regressions -----------------------------------------------------------------------------------------
def test_a_dead_link_at_reset_does_not_leave_the_robots_after_it_moving(tmp_path, hard_limit):
    """The leader's port is gone; both followers, left moving by an earlier run, must be stopped
    (each link is handshaken on its own) and the caller gets a SafetyStop, not a bare LinkError."""
    run = make_run(tmp_path)
    leader, *followers = run.fleet.robots
    for emu in run.fleet.robots:
        emu.left_byte, emu.right_byte = 40, 35
    leader.vanish()
    with pytest.raises(SafetyStop, match="link error on leader: .*cannot open"):
        run.env.reset(seed=0)
    for emu, link in zip(followers, run.links[1:]):
        assert emu.wait_received(link.bytes_written, 1.0)
        assert not emu.moving, emu.name
        assert emu.received[:1] == b"\x81"  # the handshake, which stops the motors
    assert run.env.safety.unstopped == {"leader"}
    run.close()
    assert leader.moving and run.env.summary()["unstopped"] == ["leader"]


def test_the_watchdog_does_not_overwrite_the_reason_of_a_safety_stop(tmp_path, hard_limit):
    """After a SafetyStop the robots are stopped; a caller slower than the watchdog to close
    must still find the link fault, not "watchdog", as the reason in the summary and the log."""
    clock = SimulatedClock()
    run = emulated_run(leader="straight", max_cycles=100, link_timeout=TIMEOUT, clock=clock,
                       limits=SafetyLimits(arena=3.0, battery_every=BATTERY_EVERY, watchdog_timeout=0.2),
                       log_path=tmp_path / "run.jsonl")
    run.env.reset(seed=0)
    for _ in range(3):
        drive(run.env)
    run.fleet.robots[FAULTY].silent = True
    with pytest.raises(SafetyStop) as info:
        for _ in range(5):
            drive(run.env)
    clock.advance(1.0)  # the caller dawdles: five watchdog timeouts pass
    time.sleep(0.2)  # the watchdog polls every 0.04 s of wall time
    assert run.env._world.watchdog.fired == 0
    run.close()
    assert strict_records(tmp_path / "run.jsonl")[-1]["summary"]["tripped"] == info.value.reason


def test_a_run_recovers_by_reset_once_the_fault_is_gone(tmp_path, hard_limit):
    """The env stays stopped after a SafetyStop; a reset with a working link drives again."""
    with make_run(tmp_path) as run:
        emu = run.fleet.robots[FAULTY]
        run.env.reset(seed=0)
        emu.silent = True
        with pytest.raises(SafetyStop):
            for _ in range(BATTERY_EVERY):
                drive(run.env)
        with pytest.raises(SafetyStop, match="reset first"):
            drive(run.env)
        emu.silent = False
        run.env.reset(seed=0)
        assert run.env.safety.tripped is None
        for _ in range(3):
            drive(run.env)
        run.fleet.sync()
        assert emu.moving


def test_commands_take_effect_when_sent_on_a_jumping_clock(hard_limit):
    """Every motor command is parsed by the robot at the clock time it was sent, not after the
    simulated clock's jump to the end of the period, even when the robot is slow to parse: the
    env sleeps on a FleetClock."""
    with emulated_run(leader="straight", max_cycles=100) as run:
        run.env.reset(seed=0)
        run.fleet.robots[FAULTY].parse_delay = 0.002  # the jump would come first
        sent = []
        for _ in range(20):
            sent.append(run.clock.now())  # a step writes its commands before anything else
            drive(run.env)
        run.fleet.sync()
        emu = run.fleet.robots[FAULTY]
        parsed = [t for t, b in emu.events if b in (0xC1, 0xC2)]  # each step's left-motor command byte
    assert parsed[-20:] == pytest.approx(sent, abs=1e-9)


# --- the emulator's fault hooks ------------------------------------------------------------------------------
@pytest.fixture
def robot():
    emu = Emulated3pi()
    link = Link(emu.start_pty(), "r", timeout=TIMEOUT, retries=0).open()
    yield emu, link
    link.close()
    emu.close()


def test_truncate_next_cuts_only_the_next_replies(robot):
    emu, link = robot
    emu.truncate_next(1, count=2)
    with pytest.raises(LinkTimeout, match="1 of 2"):
        link.battery_mv()
    with pytest.raises(LinkError, match=r"no 3pi signature in reply b'3'"):
        link.handshake()
    assert link.battery_mv() == 4900


def test_reply_limit_cuts_every_reply(robot):
    emu, link = robot
    emu.reply_limit = 4
    for _ in range(2):
        with pytest.raises(LinkError, match=r"b'3pi1'"):
            link.handshake()
    emu.reply_limit = None
    assert link.handshake() == "3pi1.1"


def test_garbage_every_reply_prefixes_every_reply(robot):
    emu, link = robot
    emu.garbage_every_reply = b"zz"
    for _ in range(2):
        assert link.handshake() == "3pi1.1"  # garbage before a signature is skipped
    with pytest.raises(LinkError, match="extra bytes"):
        link.battery_mv()
    assert emu.replies == b"zz3pi1.1" * 2 + b"zz" + (4900).to_bytes(2, "little")


def test_delayed_replies_do_not_delay_the_motors(robot):
    emu, link = robot
    emu.reply_delay = 0.5
    start = time.monotonic()
    with pytest.raises(LinkTimeout):
        link.battery_mv()
    link.motors(17, -17)
    assert emu.wait_received(link.bytes_written, 0.05)  # parsed at once,
    assert (emu.left_byte, emu.right_byte) == (17, -17)
    assert emu.replies == b""  # while the reply is still on its way
    deadline = time.monotonic() + 1.0
    while not emu.replies and time.monotonic() < deadline:
        time.sleep(0.005)
    assert emu.replies == (4900).to_bytes(2, "little") and time.monotonic() - start >= 0.5


def test_vanish_closes_the_port_and_leaves_the_robot_as_it_was(robot):
    emu, link = robot
    link.motors(50, 50)
    assert emu.wait_received(link.bytes_written, 1.0)
    emu.vanish()
    assert emu.vanished and emu.moving
    with pytest.raises(LinkError, match="write failed"):
        link.stop()
    assert not emu.wait_received(link.bytes_written + 4, 5.0)  # returns at once: nothing can arrive
    assert emu.stops_received() == 0
