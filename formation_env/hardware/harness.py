"""The whole real-robot stack against emulated robots and a simulated camera.

:func:`emulated_run` starts one :class:`~formation_env.hardware.emulator.Emulated3pi`
per robot (on a pty or a TCP socket), opens a real
:class:`~formation_env.hardware.link.Link` to each, watches them with a
:class:`~formation_env.hardware.camera.SimulatedCamera` (noise, latency) and
builds a :class:`~formation_env.hardware.env.RealFormationEnv` on top — the code
path of a real run except for the bytes' destination and the poses' origin.
With a :class:`~formation_env.hardware.clock.SimulatedClock` (default) it runs
faster than real time; the env paces itself on a
:class:`~formation_env.hardware.emulator.FleetClock` around that clock, so every
command takes effect at the clock time it was sent. Units: metres, seconds, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formation_env.formation import FormationSpec, preset
from formation_env.hardware.camera import SimulatedCamera
from formation_env.hardware.clock import SimulatedClock
from formation_env.hardware.emulator import Emulated3pi, EmulatedFleet, FleetClock
from formation_env.hardware.env import RealFormationEnv
from formation_env.hardware.link import Link
from formation_env.hardware.log import RunLog
from formation_env.hardware.safety import SafetyLimits
from formation_env.hardware.wheels import WheelCalibration, ideal_robot
from formation_env.robot import RobotParams
from formation_env.starts import make_start
from formation_env.validation import number


@dataclass
class EmulatedRun:
    """What :func:`emulated_run` built; ``close()`` closes the env, then the emulators."""

    env: RealFormationEnv
    fleet: EmulatedFleet
    camera: SimulatedCamera
    clock: Any
    links: list[Link]
    log: RunLog | None
    start_poses: list = field(default_factory=list)

    def close(self, why: str | None = None) -> None:
        """Close the env (``why`` as in :meth:`RealFormationEnv.close`), then the emulators."""
        try:
            self.env.close(why)
        finally:
            self.fleet.close()

    def __enter__(self) -> EmulatedRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def emulated_run(
    *,
    formation: str | FormationSpec = "triangle",
    leader: Any = "circle",
    init: Any = "random",
    seed: int = 0,
    max_cycles: int = 600,
    dt: float = 0.05,
    noise: float = 0.002,
    heading_noise: float = 0.01,
    latency: float = 0.1,
    transport: str = "pty",
    clock: Any = None,
    log_path: str | Path | None = None,
    limits: SafetyLimits | None = None,
    calibration: WheelCalibration | None = None,
    true_calibration: WheelCalibration | None = None,
    emulated_robot: RobotParams | None = None,
    drive_leader: bool = True,
    link_timeout: float = 0.1,
    motor_report: str | Path | None = None,
    **env_kwargs: Any,
) -> EmulatedRun:
    """Emulated robots at a start drawn like the env's ``init`` (seeded), links, a simulated
    camera and a :class:`RealFormationEnv`; see the module docstring.

    ``calibration`` is the bridge's, ``true_calibration`` the emulated motors' (default:
    the same), ``emulated_robot`` the emulated drive physics (3pi lag and dead band),
    ``motor_report`` a file the emulated robots append their motor bytes to
    (:meth:`~formation_env.hardware.emulator.Emulated3pi.report_to`). ``noise``,
    ``heading_noise`` and ``latency`` (m, rad, s) must be finite and ≥ 0.
    """
    for key, value in (("noise", noise), ("heading_noise", heading_noise), ("latency", latency)):
        number(key, value, minimum=0.0)
    if transport not in ("pty", "tcp"):
        raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
    clock = clock or SimulatedClock()
    spec = preset(formation) if isinstance(formation, str) else formation
    calibration = calibration or WheelCalibration()
    true_calibration = true_calibration or calibration
    physics = emulated_robot or RobotParams(wheel_base=true_calibration.wheel_base, wheel_speed_max=1.0)
    start = make_start(init, np.random.default_rng(seed), spec, ideal_robot(calibration))
    robots = [
        Emulated3pi(pose, robot=physics, calibration=true_calibration, clock=clock, seed=seed + i,
                    name="leader" if i == 0 else f"follower_{i}")
        for i, pose in enumerate(start)
    ]
    fleet = EmulatedFleet(robots)
    try:
        if motor_report is not None:
            for r in robots:
                r.report_to(str(motor_report))
        urls = [r.start_pty() if transport == "pty" else r.start_tcp() for r in robots]
        links = [Link(url, robot.name, timeout=link_timeout) for url, robot in zip(urls, robots)]
        if not drive_leader:
            links[0] = None
        fleet.links = links
        camera = SimulatedCamera(fleet.poses, clock, noise=noise, heading_noise=heading_noise,
                                 latency=latency, seed=seed)
        log = RunLog(log_path) if log_path is not None else None
        limits = limits or SafetyLimits(arena=3.0)
        env = RealFormationEnv(links, camera, calibrations=[calibration] * len(robots), limits=limits,
                               clock=FleetClock(clock, fleet),
                               log=log, formation=spec, leader=leader, max_cycles=max_cycles, dt=dt, **env_kwargs)
    except BaseException:
        fleet.close()
        raise
    return EmulatedRun(env, fleet, camera, clock, links, log, start)
