"""Stress tests of the pymunk world: robots shoved together, pinned, spun and started overlapping.

Every scenario checks after every control step:

* nothing is NaN or infinite (poses and ``speeds()``; in the env also observations,
  rewards, infos and the state);
* bodies move at physical speeds, ``|v| ≤ SPEED_BOUND`` and ``|ω| ≤ TURN_BOUND``
  (the comments at the constants say why);
* contacts are shallow: an overlap (``2h −`` centre distance) is at most what two
  robots closing at full speed cover in one substep (:func:`first_contact_depth`),
  and a sustained contact is within :func:`settled_depth` of touching;
* nothing tunnels: robots stay inside walled arenas, and head-on pairs keep their
  order. In crowds, with the default substeps, a control step moves two robots by
  less than twice the gap between "overlapping by ``first_contact_depth``" and
  "apart", so a robot passing through another would be seen overlapping deeper.

Worlds are driven through :class:`~formation_env.robot.DriveModel`, as the env drives them.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import RobotParams, leader_follower_v0
from formation_env.robot import DriveModel
from formation_env.worlds import PymunkWorld
from formation_env.worlds.physics import COLLISION_SLOP, CONTACT_CORRECTION

ROBOT = RobotParams()
H = ROBOT.body_radius
DT = 0.05
#: the drive's top forward speed (m/s): commands are clipped to v_max, wheels saturate at wheel_speed_max
V_TOP = min(ROBOT.v_max, ROBOT.wheel_speed_max)
#: the drive's top turn rate (rad/s): both wheels at full speed in opposite directions, 12.5 rad/s
W_TOP = 2.0 * ROBOT.wheel_speed_max / ROBOT.wheel_base
#: Contacts are inelastic (elasticity 0) between equal masses and only the drives add momentum, so a
#: collision shares momentum out and never amplifies it. The fastest a body can move is its own
#: drive's top speed along its heading plus a shove across it by a neighbour at top speed, before
#: its pivot's traction (0.8 N on 0.13 kg) stops the slip: √2 · V_TOP ≈ 0.71 m/s.
SPEED_BOUND = 1.5 * V_TOP
#: The gear joint holds a body's turn rate at its drive's (≤ W_TOP) with up to the traction torque
#: F · L/2 = 0.032 N·m; a neighbour twists the body only through rim friction μ N h (μ = 0.3), which
#: stays below that for pushes N < F L / (2 μ h) ≈ 2.2 N, more than two robots' full traction.
TURN_BOUND = 1.5 * W_TOP
#: fastest closing (m/s) of two robots alone: both drives at top speed
PAIR = 2.0 * V_TOP
#: substeps in which any overlap, however deep, is corrected to settled_depth: 40 % per substep takes an
#: isolated pair from 2h to 1 mm in 9 substeps; twelve robots piled on one point need about 30
RECOVERY_SUBSTEPS = 50
KEEP = 1.0 - CONTACT_CORRECTION  # share of an overlap left after one substep


def first_contact_depth(tau: float, closing: float = 2.0 * SPEED_BOUND) -> float:
    """Deepest overlap (m) two robots reach when they close at ``closing`` (m/s) for one substep of
    ``tau`` s. Two robots close at ``PAIR`` at most; in a crowd a pushed robot may close faster."""
    return closing * tau + COLLISION_SLOP + 1e-4


def settled_depth(tau: float) -> float:
    """Overlap (m) of a contact the drives keep pushing, once its first overlap is corrected.

    Each solver pass ends with the joints, so a pivot's traction impulse over a substep, ``F τ``,
    is not quite cancelled by the contact; each body keeps part of ``F τ / m`` and moves into its
    neighbour by part of ``F τ² / m`` in the next substep. Measured for a pair sliding along each
    other (the worst case; robots pushing straight rest at the slop): 0.27, 1.1, 4.6 and 26 mm at
    τ = 5, 10, 20 and 50 ms. The bound is twice ``F τ² / m``: 1.4 mm at the default 10 ms.
    """
    return COLLISION_SLOP + 2.0 * ROBOT.traction_force / ROBOT.mass * tau * tau


@dataclass
class Worst:
    """Worst values seen by a :class:`Probe` (SI units)."""

    speed: float = 0.0  #: body speed from speeds() (m/s)
    turn: float = 0.0  #: body turn rate from speeds() (rad/s)
    pose_speed: float = 0.0  #: centre displacement over a control step / dt (m/s)
    pose_turn: float = 0.0  #: heading change over a control step / dt (rad/s)
    overlap: float = -math.inf  #: deepest overlap of two robots (m)
    excursion: float = -math.inf  #: how far a centre got past ``arena − h``, into a wall (m)
    overlaps: list[float] = field(default_factory=list)  #: deepest overlap after every step (m)
    motions: list[float] = field(default_factory=list)  #: fastest centre over every step (m/s)
    excursions: list[float] = field(default_factory=list)


class Probe:
    """A world driven through the drive model, checked for finite values after every control step.

    ``worst`` collects the worst values after step ``watch_from`` (earlier steps only
    need to stay finite and bounded: an overlapping start is still being pushed apart).
    """

    def __init__(self, world: PymunkWorld, poses, watch_from: int = 0) -> None:
        self.world = world
        world.reset(poses)
        self.drive = DriveModel(world.robot, world.n, world.dt)
        self.steps = 0
        self.watch_from = watch_from
        self.worst = Worst()
        self.first = Worst()  # the same over the unwatched first steps
        self._last = self.poses()

    def poses(self) -> list[tuple[float, float, float]]:
        w = self.world
        return list(zip(w.x, w.y, w.theta))

    def step(self, v, omega) -> None:
        w = self.world
        w.step(*self.drive.step(v, omega))
        self.steps += 1
        poses = self.poses()
        speeds = w.speeds()
        values = [q for pose in poses for q in pose] + [q for s in speeds for q in s]
        assert all(math.isfinite(q) for q in values), f"non-finite pose or speed after step {self.steps}"
        worst = self.worst if self.steps > self.watch_from else self.first
        worst.speed = max(worst.speed, *(math.hypot(vx, vy) for vx, vy, _ in speeds))
        worst.turn = max(worst.turn, *(abs(om) for _, _, om in speeds))
        motion = max(math.hypot(x1 - x0, y1 - y0) / w.dt for (x0, y0, _), (x1, y1, _) in zip(self._last, poses))
        worst.pose_speed = max(worst.pose_speed, motion)
        worst.motions.append(motion)
        for (_, _, t0), (_, _, t1) in zip(self._last, poses):
            worst.pose_turn = max(worst.pose_turn, abs(t1 - t0) / w.dt)
        deepest = -math.inf
        for i in range(w.n):
            for j in range(i + 1, w.n):
                deepest = max(deepest, 2 * H - math.hypot(w.x[j] - w.x[i], w.y[j] - w.y[i]))
        worst.overlap = max(worst.overlap, deepest)
        worst.overlaps.append(deepest)
        if w.walls:
            out = max(max(abs(x), abs(y)) for x, y, _ in poses) - (w.arena - H)
            worst.excursion = max(worst.excursion, out)
            worst.excursions.append(out)
        self._last = poses

    def run(self, steps: int, command) -> Probe:
        """``steps`` control steps of ``command(k) -> (v list, ω list)`` (m/s, rad/s)."""
        for k in range(steps):
            self.step(*command(k))
        return self


def constant(v, omega):
    return lambda k: (v, omega)


def world(n: int, substeps: int = 5, dt: float = DT, arena: float | None = None) -> PymunkWorld:
    return PymunkWorld(ROBOT, n, dt, substeps, arena=arena, walls=arena is not None)


def assert_physical(worst: Worst, w: PymunkWorld, closing: float = 2.0 * SPEED_BOUND) -> None:
    """Speeds and turn rates bounded, contacts no deeper than one substep (``w.h``) of ``closing`` (m/s)."""
    assert worst.speed <= SPEED_BOUND, worst.speed
    assert worst.turn <= TURN_BOUND, worst.turn
    depth = first_contact_depth(w.h, closing)
    assert worst.overlap <= depth, worst.overlap
    # a robot closes on a wall at half the speed two robots close on each other
    assert worst.excursion <= first_contact_depth(w.h, closing / 2), worst.excursion
    # what the env sees, pose differences: a control step also moves a robot by the correction of
    # its overlaps, no more than they are deep
    assert worst.pose_speed <= SPEED_BOUND + depth / w.dt, worst.pose_speed
    assert worst.pose_turn <= TURN_BOUND, worst.pose_turn


def ring(n: int, radius: float, jitter=None) -> list[tuple[float, float, float]]:
    """``n`` robots on a circle about the origin, heading at its centre (plus ``jitter`` rad)."""
    jitter = jitter or [0.0] * n
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / n
        poses.append((radius * math.cos(a), radius * math.sin(a), a + math.pi + jitter[i]))
    return poses


# --- robots shoved together at full speed -----------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    alpha=st.floats(-0.6, 0.6),  # heading of the robot coming from the left (rad)
    beta=st.floats(-math.pi / 2, math.pi / 2),  # the other's, from head-on (0) to side-on (±π/2)
    offset=st.floats(-1.5 * H, 1.5 * H),  # lateral offset of their lines (m)
    gap=st.floats(0.05, 0.4),  # free distance between them (m): the phase of the meeting in a substep
    substeps=st.sampled_from([1, 2, 5, 10]),
)
def test_robots_driven_into_each_other_at_full_speed(alpha, beta, offset, gap, substeps):
    w = world(2, substeps)
    poses = [(-H - gap / 2, offset / 2, alpha), (H + gap / 2, -offset / 2, math.pi + beta)]
    probe = Probe(w, poses).run(60, constant([V_TOP, V_TOP], [0.0, 0.0]))
    assert_physical(probe.worst, w, PAIR)


@pytest.mark.parametrize("substeps", [1, 2, 5, 10])
def test_head_on_robots_stop_and_keep_their_order(substeps):
    """Sweeping the gap over one control step's closing puts the first contact in every substep."""
    worst_first, worst_later = 0.0, 0.0
    for gap in np.linspace(0.2, 0.2 + 2 * V_TOP * DT, 41):
        w = world(2, substeps)
        probe = Probe(w, [(-H - gap / 2, 0.0, 0.0), (H + gap / 2, 0.0, math.pi)])
        met = None
        for k in range(30):
            probe.step([V_TOP, V_TOP], [0.0, 0.0])
            assert w.x[1] > w.x[0]  # no pass-through
            if met is None and probe.worst.overlaps[-1] > 0:
                met = k
        assert met is not None
        worst_first = max(worst_first, probe.worst.overlaps[met])
        worst_later = max(worst_later, max(probe.worst.overlaps[met + 1 :]))
        assert_physical(probe.worst, w, PAIR)
    # the first contact reaches nearly the whole substep's closing; a control step later KEEP per
    # substep of it is left
    assert 0.8 * PAIR * w.h < worst_first <= first_contact_depth(w.h, PAIR)
    assert worst_later <= KEEP**substeps * worst_first + settled_depth(w.h)


@settings(max_examples=40, deadline=None)
@given(gap=st.floats(0.1, 0.2), tau=st.sampled_from([0.005, 0.01, 0.02]), beta=st.floats(-0.5, 0.5))
def test_first_contact_is_corrected_within_a_few_substeps(gap, tau, beta):
    """One substep of ``tau`` s per step: the overlap of every substep, from the one the robots meet in."""
    w = PymunkWorld(ROBOT, 2, tau, 1)
    probe = Probe(w, [(-H - gap / 2, 0.0, 0.0), (H + gap / 2, 0.0, math.pi + beta)])
    probe.run(int(0.6 / tau), constant([V_TOP, V_TOP], [0.0, 0.0]))
    overlaps = probe.worst.overlaps
    met = next(k for k, d in enumerate(overlaps) if d > 0)
    first = overlaps[met]
    assert first <= first_contact_depth(tau, PAIR)
    for k, depth in enumerate(overlaps[met:]):
        # each substep leaves KEEP of the overlap, down to a sustained contact's
        assert depth <= KEEP**k * first + settled_depth(tau), (k, depth)
    if tau <= 0.01:
        assert overlaps[met + 3] <= 2.5e-3  # "below a few mm once the solver has had a few substeps"


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(3, 12),
    radius=st.floats(0.25, 0.6),
    aim=st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12),
    substeps=st.sampled_from([1, 2, 5, 10]),
)
def test_many_robots_converging_on_one_point(n, radius, aim, substeps):
    """All drive at full speed at one point (each line within h/2 of it), meet within 1.2 s and keep
    pushing for 3 s. The pile comes to rest, then robots slip out of it and drive off."""
    w = world(n, substeps)
    miss = math.asin(0.5 * H / radius)  # heading error (rad) that misses the point by h/2
    probe = Probe(w, ring(n, radius, [miss * a for a in aim[:n]])).run(84, constant([V_TOP] * n, [0.0] * n))
    assert_physical(probe.worst, w)
    assert min(probe.worst.overlaps) < 0  # they started apart ...
    assert probe.worst.overlap > 0  # ... and met
    # contacts of a pile that has been at rest for a control step are sustained ones; once it
    # breaks up, every robot slipping past another makes new first contacts
    motions = probe.worst.motions
    at_rest = [d for k, d in enumerate(probe.worst.overlaps) if k and max(motions[k - 1 : k + 1]) < 0.1 * V_TOP]
    assert max(at_rest, default=-1.0) <= settled_depth(w.h)


# --- pinned against the arena walls ----------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    heading=st.floats(-1.3, 1.3),  # from the wall's normal (rad)
    start=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
    substeps=st.sampled_from([1, 2, 5, 10]),
    side=st.integers(0, 3),
)
def test_a_robot_driving_into_a_wall_for_ten_seconds_stays_inside(heading, start, substeps, side):
    w = world(1, substeps, arena=0.5)
    probe = Probe(w, [(start[0], start[1], side * math.pi / 2 + heading)])
    probe.run(200, constant([V_TOP], [0.0]))
    assert_physical(probe.worst, w, PAIR)
    assert probe.worst.excursion > -1e-3  # it reached a wall (or a corner) ...
    assert max(probe.worst.excursions[-40:]) <= settled_depth(w.h)  # ... and rests against it


PINNING = {
    # name: poses, which robots drive (full speed ahead)
    "corner": ([(0.45 - 0.14 * i, 0.45 - 0.14 * i, math.pi / 4) for i in range(4)], [True] * 4),
    # a stopped robot squeezed between the right wall and two robots driving into it
    "squeezed": ([(0.5, 0.0, math.pi / 2), (0.3, 0.0, 0.0), (0.1, 0.0, 0.0)], [False, True, True]),
    # four robots from every side onto one driving along the bottom wall
    "pile": (
        [(0.0, -0.5, 0.0), (-0.3, -0.5, 0.0), (0.3, -0.5, math.pi), (0.0, -0.2, -math.pi / 2),
         (-0.25, -0.25, -math.pi / 4)],
        [True] * 5,
    ),
}


@pytest.mark.parametrize("substeps", [1, 5])
@pytest.mark.parametrize("case", list(PINNING))
def test_robots_pinned_against_the_walls_by_others_for_ten_seconds(case, substeps):
    poses, driving = PINNING[case]
    n = len(poses)
    w = world(n, substeps, arena=0.6)
    v = [V_TOP if d else 0.0 for d in driving]
    probe = Probe(w, poses).run(200, constant(v, [0.0] * n))
    assert_physical(probe.worst, w)
    assert probe.worst.overlap > 0 and probe.worst.excursion > 0  # they pushed into each other and the walls
    assert max(probe.worst.excursions[-40:]) <= settled_depth(w.h)
    assert max(probe.worst.overlaps[-40:]) <= settled_depth(w.h)


@pytest.mark.parametrize("dt, substeps", [(0.2, 1), (0.15, 1), (0.2, 2)])
def test_walls_hold_robots_moving_far_in_one_substep(dt, substeps):
    """A thin wall let a robot through once it moved past the wall's centre line in one substep."""
    n = 3
    w = world(n, substeps, dt=dt, arena=1.0)
    poses = [(0.0, 0.0, 0.2), (-0.3, 0.0, 0.2), (-0.6, 0.0, 0.2)]
    probe = Probe(w, poses).run(int(8.0 / dt), constant([V_TOP] * n, [0.0] * n))
    assert probe.worst.excursion <= V_TOP * w.h + COLLISION_SLOP + 1e-4
    assert max(probe.worst.excursions[-5:]) <= COLLISION_SLOP + 1e-4
    assert probe.worst.speed <= SPEED_BOUND


@pytest.mark.parametrize("depth", [0.5 * H, H, 1.5 * H])
def test_a_robot_started_in_a_wall_is_pushed_back_in(depth):
    """Depth (m) of the body in the right wall: 1.5 h puts its centre outside the arena."""
    w = world(1, 5, arena=0.5)
    probe = Probe(w, [(0.5 - H + depth, 0.1, 0.3)]).run(40, constant([0.0], [0.0]))
    assert max(probe.worst.excursions[-20:]) <= COLLISION_SLOP + 1e-4
    assert probe.worst.speed <= SPEED_BOUND


# --- started overlapping ---------------------------------------------------------------------


@pytest.mark.parametrize("substeps", [1, 5])
@pytest.mark.parametrize("n", [2, 5, 12])
@pytest.mark.parametrize("moving", [False, True])
def test_robots_started_at_one_point_are_pushed_apart_in_bounded_time(n, moving, substeps):
    """Identical centres, stopped or driving away at full speed (headings spread out)."""
    w = world(n, substeps)
    poses = [(0.3, -0.2, 2 * math.pi * i / n) for i in range(n)]
    recovery = math.ceil(RECOVERY_SUBSTEPS / substeps)
    v = [V_TOP if moving else 0.0] * n
    probe = Probe(w, poses, watch_from=recovery).run(recovery + 40, constant(v, [0.0] * n))
    assert probe.first.overlaps[-1] <= settled_depth(w.h)  # apart within RECOVERY_SUBSTEPS
    assert_physical(probe.worst, w)
    # while being pushed apart the bodies' velocities stay the drives'; positions jump, but never
    # further than the pile's size
    assert probe.first.speed <= SPEED_BOUND
    assert probe.first.pose_speed * w.dt <= n * 2 * H


@settings(max_examples=50, deadline=None)
@given(
    n=st.integers(2, 8),
    offsets=st.lists(st.tuples(st.floats(0, H), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi)),
                     min_size=8, max_size=8),
    substeps=st.sampled_from([1, 5, 10]),
    walls=st.booleans(),
    moving=st.booleans(),
)
def test_deeply_overlapping_starts_separate(n, offsets, substeps, walls, moving):
    """Centres within one body radius of a point near a wall (polar offsets ``r, φ``, heading)."""
    cx, cy = 0.2, 0.1
    poses = [(cx + r * math.cos(a), cy + r * math.sin(a), th) for r, a, th in offsets[:n]]
    w = world(n, substeps, arena=0.35 if walls else None)
    recovery = math.ceil(RECOVERY_SUBSTEPS / substeps)
    v = [V_TOP if moving else 0.0] * n
    omega = [1.0 if moving else 0.0] * n
    probe = Probe(w, poses, watch_from=recovery).run(recovery + 40, constant(v, omega))
    assert probe.first.speed <= SPEED_BOUND and probe.first.turn <= TURN_BOUND
    assert probe.first.pose_speed * w.dt <= n * 2 * H
    if not moving:
        assert probe.first.overlaps[-1] <= settled_depth(w.h)
    assert_physical(probe.worst, w)


def test_robots_started_at_exactly_one_point_in_a_too_small_box_stay_jammed_but_at_rest():
    """Coincident centres are separated along +x only; eight in a line do not fit in 0.6 m.

    A nudge of a nanometre breaks the symmetry and they separate (see the physics docstring).
    """
    n = 8
    jammed = Probe(world(n, 5, arena=0.3), [(0.0, 0.0, 0.0)] * n).run(100, constant([0.0] * n, [0.0] * n))
    assert jammed.worst.overlaps[-1] > 0.01
    assert jammed.worst.speed == 0.0 and max(jammed.world.y) == 0.0
    assert jammed.worst.excursion < H  # squeezed into the walls, never through them
    rng = np.random.default_rng(0)
    nudged = [(float(x), float(y), 0.0) for x, y in rng.uniform(-1e-9, 1e-9, (n, 2))]
    apart = Probe(world(n, 5, arena=0.3), nudged).run(100, constant([0.0] * n, [0.0] * n))
    assert apart.worst.overlaps[-1] <= settled_depth(apart.world.h)


# --- pushing and spinning --------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    aim=st.floats(-0.5, 0.5),  # pusher heading off the line of centres (rad)
    lateral=st.floats(-H, H),  # pusher's offset across that line (m)
    heading=st.floats(-math.pi, math.pi),  # the stopped robot's heading
    substeps=st.sampled_from([1, 5]),
)
def test_a_robot_pushing_a_stopped_one(aim, lateral, heading, substeps):
    w = world(2, substeps)
    probe = Probe(w, [(-0.15, lateral, aim), (0.0, 0.0, heading)])
    pushed = 0.0
    for _ in range(80):
        probe.step([V_TOP, 0.0], [0.0, 0.0])
        vx, vy, _ = w.speeds()[1]
        pushed = max(pushed, math.hypot(vx, vy))
    assert_physical(probe.worst, w, PAIR)
    assert pushed <= V_TOP + 1e-9  # pushed no faster than the pusher drives


SPIN_CASES = {
    # name: poses, commands (v, ω) per robot
    "opposite": ([(0.0, 0.0, 0.0), (2 * H, 0.0, 1.0)], [(0.0, W_TOP), (0.0, -W_TOP)]),
    "same": ([(0.0, 0.0, 0.0), (2 * H, 0.0, 1.0)], [(0.0, W_TOP), (0.0, W_TOP)]),
    "squeezed": (
        [(0.0, 0.0, 0.0), (-2 * H - 0.05, 0.01, 0.0), (2 * H + 0.05, -0.01, math.pi)],
        [(0.0, W_TOP), (V_TOP, 0.0), (V_TOP, 0.0)],
    ),
    "grazed": ([(0.0, 0.0, 0.0), (-0.3, 2 * H - 0.01, 0.0)], [(0.0, -W_TOP), (V_TOP, 0.0)]),
    "both_driving": ([(0.0, 0.0, 0.0), (0.0, 2 * H, 0.0)], [(0.3, W_TOP), (0.3, -W_TOP)]),
}


@pytest.mark.parametrize("substeps", [1, 5])
@pytest.mark.parametrize("case", list(SPIN_CASES))
def test_robots_spinning_in_contact(case, substeps):
    poses, commands = SPIN_CASES[case]
    n = len(poses)
    w = world(n, substeps)
    v, omega = [c[0] for c in commands], [c[1] for c in commands]
    probe = Probe(w, poses).run(100, constant(v, omega))
    assert_physical(probe.worst, w)
    if case == "squeezed" and substeps == 5:  # the spinner is neither spun up nor shot out
        assert max(probe.worst.overlaps[-20:]) <= settled_depth(w.h)
        assert math.hypot(w.x[0], w.y[0]) < 0.5


# --- random stress, determinism ----------------------------------------------------------------

segments = st.lists(
    st.lists(st.tuples(st.sampled_from([-V_TOP, 0.0, 0.5 * V_TOP, V_TOP]), st.floats(-W_TOP, W_TOP)),
             min_size=8, max_size=8),
    min_size=1,
    max_size=6,
)


def scripted(segment_list, n, steps_per_segment=25):
    def command(k):
        seg = segment_list[(k // steps_per_segment) % len(segment_list)]
        return [seg[i][0] for i in range(n)], [seg[i][1] for i in range(n)]

    return command


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 8),
    cells=st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi)),
                   min_size=8, max_size=8),
    plan=segments,
    substeps=st.sampled_from([1, 2, 5, 10]),
)
def test_random_crowds_in_a_walled_arena(n, cells, plan, substeps):
    """Up to eight robots anywhere in a 0.7 m box (overlaps allowed), random piecewise commands."""
    arena = 0.35
    reach = arena - H
    poses = [(reach * x, reach * y, th) for x, y, th in cells[:n]]
    w = world(n, substeps, arena=arena)
    recovery = math.ceil(RECOVERY_SUBSTEPS / substeps)
    probe = Probe(w, poses, watch_from=recovery).run(recovery + 120, scripted(plan, n))
    assert probe.first.speed <= SPEED_BOUND and probe.first.turn <= TURN_BOUND
    assert probe.first.excursion <= first_contact_depth(w.h)
    assert_physical(probe.worst, w)


def replay(seed: int):
    """Eight robots piled within 0.3 m, overlapping, and four random commands for each."""
    rng = np.random.default_rng(seed)
    n = 8
    poses = [(float(x), float(y), float(t)) for x, y, t in rng.uniform(-0.15, 0.15, (n, 3))]
    plan = [[(float(a), float(b)) for a, b in rng.uniform([-V_TOP, -W_TOP], [V_TOP, W_TOP], (n, 2))]
            for _ in range(4)]
    return poses, plan


def test_the_same_stress_scenario_twice_gives_bit_identical_poses():
    poses, plan = replay(3)
    n = len(poses)

    def trace(w):
        probe = Probe(w, poses)
        out = []
        for k in range(200):
            probe.step(*scripted(plan, n)(k))
            out.append(tuple(q.hex() for pose in probe.poses() for q in pose))
        return out

    reused = world(n, 5, arena=0.3)
    first = trace(reused)
    assert trace(world(n, 5, arena=0.3)) == first  # a fresh world
    assert trace(reused) == first  # the same world after a reset


GARBAGE_IN_CHIPMUNK = textwrap.dedent(
    """
    import gc, sys
    from formation_env import RobotParams
    from formation_env.worlds import PymunkWorld

    collections = 0

    def collect_inside_chipmunk(frame, event, arg):  # pymunk's iteration callbacks run inside Chipmunk
        global collections
        if event == "call" and frame.f_code.co_name.startswith("ext_cpSpace"):
            collections += 1
            gc.collect()

    for walls in (False, True):
        for how in ("close", "reset"):
            w = PymunkWorld(RobotParams(), 3, 0.05, 5, arena=1.0, walls=walls)
            w.reset([(0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.0, 0.3, 1.0)])
            w.step([0.5] * 3, [1.0] * 3)
            sys.setprofile(collect_inside_chipmunk)
            w.close() if how == "close" else w.reset([(0.0, 0.0, 0.0)] * 3)
            sys.setprofile(None)
    print("collections inside Chipmunk:", collections)
    """
)


def test_dropping_a_space_survives_a_garbage_collection_inside_chipmunk():
    """The world frees each space while pymunk still holds its bodies (see the physics docstring).

    In another process: dropping a space the other way aborted it from inside Chipmunk.
    """
    run = subprocess.run([sys.executable, "-c", GARBAGE_IN_CHIPMUNK], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert int(run.stdout.split(":")[-1]) > 0  # the collections did run inside Chipmunk's iterations


# --- through the env ------------------------------------------------------------------------------


def env_run(poses, actions, steps, **kwargs):
    """An env episode from ``poses`` with ``actions(k, agents)``, every step checked: its trace, the
    worst values and the world."""
    env = leader_follower_v0.parallel_env(terminate_on_collision=False, max_cycles=steps, **kwargs)
    obs, _ = env.reset(seed=0, options={"poses": poses})
    world = env.unwrapped._world
    spec = env.unwrapped.spec
    space = env.observation_space(env.possible_agents[0])
    trace, worst = [], Worst()
    last = env.unwrapped.poses()
    k = 0
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(actions(k, env.agents))
        k += 1
        assert not any(terms.values())  # no robot left the arena
        for agent in obs:
            assert np.all(np.isfinite(obs[agent])) and space.contains(obs[agent]), (k, agent, obs[agent])
            assert math.isfinite(rewards[agent])
            info = infos[agent]
            numbers = [info["local_error"], info["global_error"], *info["chart_error"], info["min_center_distance"]]
            assert all(math.isfinite(q) for q in numbers)
        assert np.all(np.isfinite(env.unwrapped.state()))
        poses_now = env.unwrapped.poses()
        for (x0, y0, t0), (x1, y1, t1) in zip(last, poses_now):
            worst.pose_speed = max(worst.pose_speed, math.hypot(x1 - x0, y1 - y0) / spec.dt)
            worst.pose_turn = max(worst.pose_turn, abs(t1 - t0) / spec.dt)
        last = poses_now
        for vx, vy, om in world.speeds():
            assert math.isfinite(vx) and math.isfinite(vy) and math.isfinite(om)
            worst.speed = max(worst.speed, math.hypot(vx, vy))
            worst.turn = max(worst.turn, abs(om))
        distance = min(info["min_center_distance"] for info in infos.values())
        worst.overlap = max(worst.overlap, 2 * H - distance)
        worst.overlaps.append(2 * H - distance)
        if spec.walls:
            out = max(max(abs(x), abs(y)) for x, y, _ in poses_now) - (spec.arena - H)
            worst.excursion = max(worst.excursion, out)
        trace.append((obs, rewards, poses_now))
    assert k == steps  # truncated, never terminated
    env.close()
    return trace, worst, world


def full_ahead(turns):
    return lambda k, agents: {a: np.array([V_TOP, turns[i]], np.float32) for i, a in enumerate(agents)}


PINNED = [(0.4, 0.0, 0.0), (0.4 - 2 * H - 1e-6, 0.0, 0.0), (0.4, 2 * H + 1e-6, -math.pi / 2)]


@settings(max_examples=15, deadline=None)
@given(turns=st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2))
def test_env_followers_pin_the_leader_against_a_wall(turns):
    """The leader drives into the wall, both followers into it, from touching starts, for 10 s."""
    _, worst, world = env_run(
        PINNED, full_ahead(turns), 200, formation="triangle", leader="straight", arena=0.6, walls=True
    )
    assert_physical(worst, world)
    assert worst.overlap > 0 and worst.excursion > 0  # the robots pushed into each other and the wall


def test_env_followers_converge_on_a_stopped_leader():
    poses = [(0.0, 0.0, 0.0)] + ring(4, 0.4)
    _, worst, world = env_run(
        poses, full_ahead([0.0] * 4), 120, formation="wedge", leader="stop", arena=1.2, walls=True
    )
    assert_physical(worst, world)
    assert max(worst.overlaps[-40:]) <= settled_depth(world.h)


def test_env_contact_replays_bit_for_bit():
    kwargs = dict(formation="triangle", leader="straight", arena=0.6, walls=True)
    a, *_ = env_run(PINNED, full_ahead([0.3, -0.4]), 120, **kwargs)
    b, *_ = env_run(PINNED, full_ahead([0.3, -0.4]), 120, **kwargs)
    for (obs_a, rew_a, poses_a), (obs_b, rew_b, poses_b) in zip(a, b):
        assert all(obs_a[k].tobytes() == obs_b[k].tobytes() for k in obs_a)
        assert rew_a == rew_b and poses_a == poses_b


def test_env_refuses_overlapping_start_poses():
    """So overlapping starts reach the physics only through ``PymunkWorld.reset`` (tested above)."""
    env = leader_follower_v0.parallel_env(formation="triangle")
    with pytest.raises(ValueError, match="overlap"):
        env.reset(options={"poses": [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)]})
