"""``formation-env robots calibrate | check | run``: the real-robot bridge from the command line.

Wire it into the main CLI with ``_add_lazy(sub, "robots", "formation_env.apps.robots", ...)``:
this module exposes ``add_arguments(parser)`` and ``run_from_args(args) -> int`` and
imports pyserial and OpenCV only inside the commands.

* ``run --emulate``: the whole real-robot stack (links over ptys, wheel bytes, safety,
  log) against emulated 3pi robots and a simulated camera (noise, latency), on a
  simulated clock: one episode with the navigation-function baseline, then the
  robots are stopped, the log is written to ``--log-dir`` (default: the current
  folder) and a summary is printed.
* ``run --config robots.toml --camera 0 --homography H.json``: the same on real robots.
* ``check``: does a planned run fit the hardware (speed and wheel limits,
  clearances, arena, battery)? Exit status 1 if not.
* ``calibrate``: drive each robot straight and spinning at a few bytes, measure
  with the pose source and fit ``speed_per_byte``, ``b0`` and ``wheel_base``.

Every number on the command line and in the config is checked (finite, in range, of the
right type); a bad one exits 2 with a message naming it. Exit statuses: 0 done, 1 a check
failed or a safety stop, 2 bad input, 130 Ctrl-C, 143 SIGTERM, 129 SIGHUP — in every case
after every reachable robot was stopped. ``run`` needs pyserial (the ``hardware`` extra),
also with ``--emulate``; without it, it says so before writing anything.

Units: metres, seconds, radians, millivolts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from baselines import NavigationFunctionPolicy
from formation_env.formation import PRESETS, preset
from formation_env.geometry import unicycle_arc, wrap_angle
from formation_env.hardware.camera import ArucoCamera, SimulatedCamera
from formation_env.hardware.clock import RealClock, SimulatedClock
from formation_env.hardware.emulator import Emulated3pi, EmulatedFleet, FleetClock
from formation_env.hardware.env import KeyboardInput, RealFormationEnv, describe_end
from formation_env.hardware.harness import emulated_run
from formation_env.hardware.link import Link, LinkError
from formation_env.hardware.log import RunLog
from formation_env.hardware.safety import SafetyLimits, SafetyStop, Terminated
from formation_env.hardware.wheels import (
    FleetConfig,
    RobotConfig,
    WheelCalibration,
    ideal_robot,
    load_config,
    save_config,
)
from formation_env.leaders import LEADERS, make_leader
from formation_env.robot import wheel_speeds
from formation_env.starts import INITS
from formation_env.validation import number


def _number(*, positive: bool = False, minimum: float | None = None, maximum: float | None = None,
            integer: bool = False):
    """An argparse ``type`` checking a number with :func:`formation_env.validation.number`:
    argparse then names the option and exits 2 with the reason (no traceback)."""

    def parse(text: str) -> float | int:
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a number'}, "
                                             f"got {text!r}") from None
        try:
            number("the value", value, positive=positive, minimum=minimum)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err).removeprefix("the value ")) from None
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be ≤ {maximum:g}, got {value!r}")
        return value

    parse.__name__ = "number"
    return parse


POSITIVE = _number(positive=True)
NON_NEGATIVE = _number(minimum=0.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="robots_command", required=True)

    def camera_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--camera", default="0", help="camera index or URL for cv2.VideoCapture (real robots)")
        p.add_argument("--homography", help="JSON file with the 3x3 image-to-floor homography (real robots)")
        p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", help="robot config file (.toml or .json): ports, marker ids, calibration")
        p.add_argument("--emulate", action="store_true", help="emulated robots and a simulated camera")
        p.add_argument("--formation", default="triangle", choices=sorted(PRESETS))
        p.add_argument("--leader", default="stop", choices=sorted(LEADERS))
        p.add_argument("--max-cycles", type=_number(integer=True, minimum=1), default=600,
                       help="steps of the episode (default 600 = 30 s)")
        p.add_argument("--dt", type=POSITIVE, default=0.05, help="control period (s)")
        p.add_argument("--arena", type=POSITIVE, default=None, help="arena half-width (m)")
        p.add_argument("--v-max", type=POSITIVE, default=None,
                       help="speed limit (m/s; default: the config's [limits], else 0.3)")
        p.add_argument("--omega-max", type=POSITIVE, default=None,
                       help="turn-rate limit (rad/s; default: the config's [limits], else 4.0)")
        p.add_argument("--battery-min", type=_number(minimum=0.0, maximum=7000.0), default=None,
                       help="battery floor (mV, 0–7000)")
        p.add_argument("--seed", type=_number(integer=True, minimum=0), default=0)

    run = sub.add_parser("run", help="one episode with the navigation-function baseline")
    common(run)
    run.add_argument("--init", default="random", choices=sorted(INITS),
                     help="where emulated robots start (real robots start where they are)")
    run.add_argument("--log-dir", default=".", help="folder for the run log (default: current folder)")
    run.add_argument("--noise", type=NON_NEGATIVE, default=0.002, help="simulated camera position noise (m)")
    run.add_argument("--heading-noise", type=NON_NEGATIVE, default=0.01, help="simulated camera heading noise (rad)")
    run.add_argument("--latency", type=NON_NEGATIVE, default=0.1, help="simulated camera latency (s)")
    run.add_argument("--real-time", action="store_true", help="emulate on the wall clock, not a simulated one")
    camera_options(run)
    run.add_argument("--keyboard", action="store_true", help="drive the leader from the keyboard (leader external)")
    run.add_argument("--motor-report", metavar="FILE",
                     help="with --emulate: the emulated robots append their motor bytes here (JSON lines)")

    check = sub.add_parser("check", help="does a planned run fit the hardware?")
    common(check)
    check.add_argument("--margin", type=NON_NEGATIVE, default=0.02, help="clearance required between bodies (m)")
    check.add_argument("--homography", help="JSON file with the 3x3 image-to-floor homography, to check")

    cal = sub.add_parser("calibrate", help="fit speed per byte, dead band and wheel base")
    common(cal)
    cal.add_argument("--robot", action="append", help="robot name to calibrate (default: all)")
    cal.add_argument("--bytes", default="20,40,60", help="speed bytes to test (comma-separated)")
    cal.add_argument("--seconds", type=POSITIVE, default=1.0, help="duration of each test drive (s)")
    cal.add_argument("--out", help="write the fitted config (JSON) here")
    camera_options(cal)
    parser.set_defaults(func=run_from_args)


def run_from_args(args: argparse.Namespace) -> int:
    """Run a ``robots`` command; exit status 0 ok, 1 failed check / safety stop, 2 bad input,
    130 Ctrl-C, 128 + n for a termination signal n (SIGTERM 143, SIGHUP 129)."""

    handlers = {"run": _run, "check": _check, "calibrate": _calibrate}
    try:
        return handlers[args.robots_command](args)
    except KeyboardInterrupt:
        print("interrupted: robots stopped", file=sys.stderr)
        return 130
    except Terminated as err:
        print(f"terminated by {err.signame}: robots stopped", file=sys.stderr)
        return 128 + err.signum
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ImportError as err:
        print(f"error: {_extra_hint(err, args.robots_command)}", file=sys.stderr)
        return 2


#: the extra that brings each optional module the robots' commands import
EXTRA_OF_MODULE = {"serial": "hardware", "cv2": "hardware"}


def _extra_hint(err: ImportError, command: str) -> str:
    """``err`` as a message; for a missing optional module, which extra to install for ``robots command``."""
    root = (err.name or "").split(".")[0]
    extra = EXTRA_OF_MODULE.get(root)
    if extra is None:
        return str(err)
    return (f"robots {command} needs the '{root}' module: install the '{extra}' extra "
            f"(pip install 'formation-env[{extra}]')")


def _require_serial() -> None:
    """The links need pyserial (the ``hardware`` extra); the emulator itself needs nothing."""
    try:
        import serial  # noqa: F401
    except ImportError:
        raise ImportError("robots run needs pyserial for the serial links, also with --emulate: "
                          "install the 'hardware' extra (pip install 'formation-env[hardware]')") from None


def load_homography(path: str | Path) -> list[list[float]]:
    """A 3x3 image-to-floor homography from a JSON file (a list of 3 rows of 3 numbers, finite,
    invertible); ``ValueError`` naming the file otherwise."""
    import numpy as np

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the homography (JSON, 3 rows of 3 numbers): {err}") from None
    if not (isinstance(data, list) and len(data) == 3 and all(isinstance(r, list) and len(r) == 3 for r in data)):
        raise ValueError(f"{path}: the homography must be 3 rows of 3 numbers, got {data!r}")
    H = [[number(f"{path}: H[{i}][{j}]", v) for j, v in enumerate(row)] for i, row in enumerate(data)]
    if abs(float(np.linalg.det(np.array(H)))) < 1e-12:
        raise ValueError(f"{path}: the homography is singular (determinant 0): it maps no image to the floor")
    return H


# --- helpers ------------------------------------------------------------------------------------
def _limits(args: argparse.Namespace, config: Any = None):
    """The run's :class:`SafetyLimits`: the command line over the config's ``[limits]`` table."""

    arena = args.arena if args.arena is not None else (config.arena if config is not None else None)
    if arena is None and args.emulate:
        arena = 3.0
    battery = args.battery_min if args.battery_min is not None else (
        config.battery_min_mv if config is not None else 4200.0)
    table = dict(config.limits) if config is not None else {}
    for key in ("v_max", "omega_max"):
        if getattr(args, key) is not None:
            table[key] = getattr(args, key)
    return SafetyLimits(arena=arena, battery_min_mv=battery, **table)


def _config(args: argparse.Namespace):

    if args.config is None:
        if not args.emulate:
            raise ValueError("give --config robots.toml for real robots, or --emulate")
        return None
    return load_config(args.config)


def _real_camera(args: argparse.Namespace, config: Any):
    """The ceiling camera of a real fleet (ArUco markers, homography from ``--homography``)."""
    import cv2

    if args.homography is None:
        raise ValueError("real robots need --homography H.json (3x3 image-to-floor matrix)")
    H = load_homography(args.homography)
    source = int(args.camera) if args.camera.isdigit() else args.camera
    robots = config.robots
    missing = [r.name for r in robots if r.marker_id is None]
    if missing:
        raise ValueError(f"every robot in the config needs a marker_id; missing for {missing}")
    capture = cv2.VideoCapture(source)
    if hasattr(capture, "isOpened") and not capture.isOpened():
        raise ValueError(f"--camera {args.camera!r}: cannot open this camera (an index such as 0, or a URL)")
    return ArucoCamera([r.marker_id for r in robots], H, capture=capture,
                       dictionary=args.dictionary,
                       heading_offsets=[r.calibration.marker_heading_offset for r in robots])


def _real_env(args: argparse.Namespace, config: Any, limits: Any, log: Any):

    camera = _real_camera(args, config)
    robots = config.robots
    links = [None if r.port is None else Link(r.port, r.name) for r in robots]  # None: declared port "none"
    leader = "external" if args.keyboard else args.leader
    return RealFormationEnv(links, camera, calibrations=[r.calibration for r in robots],
                            names=[r.name for r in robots], limits=limits, log=log,
                            leader_input=KeyboardInput() if args.keyboard else None,
                            formation=args.formation, leader=leader, max_cycles=args.max_cycles, dt=args.dt)


def _check_links(config: Any, formation: str) -> None:
    """A real run drives every robot the config names; their number must fit the formation."""

    need = preset(formation).n_robots
    if len(config.robots) != need:
        raise ValueError(f"the config has {len(config.robots)} robots, the formation {formation!r} needs {need}")
    if all(r.port is None for r in config.robots):
        raise ValueError("no robot in the config has a port: nothing to drive")


# --- run ----------------------------------------------------------------------------------------
def _run(args: argparse.Namespace) -> int:


    config = _config(args)
    limits = _limits(args, config)
    _require_serial()  # before the log exists: a missing extra leaves no file behind
    if args.motor_report is not None and not args.emulate:
        raise ValueError("--motor-report needs --emulate (it is written by the emulated robots)")
    if not args.emulate:
        _check_links(config, args.formation)
    log = RunLog.in_folder(args.log_dir)
    run = None
    try:
        if args.emulate:
            cal = config.robots[1].calibration if config is not None and len(config.robots) > 1 else None
            log.close()
            run = emulated_run(formation=args.formation, leader=args.leader, init=args.init, seed=args.seed,
                               max_cycles=args.max_cycles, dt=args.dt, noise=args.noise,
                               heading_noise=args.heading_noise, latency=args.latency, limits=limits,
                               clock=RealClock() if args.real_time else None, log_path=log.path, calibration=cal,
                               motor_report=args.motor_report)
            env = run.env
        else:
            env = _real_env(args, config, limits, log)
    except BaseException:
        log.close()
        if log.path.exists() and log.path.stat().st_size == 0:
            log.path.unlink()  # nothing ran: no empty log left behind
        raise
    status = 0
    why = None
    try:
        policy = NavigationFunctionPolicy.for_env(env)
        obs, infos = env.reset(seed=args.seed)
        policy.reset()
        while env.agents:
            obs, rewards, terms, truncs, infos = env.step(policy(obs))
    except SafetyStop as err:
        print(f"safety stop: {err.reason}", file=sys.stderr)
        status = 1
    except BaseException as err:  # Ctrl-C, SIGTERM/SIGHUP (Terminated), anything else: stop, then re-raise
        why = describe_end(err)
        raise
    finally:
        if run is not None:
            run.close(why)
        else:
            env.close(why)
        summary = env.summary()
    errors = summary["final_local_error"]
    print(f"robots run ({'emulated' if args.emulate else 'real'}): {args.formation}, leader {args.leader}, "
          f"{summary['steps']} steps ({summary['time']:.1f} s)")
    print("final formation error: " + ", ".join(f"follower_{k} {e:.4f} m" for k, e in enumerate(errors, 1))
          + (f" (max {max(errors):.4f} m)" if errors else ""))
    print(f"stops sent: {summary['stops_sent']} to {len(env.links)} robots "
          f"(stop-all events: {summary['safety_stops']}"
          + (f", tripped: {summary['tripped']}" if summary["tripped"] else "") + ")")
    print(f"log: {summary['log']}")
    if summary["unstopped"]:  # a port vanished: no stop could reach these robots
        print(f"NOT STOPPED (no stop could be sent; stop them by hand): {', '.join(summary['unstopped'])}",
              file=sys.stderr)
        status = 1
    return status


# --- check --------------------------------------------------------------------------------------
def _check(args: argparse.Namespace) -> int:
    import numpy as np

    config = _config(args)
    limits = _limits(args, config)
    cals = [r.calibration for r in config.robots] if config is not None else [WheelCalibration()] * 3
    names = [r.name for r in config.robots] if config is not None else None
    formation = preset(args.formation)
    robot = ideal_robot(cals[min(1, len(cals) - 1)])
    results: list[tuple[bool, str]] = []
    if names is not None and len(names) != formation.n_robots:
        results.append((False, f"the config has {len(names)} robots, the formation needs {formation.n_robots}"))
    if config is not None:
        for r in config.robots:
            results.append((True, f"{r.name}: link {r.port}" if r.port is not None else
                            f"{r.name}: no link (port = \"none\"): not driven by the bridge, moved by something else"))
    if args.homography is not None:
        load_homography(args.homography)
        results.append((True, f"homography {args.homography}: 3x3, finite, invertible"))
    # speed and wheel limits
    for i, cal in enumerate(cals[: formation.n_robots]):
        name = names[i] if names else ("leader" if i == 0 else f"follower_{i}")
        need = max(abs(w) for w in wheel_speeds(limits.v_max, 0.0, cal.wheel_base)
                   + wheel_speeds(0.0, limits.omega_max, cal.wheel_base))
        ok = need <= cal.wheel_limit + 1e-9
        results.append((ok, f"{name}: wheel speed needed {need:.3f} m/s, limit {cal.wheel_limit:.3f} m/s "
                            f"(byte 127 gives {cal.speed_per_byte * (127 - cal.b0):.3f} m/s)"
                            + ("" if ok else ": commands will be scaled down")))
    program = make_leader(args.leader, limits.v_max, limits.omega_max)
    results.append((program.v_bound <= limits.v_max and program.omega_bound <= limits.omega_max,
                    f"leader program {args.leader}: |v0| ≤ {program.v_bound:.3f} m/s, |ω0| ≤ "
                    f"{program.omega_bound:.3f} rad/s within limits {limits.v_max} m/s, {limits.omega_max} rad/s"))
    # clearances
    centres = formation.desired_centres(robot.d)
    gap = min(math.dist(a, b) for i, a in enumerate(centres) for b in centres[i + 1:]) - 2 * robot.body_radius
    results.append((gap >= args.margin, f"clearance between bodies in formation: {gap:.3f} m "
                                         f"(need ≥ {args.margin:.3f} m)"))
    # arena: the leader's path over the episode from the origin, plus the formation's extent
    if limits.arena is not None:
        program.reset(np.random.default_rng(args.seed))
        x = y = th = 0.0
        reach = 0.0
        extent = max(math.hypot(cx, cy) for cx, cy in centres) + robot.body_radius
        for k in range(args.max_cycles):
            v0, w0 = program(k * args.dt, (x, y, th))
            x, y, th = unicycle_arc(x, y, th, v0, w0, args.dt)
            reach = max(reach, abs(x) + extent, abs(y) + extent)
        edge = limits.arena - limits.arena_margin
        results.append((reach <= edge, f"arena: the formation reaches {reach:.3f} m from the centre "
                                       f"(edge {edge:.3f} m) with the leader starting at the centre"))
    else:
        results.append((True, "arena: none given (no arena check)"))
    # battery
    if config is not None and not args.emulate:

        for r in config.robots:
            if r.port is None:
                continue
            try:
                with Link(r.port, r.name) as link:
                    sig = link.handshake()
                    mv = link.battery_mv()
                    rt = link.round_trip()
                results.append((mv >= limits.battery_min_mv,
                                f"{r.name}: {sig}, battery {mv} mV (min {limits.battery_min_mv:.0f}), "
                                f"round trip {rt * 1000:.1f} ms"))
            except LinkError as err:
                results.append((False, f"{r.name}: {err}"))
    else:
        results.append((True, "battery: not checked (no robots connected)"))
    for ok, text in results:
        print(("ok    " if ok else "FAIL  ") + text)
    bad = sum(not ok for ok, _ in results)
    print("the run fits the hardware" if not bad else f"{bad} check(s) failed")
    return 0 if not bad else 1


# --- calibrate ----------------------------------------------------------------------------------
def _calibration_rig(args: argparse.Namespace):
    """``(links, camera, clock, names, truths, close)`` for calibration: the robots of ``--config``
    with the ceiling camera, or (``--emulate``) one emulated robot whose true motors differ from
    the defaults, with a simulated camera. ``truths`` are the emulated robots' true calibrations."""

    config = _config(args)  # validates --config / --emulate
    if not args.emulate:

        robots = [r for r in config.robots if r.port is not None and (not args.robot or r.name in args.robot)]
        if not robots:
            raise ValueError("no robot with a serial port to calibrate (check --config and --robot)")
        camera = _real_camera(args, config)
        index = {r.name: i for i, r in enumerate(config.robots)}
        links = [Link(r.port, r.name) for r in robots]
        return links, camera, RealClock(), [index[r.name] for r in robots], [None] * len(robots), lambda: None

    clock = SimulatedClock()
    truth = WheelCalibration(speed_per_byte=0.0072, b0=9.0, wheel_base=0.083)
    robots = [Emulated3pi(robot=None, calibration=truth, clock=clock, name="robot")]
    robots[0].robot = robots[0].robot.replace(wheel_base=truth.wheel_base)
    fleet = EmulatedFleet(robots)
    links = [Link(r.start_pty(), r.name) for r in robots]
    fleet.links = links
    camera = SimulatedCamera(fleet.poses, clock, noise=0.001, heading_noise=0.005, seed=args.seed)
    # the bridge sleeps on a FleetClock: a motor command takes effect when it was sent, not after the jump
    return links, camera, FleetClock(clock, fleet), [0], [truth], fleet.close


def _speed_bytes(text: str) -> list[int]:
    """``--bytes``: at least two distinct motor speed bytes 1–127, comma-separated."""
    try:
        values = [int(b) for b in text.split(",")]
    except ValueError:
        raise ValueError(f"--bytes must be comma-separated integers 1–127, got {text!r}") from None
    if any(not 1 <= b <= 127 for b in values) or len(set(values)) < 2:
        raise ValueError(f"--bytes needs at least two distinct speed bytes in 1–127 to fit a line, got {text!r}")
    return values


def _calibrate(args: argparse.Namespace) -> int:
    """Drive each robot straight and spinning at ``--bytes`` and fit, from the camera's poses, the
    speed per byte, the dead-band offset ``b0`` and the wheel base (robots need room to move)."""
    import numpy as np

    test_bytes = _speed_bytes(args.bytes)
    links, camera, clock, indices, truths, close = _calibration_rig(args)
    fitted = []
    try:
        for link, index, truth in zip(links, indices, truths):
            link.open()
            link.handshake()

            def drive(left: int, right: int, link: Link = link, index: int = index) -> tuple[float, float]:
                link.motors(left, right)
                clock.sleep(0.3)  # let the lag settle
                a = camera.read().poses[index]
                turned, last = 0.0, a[2]
                steps = max(1, int(args.seconds / 0.05))
                for _ in range(steps):
                    clock.sleep(0.05)
                    p = camera.read().poses[index]
                    turned += wrap_angle(p[2] - last)
                    last = p[2]
                link.stop()
                clock.sleep(0.3)
                return math.dist(a[:2], p[:2]) / (steps * 0.05), turned / (steps * 0.05)

            speeds = [drive(b, b)[0] for b in test_bytes]
            k, intercept = np.polyfit(test_bytes, speeds, 1)
            b0 = -intercept / k
            rates = [abs(drive(-b, b)[1]) for b in test_bytes]
            rims = [k * (b - b0) for b in test_bytes]
            wheel_base = float(np.mean([2 * r / w for r, w in zip(rims, rates) if w > 0]))
            port = None if args.emulate else link.url
            fitted.append((link.name, port, WheelCalibration(speed_per_byte=float(k), b0=float(b0),
                                                             wheel_base=wheel_base)))
            line = (f"{link.name}: speed per byte {k * 1000:.2f} mm/s, dead band b0 {b0:.2f}, wheel base "
                    f"{wheel_base * 1000:.1f} mm")
            if truth is not None:
                line += (f" (true: {truth.speed_per_byte * 1000:.2f} mm/s, {truth.b0:.2f}, "
                         f"{truth.wheel_base * 1000:.1f} mm)")
            print(line)
    finally:
        for link in links:
            link.close()  # stops the robot
        close()
    if args.out:
        path = save_config(FleetConfig(tuple(RobotConfig(name, port, calibration=c) for name, port, c in fitted)),
                           args.out)
        print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m formation_env.apps.robots run --emulate`` without the main CLI."""
    parser = argparse.ArgumentParser(prog="formation-env robots")
    add_arguments(parser)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
