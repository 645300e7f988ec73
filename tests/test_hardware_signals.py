"""Every way a run can end, on a real process: ``formation-env robots run --emulate`` in a
subprocess, real signals, and the emulated robots' last motor bytes read from the file
they write (``--motor-report``). Polls with timeouts, no sleeps that assume speed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytest.importorskip("serial")

from formation_env.hardware.log import read_log  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ROBOTS = ("leader", "follower_1", "follower_2")
WAIT = 60.0  #: generous bound (s) on a loaded 2-core machine; the tests take ~2 s each when idle


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    return env


def start_run(tmp_path: Path, *extra: str) -> subprocess.Popen:
    """A real-time emulated run long enough to be signalled (its leader drives a circle)."""
    cmd = [sys.executable, "-m", "formation_env.apps.cli", "robots", "run", "--emulate", "--real-time",
           "--leader", "circle", "--max-cycles", "100000", "--log-dir", str(tmp_path),
           "--motor-report", str(tmp_path / "motors.jsonl"), *extra]
    return subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def log_path(tmp_path: Path) -> Path | None:
    logs = sorted(tmp_path.glob("robots-run-*.jsonl"))
    return logs[0] if logs else None


def poll(predicate, what: str, proc: subprocess.Popen | None = None, timeout: float = WAIT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended ({proc.returncode}) before {what}: {proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def records(tmp_path: Path) -> list[dict]:
    path = log_path(tmp_path)
    return read_log(path) if path is not None and path.exists() else []


def commands_logged(tmp_path: Path) -> int:
    return sum(r["kind"] == "command" for r in records(tmp_path))


def last_motors(tmp_path: Path) -> dict[str, tuple[int, int]]:
    """Each emulated robot's last motor state (signed bytes), from its report file."""
    last: dict[str, tuple[int, int]] = {}
    for line in (tmp_path / "motors.jsonl").read_text().splitlines():
        r = json.loads(line)
        last[r["name"]] = (r["left"], r["right"])
    return last


def moving_run(tmp_path: Path, *extra: str) -> subprocess.Popen:
    """A run whose robots are all driving (non-zero motor bytes) and whose log has commands."""
    proc = start_run(tmp_path, *extra)
    poll(lambda: commands_logged(tmp_path) >= 5 and (tmp_path / "motors.jsonl").exists()
         and all(b != (0, 0) for b in last_motors(tmp_path).values()) and len(last_motors(tmp_path)) == 3,
         "the robots to drive", proc)
    return proc


def finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=WAIT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    return proc.returncode, err


@pytest.mark.parametrize(("sig", "status", "name"), [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGHUP, 129, "SIGHUP"),
                                                      (signal.SIGINT, 130, "SIGINT")])
def test_a_signal_stops_every_robot(tmp_path, sig, status, name):
    proc = moving_run(tmp_path)
    proc.send_signal(sig)
    code, err = finish(proc)
    assert code == status, err
    assert "robots stopped" in err and "Traceback" not in err
    assert last_motors(tmp_path) == {r: (0, 0) for r in ROBOTS}
    recs = records(tmp_path)
    assert recs[-1]["kind"] == "end" and name in recs[-1]["why"]
    close_stop = [r for r in recs if r["kind"] == "stop"][-1]
    assert close_stop["failed"] == [] and close_stop["confirmed"] == list(ROBOTS)


def test_a_second_ctrl_c_during_the_stop_does_not_abort_it(tmp_path):
    proc = moving_run(tmp_path)
    proc.send_signal(signal.SIGINT)
    # the second Ctrl-C as soon as the first one's stop is in the log: during the close
    poll(lambda: any(r["kind"] == "stop" and "SIGINT" in r["reason"] for r in records(tmp_path)),
         "the first Ctrl-C's stop")
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    code, err = finish(proc)
    assert code == 130, err
    # a Ctrl-C that lands while the interpreter itself is shutting down (after the bridge is done)
    # is reported by Python as "Exception ignored"; nothing of the bridge may raise
    assert "Traceback" not in err or "Exception ignored" in err, err
    assert last_motors(tmp_path) == {r: (0, 0) for r in ROBOTS}
    recs = records(tmp_path)
    assert recs[-1]["kind"] == "end"
    assert [r for r in recs if r["kind"] == "stop"][-1]["confirmed"] == list(ROBOTS)


def test_two_ctrl_c_at_once_still_stop_every_robot(tmp_path):
    """The second lands while the first is still unwinding (in the step's trip, or before close)."""
    proc = moving_run(tmp_path)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    code, err = finish(proc)
    assert code in (130, 1), err
    assert last_motors(tmp_path) == {r: (0, 0) for r in ROBOTS}
    recs = records(tmp_path)
    assert recs[-1]["kind"] == "end"
    assert [r for r in recs if r["kind"] == "stop"][-1]["confirmed"] == list(ROBOTS)


def test_sigkill_loses_no_logged_record_and_the_robots_keep_driving(tmp_path):
    """SIGKILL cannot be handled: the robots keep their last command (the 3pi has no watchdog), and
    the log — written to the OS before each command is sent — holds every byte that reached them."""
    proc = moving_run(tmp_path)
    seen = commands_logged(tmp_path)
    os.killpg(proc.pid, signal.SIGKILL)
    finish(proc)
    assert proc.returncode == -signal.SIGKILL
    text = log_path(tmp_path).read_text()
    lines = text.splitlines()
    complete = [json.loads(line) for line in lines[:-1]]  # every line but a last one cut short is whole
    recs = read_log(log_path(tmp_path))
    assert recs[: len(complete)] == complete
    commands = [r for r in recs if r["kind"] == "command"]
    assert len(commands) >= seen
    assert [r["step"] for r in commands] == list(range(1, len(commands) + 1))
    assert all("wall" in r for r in recs)
    last = last_motors(tmp_path)
    assert all(b != (0, 0) for b in last.values())  # nobody could stop them
    # write-ahead: what each motor last got is in the last logged command, or the one before it
    # (killed between the log write and that robot's bytes; or between its two motor commands)
    for name, k in zip(ROBOTS, range(3)):
        logged = [c["robots"][k]["bytes"] for c in commands[-2:]]
        for side in (0, 1):
            assert last[name][side] in [b[side] for b in logged], (name, last[name], logged)


SCRIPT = textwrap.dedent("""
    import sys
    from formation_env.hardware.harness import emulated_run
    from baselines import NavigationFunctionPolicy

    run = emulated_run(leader="circle", max_cycles=10000, log_path=sys.argv[1], motor_report=sys.argv[2])
    env = run.env
    policy = NavigationFunctionPolicy.for_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(policy(obs))
    print("moving", flush=True)
    if sys.argv[3] == "raise":
        raise RuntimeError("between steps")
    # "end": the script just ends, without close() or `with`
""")


@pytest.mark.parametrize(("how", "why"), [("raise", "uncaught RuntimeError: between steps"),
                                          ("end", "interpreter exit without close()")])
def test_a_script_that_ends_without_close_stops_the_robots(tmp_path, how, why):
    script = tmp_path / "user_script.py"
    script.write_text(SCRIPT)
    log, report = tmp_path / "run.jsonl", tmp_path / "motors.jsonl"
    done = subprocess.run([sys.executable, str(script), str(log), str(report), how], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=WAIT)
    assert "moving" in done.stdout, done.stderr
    assert done.returncode == (1 if how == "raise" else 0), done.stderr
    moving = [json.loads(line) for line in report.read_text().splitlines()]
    assert any((m["left"], m["right"]) != (0, 0) for m in moving)
    assert last_motors(tmp_path) == {r: (0, 0) for r in ROBOTS}
    recs = read_log(log)
    assert recs[-1]["kind"] == "end" and why in recs[-1]["why"]


BLOCK_SERIAL = textwrap.dedent("""
    import sys

    class NoSerial:
        def find_spec(self, name, path=None, target=None):
            if name == "serial" or name.startswith("serial."):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, NoSerial())
    sys.modules.pop("serial", None)
""")


def test_emulate_without_the_hardware_extra_says_which_to_install(tmp_path):
    code = BLOCK_SERIAL + textwrap.dedent("""
        from formation_env.apps.cli import main
        sys.exit(main(["robots", "run", "--emulate", "--log-dir", sys.argv[1]]))
    """)
    logs = tmp_path / "logs"
    done = subprocess.run([sys.executable, "-c", code, str(logs)], cwd=tmp_path, env=_env(), capture_output=True,
                          text=True, timeout=WAIT)
    assert done.returncode == 2, done.stderr
    assert "hardware" in done.stderr and "pip install" in done.stderr and "Traceback" not in done.stderr
    assert not logs.exists() or not any(logs.iterdir())  # no log file left behind


def test_the_emulator_itself_needs_no_pyserial(tmp_path):
    code = BLOCK_SERIAL + textwrap.dedent("""
        import os, select
        from formation_env.hardware.emulator import Emulated3pi

        emu = Emulated3pi()
        path = emu.start_pty()
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        import tty; tty.setraw(fd)
        os.write(fd, bytes([0x81]))
        got = b""
        while len(got) < 6 and select.select([fd], [], [], 5.0)[0]:
            got += os.read(fd, 6 - len(got))
        emu.close()
        assert "serial" not in sys.modules
        print(got.decode())
    """)
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=WAIT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "3pi1.1"


@pytest.mark.parametrize("argv", [["robots", "check", "--config", "examples/robots.toml"],
                                  ["robots", "check", "--emulate"]])
def test_every_robots_command_without_pyserial_names_the_extra(tmp_path, argv):
    """Not only ``run``: any ``robots`` command that reaches for pyserial says which extra brings it."""
    code = BLOCK_SERIAL + textwrap.dedent(f"""
        from formation_env.apps.cli import main
        sys.exit(main({argv!r}))
    """)
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, env=_env(), capture_output=True, text=True,
                          timeout=WAIT)
    assert "Traceback" not in done.stderr, done.stderr
    if done.returncode != 0:  # a command that needs no link may pass; one that needs it names the extra
        assert done.returncode == 2, done.stderr
        assert "'hardware' extra" in done.stderr and "pip install" in done.stderr, done.stderr
