"""Rigid-body world in pymunk: differential-drive robots with top-down friction.

Each robot is a dynamic disc (radius ``h``, mass ``m``) pulled by a kinematic
*control body* through two constraints, the top-down friction pattern of
pymunk's ``tank.py`` example:

* a ``PivotJoint`` at the axle centre with ``max_bias = 0`` (velocity only) and
  ``max_force = traction_force``: the centre's velocity follows the control
  body's, which always points along the heading, so the robot cannot slip
  sideways unless something pushes it harder than its wheels grip;
* a ``GearJoint`` with ``max_bias = 0`` and ``max_force = traction_torque``: the
  turn rate follows the control body's.

Robots collide with each other (and with optional arena walls) as ordinary
pymunk circles, so they push with bounded force and do not interpenetrate.
Contacts are inelastic and the drives are the only source of motion, so a
body never moves much faster than its drive's top speed: at most about
``√2 · wheel_speed_max`` when it is shoved sideways at full speed while driving
at full speed, before its grip stops the slip.

Chipmunk integrates positions *before* it solves velocities: a velocity set now
moves the body during the next substep, when its heading has already turned
by ``ω·dt``. The control velocity is therefore aimed along the heading the
body will have mid-way through the substep in which it is used, with the arc's
chord length: in free motion every substep is then an exact unicycle arc, one
substep late.

Contacts are found after each substep's position update, so two robots closing
at speed ``u`` first overlap by up to ``u τ`` (``τ = dt / substeps``, one
substep) before the contact stops them; then 40 % of the overlap is corrected
per substep, down to ``COLLISION_SLOP``. Two robots meeting head-on at 0.5 m/s
each overlap by up to 1 cm in the 10 ms substep they meet (the default), 2.2 mm
three substeps later and under 1 mm a control step later; with one 50 ms
substep, by up to 5 cm. A contact the drives keep pushing rests within about
``F τ² / m`` of touching (``F`` the traction force): 1 mm with 10 ms substeps.
Robots closing by more than ``2 h`` (two body radii) in one substep can pass
through each other: at 1 m/s, substeps longer than 95 ms.
``tests/test_stress_physics.py`` measures these bounds.

Overlapping starts are pushed apart by the same correction. Positions then jump
(by up to 40 % of an overlap per substep, metres per second if read as speed)
while the bodies' velocities stay those the drives give them; twelve robots
started at one point are apart within 0.3 s (0.4 s with one 50 ms substep).
Robots started at exactly the same point are separated along +x (Chipmunk's
contact normal for coincident circles) and stay in a line; where the line does
not fit between walls they stay jammed, overlapping but at rest.

Arena walls are static segments of radius ``r ≥ WALL_RADIUS`` (1 m) laid along
the outside of the arena, their inner faces on its boundary. A contact pushes a
robot away from the wall's centre line, so a thin wall let a robot through once
it moved further than its radius plus the wall's in one substep (a robot at
0.5 m/s with 0.2 s substeps escaped the arena); a robot would now have to cross
``r`` in one substep, and ``r`` grows with the substep (to ``2 wheel_speed_max τ``)
to stay out of reach.

The hot path calls the Chipmunk functions that pymunk's ``Body`` properties and
``Space.step`` wrap, through pymunk's own CFFI handles, skipping the Python
layers (``Vec2d`` objects, property dispatch, the bookkeeping of deferred
additions and post-step callbacks, of which this world registers none).
``tests/test_physics.py`` holds the result bit-identical to stepping through
pymunk's public attributes and ``Space.step``.

A new ``pymunk.Space`` is built at every reset (Chipmunk caches
contact impulses, so reusing one would break replay). The old one is dropped
raw handles first, so that Chipmunk frees it while pymunk's ``Space`` still
holds its bodies and shapes, as pymunk does on its own. In the other order the
``Space`` and the bodies went first, the bodies to be collected later as
cyclic garbage; a garbage collection that ran while Chipmunk iterated over the
space being freed (a tracer or profiler allocating in pymunk's callbacks is
enough) then removed a body's shapes from the locked space, and Chipmunk
aborted the process.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from typing import Any

import pymunk

from formation_env.robot import RobotParams

#: pymunk releases this world is tested on: it calls pymunk's private CFFI layer
#: (``pymunk._chipmunk_cffi``, ``Body._body``, ``Space._space``), which may change in any other
PYMUNK_RANGE = ((7, 0), (8, 0))


def pymunk_problem(version: str) -> str | None:
    """Why pymunk ``version`` cannot run this world, or ``None`` if it can."""
    try:
        release = tuple(int(part) for part in version.split(".")[:2])
    except ValueError:
        release = ()
    low, high = PYMUNK_RANGE
    if len(release) == 2 and low <= release < high:
        return None
    return (
        f"formation_env's pymunk world needs pymunk >= {low[0]}.{low[1]}, < {high[0]}.{high[1]} "
        f"(it calls pymunk's private CFFI layer); found pymunk {version}: "
        f"pip install 'pymunk>={low[0]}.{low[1]},<{high[0]}.{high[1]}', or use dynamics='kinematic'"
    )


try:
    from pymunk._chipmunk_cffi import lib as _chipmunk
except ImportError:  # pragma: no cover - another pymunk: PymunkWorld() says so
    _chipmunk = None

#: Chipmunk's defaults assume pixels; in metres the allowed overlap must be tiny.
COLLISION_SLOP = 2e-4  # m
#: share of a contact's overlap corrected per substep (Chipmunk's default, 10 % per 1/60 s, lets
#: robots closing at 1 m/s sink in by half a centimetre)
CONTACT_CORRECTION = 0.4
SOLVER_ITERATIONS = 10
#: least radius of the arena walls (m): far more than a robot moves in one substep
WALL_RADIUS = 1.0


class PymunkWorld:
    """``n`` robots in a fresh pymunk space; ``dt`` is the control period (s).

    ``substeps`` physics steps of ``dt / substeps`` run per control step.
    ``arena`` is the half-width (m) of a square centred at the origin; with
    ``walls`` it is fenced by static segments.
    """

    def __init__(
        self,
        robot: RobotParams,
        n: int,
        dt: float,
        substeps: int = 5,
        arena: float | None = None,
        walls: bool = False,
    ) -> None:
        problem = pymunk_problem(pymunk.version)
        if problem is None and _chipmunk is None:  # pragma: no cover
            problem = pymunk_problem("unknown (no pymunk._chipmunk_cffi)")
        if problem is not None:
            raise RuntimeError(problem)
        self.robot = robot
        self.n = n
        self.dt = dt
        self.substeps = substeps
        self.h = dt / substeps
        self.arena = arena
        self.walls = walls
        self.x = [0.0] * n
        self.y = [0.0] * n
        self.theta = [0.0] * n
        self._spin = [0.0] * n  # angular velocities, read with the poses
        self._pointers: list = []
        self._space_handle = None
        #: the poses of the last reset and the body velocities of every step since, ``v`` then ``ω``
        #: of every robot (``2 n`` doubles a step), from which a copy rebuilds the space
        self._start: list[tuple[float, float, float]] | None = None
        self._inputs = array("d")
        self.space: pymunk.Space | None = None
        self.bodies: list[pymunk.Body] = []
        self.controls: list[pymunk.Body] = []

    def reset(self, poses: Sequence[tuple[float, float, float]]) -> None:
        self._release()
        self._start = [(float(x), float(y), float(theta)) for x, y, theta in poses]
        self._inputs = array("d")
        robot = self.robot
        space = pymunk.Space()
        space.collision_slop = COLLISION_SLOP
        space.collision_bias = (1.0 - CONTACT_CORRECTION) ** (1.0 / self.h)
        space.iterations = SOLVER_ITERATIONS
        moment = pymunk.moment_for_circle(robot.mass, 0.0, robot.body_radius)
        for x, y, theta in poses:
            body = pymunk.Body(robot.mass, moment)
            body.position = (float(x), float(y))
            body.angle = float(theta)
            shape = pymunk.Circle(body, robot.body_radius)
            shape.friction = 0.3
            shape.elasticity = 0.0
            control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            control.position = body.position
            pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
            pivot.max_bias = 0.0
            pivot.max_force = robot.traction_force
            gear = pymunk.GearJoint(control, body, 0.0, 1.0)
            gear.max_bias = 0.0
            gear.max_force = robot.traction_torque
            space.add(body, shape, control, pivot, gear)
            self.bodies.append(body)
            self.controls.append(control)
        if self.walls and self.arena is not None:
            # thick walls outside the arena, inner faces on its boundary (see the module docstring)
            r = max(WALL_RADIUS, 2.0 * robot.wheel_speed_max * self.h)
            c = self.arena + r  # the walls' core lines
            corners = [(-c, -c), (c, -c), (c, c), (-c, c)]
            for k in range(4):
                wall = pymunk.Segment(space.static_body, corners[k], corners[(k + 1) % 4], r)
                wall.friction = 0.3
                space.add(wall)
        self.space = space
        # Chipmunk's own handles: the hot path calls the C functions that pymunk's Body
        # properties and Space.step wrap (see the module docstring)
        self._pointers = [(b._body, c._body) for b, c in zip(self.bodies, self.controls)]
        self._space_handle = space._space
        self._read()

    def step(self, v: Sequence[float], omega: Sequence[float]) -> None:
        inputs = self._inputs
        inputs.extend(v)
        inputs.extend(omega)
        h = self.h
        half_h = 0.5 * h
        space, space_step = self._space_handle, _chipmunk.cpSpaceStep
        sin, cos = math.sin, math.cos
        set_velocity, set_spin = _chipmunk.cpBodySetVelocity, _chipmunk.cpBodySetAngularVelocity
        get_angle, get_spin = _chipmunk.cpBodyGetAngle, _chipmunk.cpBodyGetAngularVelocity
        # the first substep: heading mid-way through the next substep's position update (see the
        # module docstring) from the angles read after the last step; the turn over half a substep
        # and the speed along the chord of a substep's arc stay the same for the whole control step
        plan = []
        for (body, control), vi, w, theta, spin in zip(self._pointers, v, omega, self.theta, self._spin):
            half = w * half_h
            chord = vi * (sin(half) / half if half > 1e-9 or half < -1e-9 else 1.0)
            mid = theta + spin * h + half
            set_velocity(control, (chord * cos(mid), chord * sin(mid)))
            set_spin(control, w)
            plan.append((body, control, half, chord))
        space_step(space, h)
        for _ in range(self.substeps - 1):
            for body, control, half, chord in plan:  # a kinematic body keeps its turn rate
                mid = get_angle(body) + get_spin(body) * h + half
                set_velocity(control, (chord * cos(mid), chord * sin(mid)))
            space_step(space, h)
        self._read()

    def _read(self) -> None:
        get_position, get_angle = _chipmunk.cpBodyGetPosition, _chipmunk.cpBodyGetAngle
        get_spin = _chipmunk.cpBodyGetAngularVelocity
        x, y, theta, spin = self.x, self.y, self.theta, self._spin
        for i, (body, _) in enumerate(self._pointers):
            p = get_position(body)
            x[i] = p.x
            y[i] = p.y
            theta[i] = get_angle(body)
            spin[i] = get_spin(body)

    def speeds(self) -> list[tuple[float, float, float]]:
        """Each body's ``(vx, vy, ω)`` in the world frame (m/s, rad/s)."""
        return [(b.velocity.x, b.velocity.y, b.angular_velocity) for b in self.bodies]

    def close(self) -> None:
        self._release()

    def __getstate__(self) -> dict[str, Any]:
        """Pickling and ``copy.deepcopy``: the start poses and the body velocities of every step
        since, not the space. Pymunk's own pickle of a space loses the constraints' accumulated
        impulses, with which Chipmunk warm-starts its solver, so a copy would drift from the
        original in the last bits; :meth:`__setstate__` rebuilds the space by replaying the steps
        instead, which is bit-exact (the world is deterministic). The record costs ``16 n`` bytes
        per step of the episode, and a copy the time to replay it."""
        state = self.__dict__.copy()
        state.update(_pointers=[], _space_handle=None, space=None, bodies=[], controls=[])
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        start, inputs, n = self._start, self._inputs, self.n
        if start is not None:
            self.reset(start)
            for k in range(0, len(inputs), 2 * n):
                self.step(inputs[k : k + n], inputs[k + n : k + 2 * n])

    def _release(self) -> None:
        """Drop the space, the raw handles first (see the module docstring)."""
        self._pointers = []
        self._space_handle = None
        self.bodies, self.controls = [], []
        self.space = None
        self._start, self._inputs = None, array("d")
