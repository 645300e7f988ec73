"""The real-robot bridge: the ``leader_follower_v0`` env on Pololu 3pi robots over serial
links, with poses from a ceiling camera (extra ``hardware``: pyserial, OpenCV).

==================== ===============================================================
module               what
==================== ===============================================================
``link``             the 3pi serial-slave protocol (:class:`Link`, :class:`LinkError`)
``wheels``           ``(v, ω)`` → motor bytes, per-robot calibration files
``camera``           :class:`ArucoCamera`, :class:`SimulatedCamera`, :class:`ReplaySource`
``env``              :class:`RealFormationEnv` (the sim env with a :class:`RobotWorld`)
``safety``           stopping every robot: limits, stale poses, liveness, watchdog, …
``log``              the JSON-lines run log, written ahead, fsync-ed off the control thread
``emulator``         an emulated 3pi on a pty or TCP socket, with faults
``harness``          the whole stack against emulated robots (:func:`emulated_run`)
``clock``            real and simulated clocks for pacing
``cli``              ``formation-env robots calibrate | check | run``
==================== ===============================================================

pyserial and OpenCV are imported only when a port is opened or a camera built.
Units: metres, seconds, radians.
"""

from formation_env.hardware.camera import ArucoCamera, PoseFrame, ReplaySource, SimulatedCamera
from formation_env.hardware.clock import RealClock, SimulatedClock
from formation_env.hardware.env import LeaderInput, RealFormationEnv, RobotWorld
from formation_env.hardware.link import Link, LinkError, LinkTimeout
from formation_env.hardware.log import RunLog, read_log
from formation_env.hardware.safety import SafetyLimits, SafetyStop, Terminated
from formation_env.hardware.wheels import WheelCalibration, WheelMapper, load_config

__all__ = [
    "ArucoCamera", "Link", "LinkError", "LinkTimeout", "LeaderInput", "PoseFrame", "RealClock",
    "RealFormationEnv", "ReplaySource", "RobotWorld", "RunLog", "SafetyLimits", "SafetyStop",
    "SimulatedCamera", "Terminated", "SimulatedClock", "WheelCalibration", "WheelMapper", "load_config", "read_log",
]
