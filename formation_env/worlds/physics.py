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

Chipmunk integrates positions *before* it solves velocities: a velocity set now
moves the body during the next substep, when its heading has already turned
by ``ω·dt``. The control velocity is therefore aimed along the heading the
body will have mid-way through the substep in which it is used, with the arc's
chord length: in free motion every substep is then an exact unicycle arc, one
substep late.

Contacts are found after each substep's position update, so two robots closing
at speed ``u`` may overlap by up to ``u · dt / substeps`` before the contact
pushes them apart (40 % of an overlap is corrected per substep). With the
default 10 ms substeps and two robots meeting head-on at 0.5 m/s each, the
overlap stays near 1 mm; with one 50 ms substep it can reach a centimetre.

A new ``pymunk.Space`` is built at every reset (Chipmunk caches
contact impulses, so reusing one would break replay).
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence

import pymunk
import pymunk.batch

from formation_env.robot import RobotParams

#: Chipmunk's defaults assume pixels; in metres the allowed overlap must be tiny.
COLLISION_SLOP = 2e-4  # m
#: share of a contact's overlap corrected per substep (Chipmunk's default, 10 % per 1/60 s, lets
#: robots closing at 1 m/s sink in by half a centimetre)
CONTACT_CORRECTION = 0.4
SOLVER_ITERATIONS = 10

_FIELDS = pymunk.batch.BodyFields
#: batched reads give [angle, x, y, vx, vy, ω] per body, writes take [vx, vy, ω]
_READ = _FIELDS.ANGLE | _FIELDS.POSITION | _FIELDS.VELOCITY | _FIELDS.ANGULAR_VELOCITY
_WRITE = _FIELDS.VELOCITY | _FIELDS.ANGULAR_VELOCITY
assert pymunk.batch.get_body_layout(_READ).float_stride == 6
assert pymunk.batch.get_body_layout(_READ)[_FIELDS.ANGLE] == (0, 1)
assert pymunk.batch.get_body_layout(_WRITE).float_stride == 3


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
        self._pairs: list[tuple[pymunk.Body, pymunk.Body]] = []
        self._vals: list[float] = []
        self.space: pymunk.Space | None = None
        self.bodies: list[pymunk.Body] = []
        self.controls: list[pymunk.Body] = []

    def reset(self, poses: Sequence[tuple[float, float, float]]) -> None:
        robot = self.robot
        space = pymunk.Space()
        space.collision_slop = COLLISION_SLOP
        space.collision_bias = (1.0 - CONTACT_CORRECTION) ** (1.0 / self.h)
        space.iterations = SOLVER_ITERATIONS
        moment = pymunk.moment_for_circle(robot.mass, 0.0, robot.body_radius)
        self.bodies, self.controls = [], []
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
            a = self.arena
            corners = [(-a, -a), (a, -a), (a, a), (-a, a)]
            for k in range(4):
                wall = pymunk.Segment(space.static_body, corners[k], corners[(k + 1) % 4], 0.005)
                wall.friction = 0.3
                space.add(wall)
        self.space = space
        self._pairs = list(zip(self.bodies, self.controls))
        # records of the batched body data come in the space's own order: find ours
        ids = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(space, pymunk.batch.BodyFields.BODY_ID, ids)
        order = {body_id: k for k, body_id in enumerate(memoryview(ids.int_buf()).cast("P"))}
        self._body_records = [order[b.id] for b in self.bodies]
        self._control_records = [order[c.id] for c in self.controls]
        self._out = array.array("d", bytes(8 * 3 * len(order)))
        self._out_buffer = pymunk.batch.Buffer()
        self._out_buffer.set_float_buf(self._out)
        self._in_buffer = pymunk.batch.Buffer()
        self._read()

    def step(self, v: Sequence[float], omega: Sequence[float]) -> None:
        h = self.h
        half_h = 0.5 * h
        space = self.space
        sin, cos = math.sin, math.cos
        vals, out = self._vals, self._out
        # First substep: one batched write. Dynamic bodies get their own velocities back
        # (a no-op), control bodies the command, aimed with the angles read after the last step.
        for k in self._body_records:
            out[3 * k] = vals[6 * k + 3]
            out[3 * k + 1] = vals[6 * k + 4]
            out[3 * k + 2] = vals[6 * k + 5]
        for i, (k, j) in enumerate(zip(self._control_records, self._body_records)):
            w = omega[i]
            half = w * half_h
            # heading mid-way through the next substep's position update (see module docstring)
            mid = vals[6 * j] + vals[6 * j + 5] * h + half
            chord = v[i] * (sin(half) / half if half > 1e-9 or half < -1e-9 else 1.0)
            out[3 * k] = chord * cos(mid)
            out[3 * k + 1] = chord * sin(mid)
            out[3 * k + 2] = w
        pymunk.batch.set_space_bodies(space, _WRITE, self._out_buffer)
        space.step(h)
        # further substeps: the same aim through the bodies' attributes
        for _ in range(1, self.substeps):
            for i, (body, control) in enumerate(self._pairs):
                w = omega[i]
                half = w * half_h
                mid = body.angle + body.angular_velocity * h + half
                chord = v[i] * (sin(half) / half if half > 1e-9 or half < -1e-9 else 1.0)
                control.velocity = (chord * cos(mid), chord * sin(mid))
                control.angular_velocity = w
            space.step(h)
        self._read()

    def _read(self) -> None:
        """Read every body's state in one batched call; fill the pose lists."""
        buffer = self._in_buffer
        buffer.clear()
        pymunk.batch.get_space_bodies(self.space, _READ, buffer)
        self._vals = vals = memoryview(buffer.float_buf()).cast("d").tolist()
        x, y, theta = self.x, self.y, self.theta
        for i, k in enumerate(self._body_records):
            base = 6 * k
            theta[i] = vals[base]
            x[i] = vals[base + 1]
            y[i] = vals[base + 2]

    def speeds(self) -> list[tuple[float, float, float]]:
        """Each body's ``(vx, vy, ω)`` in the world frame (m/s, rad/s)."""
        return [(b.velocity.x, b.velocity.y, b.angular_velocity) for b in self.bodies]

    def close(self) -> None:
        self.space = None
        self.bodies, self.controls, self._pairs = [], [], []
        self._vals = []
