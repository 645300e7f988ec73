"""The followers' observation: what a policy sees, built from measured poses.

Every follower gets the same ``float32`` vector of :data:`OBS_SIZE` entries,
expressed in its own body frame with the origin at its own output point ``p``
(x forward, y to the left). Slot ``k`` (``k = 1, 2``) describes the ``k``-th
parent; a follower with one parent has its second slot zeroed and masked.

===== ============== ======= =================================================================
index name           unit    meaning
===== ============== ======= =================================================================
0     mask_1         —       1: parent 1 exists (always 1)
1-2   ref_1 x, y     m       parent 1's reference point (leader: centre; follower: output
                             point) relative to ``p``, in the follower's frame
3-4   heading_1      —       cos, sin of parent 1's heading minus the follower's
5-6   goal_1 x, y    m       desired offset ``p_des − r_des`` of the follower from parent 1,
                             in the leader's frame (a constant of the formation)
7-13  slot 2         as 0-6  the same for parent 2, all zero when there is none
14    last v         m/s     the forward speed the follower commanded at the previous step
15    last ω         rad/s   the turn rate it commanded at the previous step
16-17 slot estimate  m       ``shape="leader"`` only (:data:`LEADER_FRAME`): the relayed estimate
                             of the follower's slot ``g_k − p``, in its frame
18-19 leader heading —       ``shape="leader"`` only: cos, sin of the estimated leader heading
                             minus the follower's
s+    neighbours     m       with ``neighbours=K`` (K ≥ 0, default 0): K slots of
                             :data:`NEIGHBOUR_SIZE` entries from ``s = neighbour_start(shape)``
                             (16, or 20 with the leader frame), nearest first
===== ============== ======= =================================================================

Where each block sits is :func:`observation_layout` (``ObservationLayout``: ``leader_frame``,
``neighbour_start``, ``size``); :func:`layout_of_size` finds it from a length
(``16 + 3 K`` and ``20 + 3 K`` never coincide).

The relayed leader frame (``shape="leader"``, :func:`leader_estimates`,
:func:`leader_frame_block`): every robot keeps an estimate of the leader's pose in its own
frame; the leader knows its own, and follower ``k`` composes its measurement of its first
parent (the same noisy, delayed one as entries 1–4) with the estimate that parent sent
``relay_latency`` control steps ago. The block is the slot that estimate puts the follower at,
``ĝ_k − p = x_k + R(φ_k) p_k,des``, and ``(cos φ_k, sin φ_k)``. No privileged state: what a
real robot must send its children each period is its estimate ``(x, y, φ)``, three floats.

The neighbour block (absent at ``K = 0``, the layout of ``leader_follower_v0``): slot ``i``
(``i = 0 … K − 1``) starts at ``OBS_SIZE + 3 i`` and holds

===== ============== ======= =================================================================
+0    mask           —       1: the slot holds a robot; 0: fewer than ``i + 1`` other robots
+1-2  ref x, y       m       that robot's reference point (leader: centre; follower: output
                             point) relative to ``p``, in the follower's frame, clipped to
                             ±bound like the parents' (all zero when the mask is 0)
===== ============== ======= =================================================================

The neighbours are the K other robots (the follower itself excluded) whose measured
reference points are nearest to ``p`` (Euclidean distance), nearest first, ties to the
lower robot index. Every robot counts, the leader and the parents included: a robot to
avoid is one to avoid whether it is a parent or not, and the slot order does not depend
on the formation's hierarchy. The block is built from the same measured poses as the
rest (noise and latency alike); it carries no velocities.

An analytic controller can compute its command from this vector alone: the
charts of ``docs/navigation-function.md`` §2–§3 need only the parents' reference
points relative to ``p`` (rotation invariance gives the rest), the parent's
relative heading for one parent, and the desired offsets.

:func:`observe` is the reference: the observation of every follower written as the
math reads, on numpy arrays with any leading batch dimensions. It takes the poses or
their :class:`formation_env.geometry.FrameGeometry` (cos/sin of every heading and the
reference points, computed once per frame and shared with the errors of
:mod:`formation_env.reward`).
:class:`formation_env.frame.FrameKernel` is its fast scalar twin on the env's hot
path, held equal to it by ``tests/test_frame.py``; :class:`formation_env.vector_env.BatchFrame`
its batched twin (the env axis last) in the vector env, held to it by ``tests/test_vector_env.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from gymnasium import spaces

from formation_env.formation import FormationSpec, parent_table
from formation_env.geometry import FrameGeometry, batched, frame_of
from formation_env.robot import RobotParams
from formation_env.validation import integer

SLOT_SIZE = 7
#: parent slots of the observation (and rows of the infos' ``parent_velocities``): at most two parents
MAX_PARENTS = 2
OBS_SIZE = MAX_PARENTS * SLOT_SIZE + 2
#: index of each field's first entry
MASK, REF, HEADING, GOAL = 0, 1, 3, 5
LAST_ACTION = MAX_PARENTS * SLOT_SIZE
#: entries per neighbour slot: mask, x, y
NEIGHBOUR_SIZE = 3

#: the env's ``shape`` modes: ``"parent"`` (each follower's goal attached to its parents' actual
#: poses, the paper's; ``leader_follower_v0``) and ``"leader"`` (its slot in the leader's frame,
#: ``g_k = c0 + R(θ0) p_k``; ``leader_follower_v1``)
SHAPE_MODES = ("parent", "leader")
#: index of the relayed leader frame's first entry (``shape="leader"``): right after the last action
LEADER_FRAME = OBS_SIZE
#: entries of the relayed leader frame: the estimated slot ``g_k − p`` (x, y) and cos, sin of the
#: estimated leader heading minus the follower's
LEADER_FRAME_SIZE = 4
#: offsets inside the block: the slot estimate ``(x, y)`` (m), the relative heading ``(cos, sin)``
SLOT_ESTIMATE, LEADER_HEADING = 0, 2


def check_shape(shape: object) -> str:
    """``shape`` if it is one of :data:`SHAPE_MODES`, else ``ValueError`` saying what is allowed."""
    if not isinstance(shape, str) or shape not in SHAPE_MODES:
        raise ValueError(f"shape must be one of {list(SHAPE_MODES)}, got {shape!r}")
    return shape


def leader_frame_size(shape: str = "parent") -> int:
    """Entries of the relayed leader frame in the ``shape`` mode: 4 (``"leader"``) or 0."""
    return LEADER_FRAME_SIZE if check_shape(shape) == "leader" else 0


def neighbour_start(shape: str = "parent") -> int:
    """Index of the first neighbour slot's first entry: after the last action, and after the
    relayed leader frame when ``shape="leader"``."""
    return OBS_SIZE + leader_frame_size(shape)


def observation_size(neighbours: int = 0, shape: str = "parent") -> int:
    """The length of the observation with ``neighbours`` neighbour slots in the ``shape`` mode."""
    return neighbour_start(shape) + NEIGHBOUR_SIZE * neighbours


@dataclass(frozen=True)
class ObservationLayout:
    """Where each block of an observation sits (indices into the vector)."""

    shape: str  #: the env's shape mode
    neighbours: int  #: K, the neighbour slots
    leader_frame: int | None  #: first index of the relayed leader frame, ``None`` in ``"parent"``
    neighbour_start: int  #: first index of neighbour slot 0 (slot ``i`` at ``+ NEIGHBOUR_SIZE i``)
    size: int  #: the observation's length


def observation_layout(neighbours: int = 0, shape: str = "parent") -> ObservationLayout:
    """The :class:`ObservationLayout` of an env with ``neighbours`` slots in the ``shape`` mode."""
    neighbours = integer("neighbours", neighbours, minimum=0)
    start = neighbour_start(shape)
    return ObservationLayout(
        shape, neighbours, LEADER_FRAME if shape == "leader" else None, start, start + NEIGHBOUR_SIZE * neighbours
    )


def layout_of_size(size: int) -> ObservationLayout:
    """The layout of an observation of ``size`` entries: ``16 + 3 K`` is ``"parent"``, ``20 + 3 K``
    ``"leader"`` (the two never coincide: they differ modulo 3). ``ValueError`` for another length."""
    for shape in SHAPE_MODES:
        rest = size - neighbour_start(shape)
        if rest >= 0 and rest % NEIGHBOUR_SIZE == 0:
            return observation_layout(rest // NEIGHBOUR_SIZE, shape)
    raise ValueError(
        f"an observation has {OBS_SIZE} entries (plus {LEADER_FRAME_SIZE} for the leader frame) plus "
        f"{NEIGHBOUR_SIZE} per neighbour slot, got {size}"
    )


def _valid_length(size: int) -> bool:
    """``16 + 3 K`` (``"parent"``) or ``20 + 3 K`` (``"leader"``): remainder 0 or 1 modulo 3."""
    rest = (size - OBS_SIZE) % NEIGHBOUR_SIZE
    if rest == 0:
        return size >= OBS_SIZE
    return rest == LEADER_FRAME_SIZE % NEIGHBOUR_SIZE and size >= LEADER_FRAME + LEADER_FRAME_SIZE


def check_observation(agent: str, obs: Any, shape: str | None = None) -> list[float]:
    """The entries of follower ``agent``'s observation ``obs`` as floats, for policies that read
    it: ``ValueError`` naming the agent unless it is a numeric vector of
    ``observation_size(K, shape)`` finite entries for some ``K ≥ 0`` and shape mode
    (:data:`OBS_SIZE`, plus :data:`LEADER_FRAME_SIZE` in ``"leader"``, plus :data:`NEIGHBOUR_SIZE`
    per neighbour slot) — of the mode ``shape`` when given; a policy must not turn a NaN
    observation into a NaN or a silent zero command."""
    if type(obs) is np.ndarray and obs.ndim == 1 and _valid_length(obs.size) and obs.dtype.kind == "f":
        values = obs.tolist()
        total = sum(values)  # NaN or ±inf in, non-finite out (float32s cannot overflow a float64 sum)
        if total - total == 0.0:
            if shape is not None:
                _check_mode(agent, len(values), shape)
            return values
    arr = np.asarray(obs)
    if arr.ndim != 1 or not _valid_length(arr.size) or arr.dtype.kind not in "fiu":
        raise ValueError(
            f"observation of {agent} must be {OBS_SIZE} numbers (plus {LEADER_FRAME_SIZE} for the leader frame) "
            f"plus {NEIGHBOUR_SIZE} per neighbour slot, "
            f"got shape {arr.shape} and dtype {arr.dtype}"
        )
    values = arr.tolist()
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"observation of {agent} is not finite: {arr!r}")
    if shape is not None:
        _check_mode(agent, len(values), shape)
    return values


def _check_mode(agent: str, size: int, shape: str) -> None:
    """``ValueError`` naming ``agent`` unless a valid length ``size`` is a layout of the mode ``shape``."""
    found = "leader" if (size - OBS_SIZE) % NEIGHBOUR_SIZE else "parent"
    if found != shape:
        start = neighbour_start(shape)
        raise ValueError(
            f"observation of {agent} has {size} entries, the layout of shape={found!r}; a policy for "
            f"shape={shape!r} reads {start} + {NEIGHBOUR_SIZE} K entries"
        )


def reference_points(
    x: Sequence[float], y: Sequence[float], c: Sequence[float], s: Sequence[float], d: float
) -> tuple[list[float], list[float]]:
    """Reference points of every robot: the leader's centre, the followers' output points (m)."""
    rx = [x[0]] + [x[i] + d * c[i] for i in range(1, len(x))]
    ry = [y[0]] + [y[i] + d * s[i] for i in range(1, len(y))]
    return rx, ry


def observe(
    formation: FormationSpec,
    poses: np.ndarray | FrameGeometry,
    last_action: np.ndarray,
    d: float,
    bound: float,
    neighbours: int = 0,
    shape: str = "parent",
    estimates: np.ndarray | None = None,
) -> np.ndarray:
    """The observation of every follower (reference; the table of the module docstring).

    ``poses[..., n, 3]`` are the robots' measured poses ``(X, Y, θ)`` (m, rad; noisy or
    delayed ones if the env measures so), leader first, or their
    :class:`~formation_env.geometry.FrameGeometry` (``geometry.frame_geometry(poses, d)``,
    shared with other functions of the frame); ``last_action[..., n, 2]`` the
    commands ``(v, ω)`` (m/s, rad/s) of the step just taken, leader first; ``d`` the
    output-point distance (m); ``bound`` (m) clips the relative positions;
    ``neighbours`` (K ≥ 0) appends the neighbour block (:func:`neighbour_block`). With
    ``shape="leader"`` the relayed leader frame (:func:`leader_frame_block`) sits between the
    last action and the neighbours, built from ``estimates[..., n, 4]``, every robot's estimate
    of the leader's pose in its own frame (:func:`leader_estimates`; default: relayed with no
    latency from these poses). Returns ``[..., n − 1, observation_size(K, shape)]`` float64, row
    ``k − 1`` for ``follower_k``.
    """
    neighbours = integer("neighbours", neighbours, minimum=0)
    layout = observation_layout(neighbours, shape)
    n = formation.n_robots
    g = frame_of("poses", poses, n, d)
    last_action = batched("last_action", last_action, n, 2)
    table = parent_table(formation)
    j = table.parents  # each slot's parent j, [n − 1, MAX_PARENTS]
    k = _slot_followers(n)  # each slot's follower k, the same shape
    c_k, s_k, x_k, y_k = g.rows[..., k]  # follower k: cos θ_k, sin θ_k, p_k
    c_j, s_j, x_j, y_j = g.rows[..., j]  # parent j: cos θ_j, sin θ_j, r_j
    dx, dy = x_j - x_k, y_j - y_k  # r_j − p_k (world, §1)
    lead = np.broadcast_shapes(g.poses.shape[:-2], last_action.shape[:-2])
    obs = np.empty(lead + (n - 1, layout.size))
    slots = obs[..., : MAX_PARENTS * SLOT_SIZE].reshape(lead + (n - 1, MAX_PARENTS, SLOT_SIZE))  # a view
    slots[...] = _slot_template(formation)  # the masks and goals, o = p_des − r_j,des (§1 desired shape)
    ref_x, ref_y = c_k * dx + s_k * dy, c_k * dy - s_k * dx  # R(θ_k)ᵀ (r_j − p_k), follower frame
    np.minimum(np.maximum(ref_x, -bound, out=ref_x), bound, out=slots[..., REF])  # clipped to ±bound
    np.minimum(np.maximum(ref_y, -bound, out=ref_y), bound, out=slots[..., REF + 1])
    slots[..., HEADING] = c_j * c_k + s_j * s_k  # cos(θ_j − θ_k)
    slots[..., HEADING + 1] = s_j * c_k - c_j * s_k  # sin(θ_j − θ_k)
    slots[..., ~table.mask, :] = 0.0  # a missing second parent: all zero
    obs[..., LAST_ACTION:OBS_SIZE] = last_action[..., 1:, :]  # then the follower's last (v, ω)
    if layout.leader_frame is not None:
        if estimates is None:
            estimates = leader_estimates(formation, g)
        block = leader_frame_block(formation, batched("estimates", estimates, n, LEADER_FRAME_SIZE), bound)
        obs[..., LEADER_FRAME : LEADER_FRAME + LEADER_FRAME_SIZE] = block
    if neighbours:
        obs[..., layout.neighbour_start :] = neighbour_block(g, neighbours, bound)
    return obs


#: the leader's estimate of its own pose in its own frame: ``(x, y, cos, sin) = (0, 0, 1, 0)``
LEADER_SELF = (0.0, 0.0, 1.0, 0.0)


def leader_estimates(
    formation: FormationSpec, seen: FrameGeometry, received: np.ndarray | None = None
) -> np.ndarray:
    """Every robot's estimate of the leader's pose in its own frame, relayed down the hierarchy:
    ``[..., n, 4]`` rows ``(x, y, cos φ, sin φ)``: the leader's centre (m) relative to the robot's
    reference point in the robot's body frame, and ``φ`` the leader's heading minus the robot's.

    The leader knows its own pose: row 0 is :data:`LEADER_SELF`. Follower ``k`` composes its
    measurement of its first parent ``j`` (``seen``: the measured poses' geometry, noisy and
    delayed as the observation's) with ``j``'s estimate ``E_j`` as ``j`` sent it::

        M = (R(θ_k)ᵀ (r_j − p_k), θ_j − θ_k),     E_k = M ∘ E_j:
        (x, y)_k = M_xy + R(M_θ) (x, y)_j,         φ_k = M_θ + φ_j.

    ``received[..., n, 4]`` holds the estimates each robot sent ``relay_latency`` steps ago (the
    env's relay history); ``None``: no relay latency, each parent's estimate of this same frame
    (computed in rank order, parents first). With true, current poses and no latency the
    estimate is exact: ``E_k = (R(θ_k)ᵀ (c0 − p_k), θ0 − θ_k)``.
    """
    n = formation.n_robots
    c, s, rx, ry = seen.rows
    out = np.empty(c.shape + (LEADER_FRAME_SIZE,))
    out[..., 0, :] = LEADER_SELF
    source = out if received is None else batched("received", received, n, LEADER_FRAME_SIZE)
    for k in range(1, n):
        j = formation.parents(k)[0]
        ck, sk = c[..., k], s[..., k]
        dx, dy = rx[..., j] - rx[..., k], ry[..., j] - ry[..., k]  # r_j − p_k (world)
        mx, my = ck * dx + sk * dy, ck * dy - sk * dx  # R(θ_k)ᵀ (r_j − p_k)
        mc, ms = c[..., j] * ck + s[..., j] * sk, s[..., j] * ck - c[..., j] * sk  # cos, sin(θ_j − θ_k)
        ex, ey, ec, es = np.moveaxis(source[..., j, :], -1, 0)
        out[..., k, 0] = mx + (mc * ex - ms * ey)
        out[..., k, 1] = my + (ms * ex + mc * ey)
        out[..., k, 2] = mc * ec - ms * es  # cos(M_θ + φ_j)
        out[..., k, 3] = ms * ec + mc * es  # sin(M_θ + φ_j)
    return out


def leader_frame_block(formation: FormationSpec, estimates: np.ndarray, bound: float) -> np.ndarray:
    """The relayed leader frame of every follower, ``[..., n − 1, 4]``, from the robots'
    :func:`leader_estimates` ``[..., n, 4]``: the estimated slot ``ĝ_k − p_k = (x, y)_k +
    R(φ_k) p_k,des`` (m, follower frame, clipped to ``±bound``; ``p_k,des`` the desired output
    point in the leader's frame) and ``(cos φ_k, sin φ_k)``. Exact estimates give the true slot
    ``R(θ_k)ᵀ (c0 + R(θ0) p_k,des − p_k)``."""
    px, py = parent_table(formation).desired.T
    ex, ey, ec, es = np.moveaxis(estimates[..., 1:, :], -1, 0)
    block = np.empty(ex.shape + (LEADER_FRAME_SIZE,))
    block[..., SLOT_ESTIMATE] = np.clip(ex + (ec * px - es * py), -bound, bound)
    block[..., SLOT_ESTIMATE + 1] = np.clip(ey + (es * px + ec * py), -bound, bound)
    block[..., LEADER_HEADING] = ec
    block[..., LEADER_HEADING + 1] = es
    return block


def neighbour_block(g: FrameGeometry, neighbours: int, bound: float) -> np.ndarray:
    """The neighbour slots of every follower (the module docstring's second table):
    ``[..., n − 1, NEIGHBOUR_SIZE · K]`` from the frame geometry ``g`` of the measured poses,
    ``K = neighbours``, positions clipped to ``±bound`` (m)."""
    c, s, rx, ry = g.rows  # [..., n] each
    n = rx.shape[-1]
    dx = rx[..., None, :] - rx[..., 1:, None]  # [..., n − 1, n]: r_j − p_k (world)
    dy = ry[..., None, :] - ry[..., 1:, None]
    dist2 = dx * dx + dy * dy  # |r_j − p_k|², the ordering key
    follower = np.arange(n - 1)
    dist2[..., follower, follower + 1] = np.inf  # a follower is not its own neighbour
    found = min(neighbours, n - 1)  # n − 1 other robots at most
    order = np.argsort(dist2, axis=-1, kind="stable")[..., :found]  # nearest first, ties to the lower index
    dx, dy = np.take_along_axis(dx, order, -1), np.take_along_axis(dy, order, -1)
    ck, sk = c[..., 1:, None], s[..., 1:, None]
    block = np.zeros(rx.shape[:-1] + (n - 1, neighbours, NEIGHBOUR_SIZE))
    block[..., :found, 0] = 1.0
    block[..., :found, 1] = np.clip(ck * dx + sk * dy, -bound, bound)  # R(θ_k)ᵀ (r_j − p_k)
    block[..., :found, 2] = np.clip(ck * dy - sk * dx, -bound, bound)
    return block.reshape(block.shape[:-2] + (neighbours * NEIGHBOUR_SIZE,))


@lru_cache(maxsize=64)
def _slot_template(formation: FormationSpec) -> np.ndarray:
    """``[n − 1, MAX_PARENTS, SLOT_SIZE]``: the constant part of every parent slot, the mask and
    the desired offset ``o = p_des − r_j,des`` (leader frame, m), the rest zero (read-only, cached)."""
    table = parent_table(formation)
    template = np.zeros(table.mask.shape + (SLOT_SIZE,))
    template[..., MASK] = table.mask
    template[..., GOAL : GOAL + 2] = table.offsets
    template.flags.writeable = False
    return template


def _slot_followers(n: int) -> np.ndarray:
    """``[n − 1, MAX_PARENTS]``: the follower ``k`` of every parent slot (row ``k − 1``)."""
    return np.repeat(np.arange(1, n)[:, None], MAX_PARENTS, axis=1)


def parent_velocities(formation: FormationSpec, body_velocities: np.ndarray) -> np.ndarray:
    """The infos' ``parent_velocities``: each parent's body velocity ``(v, ω)`` (m/s, rad/s) from
    ``body_velocities[..., n, 2]`` (leader first), ``[..., n − 1, MAX_PARENTS, 2]``, zero for a
    missing second parent (rows marked by the infos' ``parent_mask``)."""
    body_velocities = batched("body_velocities", body_velocities, formation.n_robots, 2)
    table = parent_table(formation)
    return np.where(table.mask[..., None], body_velocities[..., table.parents, :], 0.0)


class ObservationModel:
    """The observation space and, per follower, the fixed part of its observation.

    :class:`formation_env.frame.FrameKernel` fills in the rest every step.

    ``position_bound`` (m) bounds the relative positions and offsets in the
    space; positions past it (only possible with pose noise at the arena's
    edge) are clipped to it. ``neighbours`` (K ≥ 0) is the number of neighbour slots,
    ``shape`` the env's shape mode (:data:`SHAPE_MODES`; ``"leader"`` adds the relayed leader frame).
    """

    def __init__(
        self,
        formation: FormationSpec,
        robot: RobotParams,
        position_bound: float,
        neighbours: int = 0,
        shape: str = "parent",
    ) -> None:
        self.formation = formation
        self.neighbours = integer("neighbours", neighbours, minimum=0)
        self.shape = check_shape(shape)
        self.layout = observation_layout(self.neighbours, self.shape)
        self.size = self.layout.size
        self.d = robot.d
        self.n = formation.n_robots
        self.bound = float(position_bound)
        # per follower: (k, flat template with masks and goals filled in, (slot start, parent))
        self.plan: list[tuple[int, list[float], tuple[tuple[int, int], ...]]] = []
        for k in range(1, self.n):
            parents = formation.parents(k)
            template = [0.0] * self.size
            for slot, (ox, oy) in enumerate(formation.desired_offsets(k)):
                base = slot * SLOT_SIZE
                template[base + MASK] = 1.0
                template[base + GOAL] = ox
                template[base + GOAL + 1] = oy
                if max(abs(ox), abs(oy)) > self.bound:
                    raise ValueError(
                        f"follower_{k}'s desired offset ({ox:.3f}, {oy:.3f}) m exceeds the "
                        f"observation bound {self.bound:.3f} m: the formation does not fit the arena"
                    )
            slots = tuple((slot * SLOT_SIZE, j) for slot, j in enumerate(parents))
            self.plan.append((k, template, slots))
        low = np.full(self.size, -1.0, dtype=np.float32)
        high = np.full(self.size, 1.0, dtype=np.float32)
        for base in (0, SLOT_SIZE):
            low[base + MASK] = 0.0
            for idx in (REF, REF + 1, GOAL, GOAL + 1):
                low[base + idx], high[base + idx] = -self.bound, self.bound
        low[LAST_ACTION], high[LAST_ACTION] = -robot.v_max, robot.v_max
        low[LAST_ACTION + 1], high[LAST_ACTION + 1] = -robot.omega_max, robot.omega_max
        if self.layout.leader_frame is not None:  # slot estimate in ±bound, cos and sin in [-1, 1]
            base = self.layout.leader_frame + SLOT_ESTIMATE
            low[base : base + 2], high[base : base + 2] = -self.bound, self.bound
        # neighbours: mask in [0, 1], positions in ±bound
        for base in range(self.layout.neighbour_start, self.size, NEIGHBOUR_SIZE):
            low[base] = 0.0
            low[base + 1 : base + 3], high[base + 1 : base + 3] = -self.bound, self.bound
        self.space = spaces.Box(low=low, high=high, dtype=np.float32)

