"""Rigid-body world in pymunk: differential-drive robots with top-down friction.

The model. Each robot is a dynamic disc (radius ``h``, mass ``m``) dragged over
the floor by a kinematic *control body* through two velocity-only constraints,
the top-down friction pattern of pymunk's ``tank.py`` example: a pivot joint
makes the axle centre's velocity follow the control body's (which points along
the heading), a gear joint makes the turn rate follow the control body's, and
each holds with at most the wheels' grip (``traction_force``,
``traction_torque``). A robot therefore drives as a unicycle until something
pushes it harder than its wheels grip, and then slips. Robots collide with each
other and with the optional arena walls as inelastic pymunk circles; the drives
are the only source of motion. Every control step runs ``substeps`` physics
steps of ``τ = dt / substeps``; in free motion each substep is an exact unicycle
arc (the velocity aim, see :meth:`PymunkWorld.step`).

Limits (``tests/test_stress_physics.py`` measures them):

* speed: a body moves at most about ``√2 · wheel_speed_max`` (shoved sideways at
  full speed while driving at full speed, before its grip stops the slip);
* overlap: contacts are found after each substep's position update, so robots
  closing at speed ``u`` first overlap by up to ``u τ``, then lose 40 % of the
  overlap per substep down to ``COLLISION_SLOP``: head-on at 0.5 m/s each, up to
  1 cm with 10 ms substeps (the default), 5 cm with one 50 ms substep; a contact
  the drives keep pushing rests within about ``F τ² / m`` of touching (1 mm at 10 ms);
* tunnelling: robots closing by more than ``2 h`` in one substep can pass
  through each other (at 1 m/s, substeps longer than 95 ms); the env refuses
  such settings;
* overlapping starts are pushed apart by the same correction (positions jump,
  velocities stay the drives'): twelve robots started at one point are apart
  within 0.3 s; robots started at exactly one point separate along +x and stay
  in a line, jammed if the line does not fit between the walls.

The hot path calls the Chipmunk functions that pymunk's ``Body`` properties and
``Space.step`` wrap, through pymunk's own CFFI handles (no ``Vec2d`` objects,
property dispatch or post-step bookkeeping, of which this world registers none);
``tests/test_physics.py`` holds the result bit-identical to stepping through
pymunk's public attributes and ``Space.step``.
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

#: overlap Chipmunk leaves uncorrected (m); its default of 0.1 assumes pixels
COLLISION_SLOP = 2e-4  # m
#: share of a contact's overlap corrected per substep (Chipmunk's default, 10 % per 1/60 s, lets
#: robots closing at 1 m/s sink in by half a centimetre)
CONTACT_CORRECTION = 0.4
#: constraint-solver passes per substep (Chipmunk's default)
SOLVER_ITERATIONS = 10
#: least radius of the arena walls (m): far more than a robot moves in one substep, since a
#: contact pushes a robot away from a wall's centre line, not from its inner face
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
        # a new space at every reset: Chipmunk caches contact impulses, so a reused one would not replay
        space = pymunk.Space()  # no gravity: the floor is the plane of the space, friction is the joints'
        space.collision_slop = COLLISION_SLOP
        # share of overlap left after one second, so that (1 − CONTACT_CORRECTION) is left after a substep
        space.collision_bias = (1.0 - CONTACT_CORRECTION) ** (1.0 / self.h)
        space.iterations = SOLVER_ITERATIONS
        moment = pymunk.moment_for_circle(robot.mass, 0.0, robot.body_radius)  # a uniform disc
        for x, y, theta in poses:
            body = pymunk.Body(robot.mass, moment)
            body.position = (float(x), float(y))
            body.angle = float(theta)
            shape = pymunk.Circle(body, robot.body_radius)
            shape.friction = 0.3  # between robots (and walls): bodies grazing each other drag a little
            shape.elasticity = 0.0  # inelastic: a bump does not bounce a robot away
            # the drive: infinite mass, moved only by the velocity we set; the joints drag the body after it
            control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            control.position = body.position  # the start only: the joints act on velocities, drift is harmless
            pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))  # both anchors at the axle centre
            pivot.max_bias = 0.0  # velocity only: never pull the body back to the control body's position
            pivot.max_force = robot.traction_force  # the wheels' grip: a harder push makes the robot slip
            gear = pymunk.GearJoint(control, body, 0.0, 1.0)  # phase 0, ratio 1: same turn rate
            gear.max_bias = 0.0  # velocity only: no correction of the heading error
            gear.max_force = robot.traction_torque  # the grip against turning (N·m)
            space.add(body, shape, control, pivot, gear)
            self.bodies.append(body)
            self.controls.append(control)
        if self.walls and self.arena is not None:
            # thick walls outside the arena, inner faces on its boundary; a robot would have to cross
            # the radius r in one substep to get through, so r grows with the substep
            r = max(WALL_RADIUS, 2.0 * robot.wheel_speed_max * self.h)
            c = self.arena + r  # the walls' core lines
            corners = [(-c, -c), (c, -c), (c, c), (-c, c)]
            for k in range(4):
                wall = pymunk.Segment(space.static_body, corners[k], corners[(k + 1) % 4], r)
                wall.friction = 0.3  # as between robots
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
        # The velocity aim. Chipmunk integrates positions before it solves velocities, so a velocity
        # set now moves the body during the next substep, when its heading has already turned by ω τ:
        # aim the control velocity along the heading mid-way through that substep, θ + ω τ + ω τ / 2,
        # with the length of the arc's chord, v sinc(ω τ / 2) (geometry.unicycle_arc); free motion is
        # then an exact unicycle arc per substep, one substep late. The half turn and the chord speed
        # stay the same for the whole control step; the first substep aims from the angles read last.
        plan = []
        for (body, control), vi, w, theta, spin in zip(self._pointers, v, omega, self.theta, self._spin):
            half = w * half_h
            chord = vi * (sin(half) / half if half > 1e-9 or half < -1e-9 else 1.0)  # sinc(x) = 1 − x²/6 …
            mid = theta + spin * h + half
            set_velocity(control, (chord * cos(mid), chord * sin(mid)))
            set_spin(control, w)  # the gear joint makes the body follow this turn rate
            plan.append((body, control, half, chord))
        space_step(space, h)
        for _ in range(self.substeps - 1):
            for body, control, half, chord in plan:  # a kinematic body keeps its turn rate: re-aim only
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
        """Drop the space: the raw handles first, then pymunk's objects, so that Chipmunk frees the
        space while pymunk's ``Space`` still holds its bodies and shapes (as pymunk does on its own);
        bodies left to the cyclic garbage collector could be collected while Chipmunk frees the space."""
        self._pointers = []
        self._space_handle = None
        self.bodies, self.controls = [], []
        self.space = None
        self._start, self._inputs = None, array("d")
