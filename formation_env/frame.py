"""One pass per step from poses to what a PettingZoo step returns.

:class:`FrameKernel` turns the poses of every robot into the followers'
observations, their formation errors, rewards and infos, and the contacts
between robots. The simulated env and the real-robot env call it alike.

It is the fast scalar twin of the readable reference: :func:`formation_env.observation.observe`
(observations; with ``shape="leader"`` also ``leader_estimates`` and ``leader_frame_block``, the
relayed leader frame, whose estimates the frame returns for the env to send on),
:func:`formation_env.reward.reward`, ``local_error``,
``global_error``, ``chart_error``, ``nearest_distances``, ``in_contact`` and
``outside`` of :mod:`formation_env.reward` (errors, rewards, flags) and
:func:`formation_env.observation.parent_velocities` (infos). The reference is
the definition; the kernel is the env's hot path, so it walks the followers once
on Python floats and writes the same geometry out inline. ``tests/test_frame.py``
holds the two equal over random formations, states and rollouts in both worlds
(flags exactly, floats within 1e-12). Units: metres, seconds, radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from formation_env.formation import FormationSpec
from formation_env.observation import (
    HEADING,
    LAST_ACTION,
    LEADER_FRAME,
    LEADER_SELF,
    NEIGHBOUR_SIZE,
    REF,
    ObservationModel,
    reference_points,
)
from formation_env.reward import RewardWeights
from formation_env.robot import RobotParams

#: ``parent_mask`` of the infos: which rows of ``parent_velocities`` are parents (the same shape
#: for every follower, so that stacking consumers such as TorchRL can stack them)
ONE_PARENT = (True, False)
TWO_PARENTS = (True, True)

#: robots from which the kernel finds neighbours with numpy rather than a sort on Python floats
#: (the crossover measured on the search alone: 8.6 µs Python vs 35 µs numpy at 3 robots,
#: 34 vs 28 µs at 9, 471 vs 87 µs at 51)
NUMPY_NEIGHBOURS_FROM = 8

#: reference points and heading cosines/sines of every robot: ``(rx, ry, c, s)``
Refs = tuple[list[float], list[float], list[float], list[float]]
#: every robot's estimate of the leader's pose in its own frame, ``(x, y, cos φ, sin φ)`` per robot,
#: leader first (:func:`formation_env.observation.leader_estimates`)
Estimates = list[tuple[float, float, float, float]]


class Frame(NamedTuple):
    """What one set of poses yields (lists indexed by follower ``k − 1`` unless noted)."""

    observations: dict[str, np.ndarray]
    rewards: dict[str, float]
    infos: dict[str, dict[str, Any]]
    contact: bool  #: two robots touch (centre distance below ``2h``)
    outside: bool  #: a robot's centre is outside the arena
    local_errors: list[float]  #: m
    desired: list[tuple[float, float]]  #: leader-anchored desired output points, world frame (m)
    refs: Refs  #: every robot's reference point and heading cosine/sine (true poses)
    #: ``shape="leader"``: every robot's relayed estimate of the leader's pose (what it sends its
    #: children); ``None`` in ``"parent"``
    estimates: Estimates | None = None


def true_refs(x: Sequence[float], y: Sequence[float], theta: Sequence[float], d: float) -> Refs:
    """``(rx, ry, c, s)`` of robots at poses ``(x, y, θ)``: leader centre, followers' output points."""
    cos, sin = math.cos, math.sin
    c = [cos(t) for t in theta]
    s = [sin(t) for t in theta]
    rx, ry = reference_points(x, y, c, s, d)
    return rx, ry, c, s


class FrameKernel:
    """Observations, errors, rewards and infos of every follower from the robots' poses."""

    def __init__(
        self,
        formation: FormationSpec,
        robot: RobotParams,
        weights: RewardWeights,
        dt: float,
        observation: ObservationModel,
        arena: float | None = None,
    ) -> None:
        self.n = formation.n_robots
        self.arena = math.inf if arena is None else float(arena)
        self.d = robot.d
        self.two_h = 2.0 * robot.body_radius
        self.agents = list(formation.agents)
        self._pairs = [(i, j) for i in range(self.n) for j in range(i + 1, self.n)]
        # reward.reward with dt / σ² etc. folded into constants
        self._k_error = dt / (weights.error_scale * weights.error_scale)
        self._k_v = dt * weights.effort_weight / (robot.v_max * robot.v_max)
        self._k_w = dt * weights.effort_weight / (robot.omega_max * robot.omega_max)
        self._penalty = weights.collision_penalty
        self._bound = observation.bound
        self._neighbours = observation.neighbours
        self._neighbour_start = observation.layout.neighbour_start
        self._leader_shape = observation.shape == "leader"
        self._found = min(self._neighbours, self.n - 1)  # neighbour slots that can hold a robot
        self._self_pairs = (np.arange(self.n - 1), np.arange(1, self.n))  # (follower row, its own column)
        self._plan = []
        for (k, template, slots), agent in zip(observation.plan, self.agents):
            self._plan.append(
                (
                    k,
                    agent,
                    template,
                    slots,
                    formation.parents(k),
                    formation.desired_offsets(k),
                    formation.followers[k - 1].desired,
                    formation.chart_goal(k),
                )
            )

    def __call__(
        self,
        x: Sequence[float],
        y: Sequence[float],
        theta: Sequence[float],
        v_cmd: Sequence[float],
        w_cmd: Sequence[float],
        saturated: Sequence[bool],
        v_body: Sequence[float],
        w_body: Sequence[float],
        u0: tuple[float, float],
        t: float,
        observed: Refs | None = None,
        received: Estimates | None = None,
    ) -> Frame:
        """The frame of robots at true poses ``(x, y, θ)`` (leader first).

        ``v_cmd, w_cmd`` are the commands of the step just taken, leader first
        (the followers' enter the reward and the observation's last-action entries),
        ``saturated`` the drive model's flags for every robot, ``v_body, w_body``
        every robot's actual body velocity over that step, ``u0`` the leader's
        input and ``t`` the time (s). Observations are built from
        ``observed`` reference points (noisy or delayed measurements) when
        given, else from the true ones; errors and rewards always use the truth.
        With ``shape="leader"``, ``received`` are the estimates each robot sent
        ``relay_latency`` steps ago (``None``: no relay latency), and the frame's
        ``estimates`` this step's (:func:`formation_env.observation.leader_estimates`).
        """
        hypot, atan2, remainder, cos, sin = math.hypot, math.atan2, math.remainder, math.cos, math.sin
        pi, two_pi, d = math.pi, 2.0 * math.pi, self.d
        c = [cos(t) for t in theta]
        s = [sin(t) for t in theta]
        rx = [xi + d * ci for xi, ci in zip(x, c)]  # reference points (observation.reference_points)
        ry = [yi + d * si for yi, si in zip(y, s)]
        rx[0], ry[0] = x[0], y[0]  # the leader is referenced by its centre
        refs = (rx, ry, c, s)
        orx, ory, oc, os_ = refs if observed is None else observed
        nearest = [math.inf] * self.n  # reward.nearest_distances
        for i, j in self._pairs:
            dist = hypot(x[j] - x[i], y[j] - y[i])
            if dist < nearest[i]:
                nearest[i] = dist
            if dist < nearest[j]:
                nearest[j] = dist
        contact = min(nearest) < self.two_h
        arena = self.arena
        outside = not (-arena <= min(x) and max(x) <= arena and -arena <= min(y) and max(y) <= arena)
        bound = self._bound
        k_error, k_v, k_w, penalty = self._k_error, self._k_v, self._k_w, self._penalty
        c0, s0, x0, y0 = c[0], s[0], rx[0], ry[0]
        array, float32 = np.array, np.float32
        blocks = self._neighbour_rows(orx, ory, oc, os_) if self._neighbours else None
        leader_shape = self._leader_shape
        estimates: Estimates | None = [LEADER_SELF] if leader_shape else None
        sent = estimates if received is None else received
        neighbour_start = self._neighbour_start
        observations: dict[str, np.ndarray] = {}
        rewards: dict[str, float] = {}
        infos: dict[str, dict[str, Any]] = {}
        local: list[float] = []
        desired: list[tuple[float, float]] = []
        for k, agent, template, slots, parents, offsets, (gx, gy), (l_des, psi_des) in self._plan:
            # observation.observe: R(θ_k)ᵀ (r_j − p_k), (cos, sin)(θ_j − θ_k), in the follower's frame (§1)
            ck, sk, px, py = oc[k], os_[k], orx[k], ory[k]
            row = template[:]
            for i, j in slots:
                dx, dy = orx[j] - px, ory[j] - py
                fx, fy = ck * dx + sk * dy, ck * dy - sk * dx
                if not (-bound <= fx <= bound and -bound <= fy <= bound):
                    fx, fy = min(bound, max(-bound, fx)), min(bound, max(-bound, fy))
                cj, sj = oc[j], os_[j]
                row[i + REF] = fx
                row[i + REF + 1] = fy
                row[i + HEADING] = cj * ck + sj * sk
                row[i + HEADING + 1] = sj * ck - cj * sk
            vk, wk = v_cmd[k], w_cmd[k]
            row[LAST_ACTION] = vk
            row[LAST_ACTION + 1] = wk
            if leader_shape:  # observation.leader_estimates and leader_frame_block: E_k = M ∘ E_j
                j = parents[0]
                dx, dy = orx[j] - px, ory[j] - py
                mx, my = ck * dx + sk * dy, ck * dy - sk * dx  # R(θ_k)ᵀ (r_j − p_k), unclipped
                cj, sj = oc[j], os_[j]
                mc, ms = cj * ck + sj * sk, sj * ck - cj * sk  # cos, sin(θ_j − θ_k)
                ex, ey, ec, es = sent[j]
                ex, ey = mx + (mc * ex - ms * ey), my + (ms * ex + mc * ey)
                ec, es = mc * ec - ms * es, ms * ec + mc * es
                estimates.append((ex, ey, ec, es))
                fx, fy = ex + (ec * gx - es * gy), ey + (es * gx + ec * gy)  # ĝ_k − p_k = (x, y)_k + R(φ_k) p_des
                row[LEADER_FRAME] = min(bound, max(-bound, fx))
                row[LEADER_FRAME + 1] = min(bound, max(-bound, fy))
                row[LEADER_FRAME + 2] = ec
                row[LEADER_FRAME + 3] = es
            if blocks is not None:
                row[neighbour_start:] = blocks[k - 1]
            observations[agent] = array(row, dtype=float32)

            # reward.local_goal and reward.chart_error from the true poses: charts (3) and (6)
            px, py = rx[k], ry[k]
            if len(parents) == 1:  # desired_one_parent, chart_one_parent
                j = parents[0]
                ((ox, oy),) = offsets
                cj, sj, bx, by = c[j], s[j], rx[j], ry[j]
                goal_x, goal_y = bx + cj * ox - sj * oy, by + sj * ox + cj * oy
                base_angle = theta[j]
                parent_velocities = ((v_body[j], w_body[j]), (0.0, 0.0))  # padded to two parents
                parent_mask = ONE_PARENT
            else:  # desired_two_parents, chart_two_parents
                a, b = parents
                (oax, oay), (obx, oby) = offsets
                bx, by = rx[b], ry[b]
                ux, uy = bx - rx[a], by - ry[a]  # actual base r_b − r_a
                wx, wy = oax - obx, oay - oby  # desired base
                norm = hypot(ux, uy) * hypot(wx, wy)
                cr, sr = ((ux * wx + uy * wy) / norm, (wx * uy - wy * ux) / norm) if norm else (1.0, 0.0)
                goal_x, goal_y = bx + cr * obx - sr * oby, by + sr * obx + cr * oby
                base_angle = atan2(uy, ux)
                parent_velocities = ((v_body[a], w_body[a]), (v_body[b], w_body[b]))
                parent_mask = TWO_PARENTS
            ex, ey = px - bx, py - by
            if leader_shape:  # reward.local_goal and chart_error of shape="leader": the slot g_k
                goal_x, goal_y = x0 + c0 * gx - s0 * gy, y0 + s0 * gx + c0 * gy
                error = hypot(px - goal_x, py - goal_y)
                l_des = hypot(goal_x - bx, goal_y - by)
                psi_error = remainder(atan2(ey, ex) - atan2(goal_y - by, goal_x - bx), two_pi)
            else:
                error = hypot(px - goal_x, py - goal_y)
                psi_error = remainder(atan2(ey, ex) - base_angle - psi_des, two_pi)
                # reward.global_goal: c0 + R(θ0) p_des
                goal_x, goal_y = x0 + c0 * gx - s0 * gy, y0 + s0 * gx + c0 * gy
            local.append(error)
            desired.append((goal_x, goal_y))

            hit = nearest[k] < self.two_h
            reward = -(error * error * k_error + vk * vk * k_v + wk * wk * k_w)
            rewards[agent] = reward - penalty if hit else reward
            infos[agent] = {
                "local_error": error,
                "global_error": hypot(px - goal_x, py - goal_y),
                "chart_error": (hypot(ex, ey) - l_des, pi if psi_error == -pi else psi_error),
                "min_center_distance": nearest[k],
                "collision": hit,
                "saturated": saturated[k],
                "leader_input": u0,
                "parent_velocities": parent_velocities,
                "parent_mask": parent_mask,
                "time": t,
            }
        return Frame(observations, rewards, infos, contact, outside, local, desired, refs, estimates)

    def _neighbour_rows(
        self, rx: Sequence[float], ry: Sequence[float], c: Sequence[float], s: Sequence[float]
    ) -> list[list[float]]:
        """observation.neighbour_block from measured reference points and headings: per follower
        ``k`` (row ``k − 1``) its K slots (mask, R(θ_k)ᵀ (r_j − p_k)), nearest first, ties to the
        lower index. A sort on Python floats for small formations, one numpy pass from
        :data:`NUMPY_NEIGHBOURS_FROM` robots on (where numpy's fixed cost pays); the two are the
        same floating-point operations, so they agree bit for bit (``tests/test_neighbours.py``)."""
        if self.n >= NUMPY_NEIGHBOURS_FROM:
            return self._neighbour_rows_numpy(rx, ry, c, s)
        return self._neighbour_rows_python(rx, ry, c, s)

    def _neighbour_rows_python(
        self, rx: Sequence[float], ry: Sequence[float], c: Sequence[float], s: Sequence[float]
    ) -> list[list[float]]:
        """The search on Python floats: a stable sort of the other robots by squared distance."""
        n, found, bound = self.n, self._found, self._bound
        pad = [0.0] * (NEIGHBOUR_SIZE * (self._neighbours - found))
        rows = []
        for k in range(1, n):
            px, py, ck, sk = rx[k], ry[k], c[k], s[k]
            dxs = [xj - px for xj in rx]
            dys = [yj - py for yj in ry]
            dist2 = [dx * dx + dy * dy for dx, dy in zip(dxs, dys)]
            dist2[k] = math.inf  # not its own neighbour
            row: list[float] = []
            for j in sorted(range(n), key=dist2.__getitem__)[:found]:  # sorted is stable
                dx, dy = dxs[j], dys[j]
                fx, fy = ck * dx + sk * dy, ck * dy - sk * dx
                row += (1.0, min(bound, max(-bound, fx)), min(bound, max(-bound, fy)))
            rows.append(row + pad)
        return rows

    def _neighbour_rows_numpy(
        self, rx: Sequence[float], ry: Sequence[float], c: Sequence[float], s: Sequence[float]
    ) -> list[list[float]]:
        """The search in one numpy pass over the ``(n − 1) × n`` separations and a stable argsort
        per row: no Python loop over pairs."""
        X, Y = np.array(rx), np.array(ry)
        dx = X[None, :] - X[1:, None]  # r_j − p_k, world frame
        dy = Y[None, :] - Y[1:, None]
        dist2 = dx * dx + dy * dy
        dist2[self._self_pairs] = np.inf  # not its own neighbour
        found = self._found
        order = np.argsort(dist2, axis=1, kind="stable")[:, :found]  # ties to the lower index
        dx, dy = np.take_along_axis(dx, order, 1), np.take_along_axis(dy, order, 1)
        ck, sk = np.array(c[1:])[:, None], np.array(s[1:])[:, None]
        bound = self._bound
        block = np.zeros((self.n - 1, self._neighbours, NEIGHBOUR_SIZE))
        block[:, :found, 0] = 1.0
        block[:, :found, 1] = np.minimum(np.maximum(ck * dx + sk * dy, -bound), bound)
        block[:, :found, 2] = np.minimum(np.maximum(ck * dy - sk * dx, -bound), bound)
        return block.reshape(self.n - 1, -1).tolist()
