"""A safety filter around any policy: a control barrier function on the output points.

``SafetyFilter(policy, formation, robot, neighbours)`` (or ``SafetyFilter.for_env(env, policy)``,
or ``make_policy("nf+filter", env)``) answers every follower with the command of the wrapped
``policy`` (anything of the :class:`baselines.policy.Policy` shape), changed as little as possible
so that no two robots' bodies come closer than ``margin`` (m). It reads the observation only: the
neighbour block of ``leader_follower_v1`` (``neighbours=K`` ≥ 1), which holds the K nearest other
robots' reference points relative to the follower's output point, in its body frame (m).

The math (``docs/safety-filter.md`` derives it in full):

* **Output-point dynamics.** The output point ``p = c + d (cos θ, sin θ)`` of a follower moves,
  in its own body frame, at ``ṗ = (v, d ω) = J u`` with ``J = diag(1, d)``: invertible for
  ``d > 0``, so every direction of ``ṗ`` is one command ``u = (v, ω)`` away.
* **Distances.** A neighbour's reference point ``q`` is the leader's centre or a follower's output
  point, so its centre lies within ``d_q`` of ``q`` (``d_q = 0`` for the leader's centre, ``d``
  for a follower's output point), and the follower's own centre within ``d`` of ``p``. With
  bodies of radius ``R``, the triangle inequality gives ``|c − c_q| ≥ |p − q| − d − d_q``, so
  ``|p − q| ≥ D_q = 2R + margin + d + d_q`` ⇒ the body gap ``|c − c_q| − 2R ≥ margin``. The
  leader is told apart from the followers only when it is one of the follower's parents (its
  parent slot holds the same point); any other neighbour counts as a follower (the larger D).
* **Barrier.** ``h = |r|² − D²`` with ``r = q − p`` (the observed vector), so
  ``ḣ = 2 rᵀ(q̇ − ṗ)``. Neighbours' velocities are not observed. The assumption: every follower
  runs this filter and takes its **share** of ``ḣ ≥ −α h``, ``−2 rᵀṗ ≥ −s α h`` (``s = ½``
  between two followers: the two halves add up to the whole); against the leader, which runs no
  filter, the follower takes all of it (``s = 1``) and assumes the leader's reference point
  approaches at most at ``leader_speed`` (m/s, default 0.2, the fastest leader of the ``compare``
  suite; set it to the top speed of your leader). A follower whose parents do not include the
  leader cannot tell it apart, so it assumes that of every neighbour (with ``s = ½``: then
  ``ḣ ≥ −α h / 2`` against the leader, still a barrier). Each neighbour gives one linear
  constraint on ``w = J u``::

      −rᵀ w ≥ b,   b = −s α h / 2 + |r| ν      (ν = leader_speed where the neighbour may be the leader, else 0)

* **QP.** ``min ‖u − u_nom‖²_W s.t. the constraints``, ``W = diag(1, d²)``, which is the
  Euclidean projection of ``w_nom = J u_nom`` onto a polygon with at most K sides (2-D): its
  solution is ``w_nom`` itself, or its projection onto one constraint's line, or the vertex of two
  (KKT: active sets of size ≤ 2). :func:`project` enumerates them all and keeps the feasible
  candidate nearest ``w_nom``: the exact optimum.
* **Limits.** The command then meets the robot's limits by the policies' own saturation (one
  common factor, ``baselines.navigation.saturate``, ``"scale"``). Where every ``b ≤ 0`` (no
  neighbour inside its distance ``D``) the feasible set is star-shaped about ``u = 0``, so the
  scaled command still meets every constraint (as does the drive's common wheel factor). Where
  it would not, the QP is solved again with the limits ``|v| ≤ v_max``, ``|ω| ≤ ω_max`` as four
  more constraints.
* **Infeasible** (no command within the limits meets every constraint, e.g. a follower squeezed
  between neighbours inside their distances ``D``): the **least-violating** command,
  ``min ‖w − w_nom‖² + ρ Σ max(0, b − n·w)²`` with ``ρ`` large (:data:`PENALTY`; exact by
  enumerating which constraints are violated), then the saturation. ``diagnostics`` and the
  counters mark it.
* **Deadlocks.** Two followers driving head-on at each other stall where their constraints meet.
  The tie-break: where the filter acts, the nominal ``w`` gets a sideways component
  ``bias · |w_nom|`` per violated constraint, to the right of that neighbour (``(r_y, −r_x)/|r|``),
  so both keep right and pass. ``bias = 0`` switches it off.

**Identity.** When the wrapped command meets every constraint (in particular whenever no
neighbour is within the activation distance, :meth:`SafetyFilter.activation_distance`), the
filter returns the wrapped policy's own array, bit for bit. ``diagnostics[agent]`` says per
follower whether it acted, ``|Δu|``, the active constraints (neighbour slots), the smallest lower
bound on the body gap it saw and whether the problem was infeasible; :attr:`SafetyFilter.counters`
sums them over the episode (``reset()`` clears them).

**Batched.** :meth:`SafetyFilter.batch` filters ``(num_envs, n_followers, 2)`` commands of the
inner policy's ``batch`` for observations ``(num_envs, n_followers, m)``, in numpy, with the
same core as the per-follower call.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines.checks import check_agents
from formation_env.formation import LEADER, FormationSpec
from formation_env.observation import MAX_PARENTS, REF, SLOT_SIZE, check_shape, observation_size
from formation_env.robot import RobotParams
from formation_env.validation import number

#: weight ρ of the squared violations in the least-violating command of an infeasible problem
PENALTY = 1e6
#: a neighbour slot whose point is within this (m) of a parent slot's point is that parent
SAME_POINT = 1e-6
#: a constraint counts as met within this (in the units of b, m²/s · 1/m = m/s) plus rounding
FEASIBLE_TOL = 1e-12
#: attributes a filter passes on from the policy it wraps (where that policy has them)
_DELEGATED = frozenset(("check_formation", "trained_formation"))
#: a constraint normal shorter than this is none (two reference points at one place)
NORMAL_FLOOR = 1e-9
#: mask entries above this mark an occupied neighbour slot (the env writes exactly 0 or 1)
MASK_THRESHOLD = 0.5


@dataclass(frozen=True)
class FilterOptions:
    """Options of the filter; validated on construction.

    ``margin`` (m): body gap to keep; ``rate`` α (1/s) of ``ḣ ≥ −α h`` (``rate · dt`` well below
    1 keeps the discrete-time loop close to the continuous one); ``share`` of a follower in the
    constraint with another follower; ``leader_speed`` (m/s): assumed bound on how fast the
    leader's centre approaches (0.2: the fastest leader of the ``compare`` suite); ``bias``: the
    sideways tie-break (share of ``|w_nom|``)."""

    margin: float = 0.01
    rate: float = 4.0
    share: float = 0.5
    leader_speed: float = 0.2
    bias: float = 0.25

    def __post_init__(self) -> None:
        number("margin (m)", self.margin, minimum=0.0, maximum=10.0)
        number("rate (1/s)", self.rate, minimum=1e-6, maximum=1e6)
        number("share", self.share, minimum=1e-6, maximum=1.0)
        number("leader_speed (m/s)", self.leader_speed, minimum=0.0, maximum=100.0)
        number("bias", self.bias, minimum=0.0, maximum=10.0)


@dataclass
class FilterDiagnostics:
    """What the filter did for one follower at its last call."""

    acted: bool = False  #: the wrapped command violated a constraint, so the filter solved its QP
    change: float = 0.0  #: ‖Δu‖_W = ‖J Δu‖ = √(Δv² + d² Δω²) (m/s): the output point's velocity change
    active: tuple[int, ...] = ()  #: neighbour slots whose constraint the wrapped command violated
    gap: float = math.inf  #: smallest lower bound on the body gap to an observed neighbour (m)
    infeasible: bool = False  #: no command within the limits met every constraint


@dataclass
class Counters:
    """The filter's figures since the last ``reset()`` (per follower-step)."""

    steps: int = 0  #: follower commands filtered
    acted: int = 0  #: of which changed
    infeasible: int = 0  #: of which infeasible (least-violating command)
    min_gap: float = math.inf  #: smallest lower bound on a body gap seen (m)
    total_change: float = 0.0  #: sum of ‖Δu‖_W (m/s)


# --- the QP ---------------------------------------------------------------------------------------
def project(w0: np.ndarray, normals: np.ndarray, bounds: np.ndarray, valid: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """The exact solution of ``min |w − w0|² s.t. n_j·w ≥ b_j`` for the ``valid`` constraints, by
    enumerating the active sets of size 0, 1 and 2 (2-D: a vertex has two). ``w0[..., 2]``,
    ``normals[..., M, 2]``, ``bounds[..., M]``, ``valid[..., M]`` bool. Returns ``(w, feasible)``:
    ``w[..., 2]`` (``w0`` where infeasible) and ``feasible[...]`` bool."""
    w0 = np.asarray(w0, dtype=np.float64)
    n, b, valid, hopeless = _unit_constraints(normals, bounds, valid)  # |n_j| = 1 where valid
    m = n.shape[-2]
    # one active constraint j: the projection w0 + (b_j − n_j·w0) n_j onto its line
    lift = b - (n * w0[..., None, :]).sum(-1)
    singles = w0[..., None, :] + lift[..., None] * n
    # two active constraints i < j: the vertex n_i·w = b_i, n_j·w = b_j (Cramer's rule)
    first, second = np.triu_indices(m, 1)
    ni, nj = n[..., first, :], n[..., second, :]
    bi, bj = b[..., first], b[..., second]
    det = ni[..., 0] * nj[..., 1] - ni[..., 1] * nj[..., 0]
    pair_ok = valid[..., first] & valid[..., second] & (np.abs(det) > 1e-12)
    sdet = np.where(pair_ok, det, 1.0)
    vertex = np.stack(((bi * nj[..., 1] - ni[..., 1] * bj) / sdet, (ni[..., 0] * bj - bi * nj[..., 0]) / sdet), axis=-1)
    cand = np.concatenate((w0[..., None, :], singles, np.where(pair_ok[..., None], vertex, 0.0)), axis=-2)
    use = np.concatenate((np.ones(w0.shape[:-1] + (1,), dtype=bool), valid, pair_ok), axis=-1)
    lhs = (n[..., None, :, :] * cand[..., :, None, :]).sum(-1)  # n_j · w_c, [..., C, M]
    scale = 1.0 + np.abs(b)[..., None, :] + np.abs(cand).sum(-1, keepdims=True)
    met = (lhs - b[..., None, :] >= -FEASIBLE_TOL * scale) | ~valid[..., None, :]
    feasible = use & met.all(axis=-1)
    cost = np.where(feasible, ((cand - w0[..., None, :]) ** 2).sum(-1), np.inf)
    best = np.argmin(cost, axis=-1)
    w = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    ok = feasible.any(axis=-1) & ~hopeless
    return np.where(ok[..., None], w, w0), ok


def _unit_constraints(normals: np.ndarray, bounds: np.ndarray, valid: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The constraints scaled to unit normals ``(n/|n|, b/|n|)``; one whose normal is below
    :data:`NORMAL_FLOOR` reads ``0 ≥ b``: dropped if ``b ≤ 0``, else no ``w`` meets it
    (``hopeless``). Returns ``(normals, bounds, valid, hopeless[...])``."""
    normals = np.asarray(normals, dtype=np.float64)
    bounds = np.asarray(bounds, dtype=np.float64)
    length = np.sqrt((normals * normals).sum(-1))
    tiny = valid & ~(length > NORMAL_FLOOR)
    hopeless = (tiny & (bounds > 0.0)).any(axis=-1)
    valid = valid & ~tiny
    safe = np.where(valid, length, 1.0)
    return (np.where(valid[..., None], normals / safe[..., None], 0.0), np.where(valid, bounds / safe, 0.0),
            valid, hopeless)


def least_violating(w0: np.ndarray, normals: np.ndarray, bounds: np.ndarray, valid: np.ndarray,
                    penalty: float = PENALTY) -> np.ndarray:
    """``argmin |w − w0|² + ρ Σ max(0, b_j − n_j·w)²`` over the ``valid`` constraints scaled to unit
    normals (so a violation is a distance in ``w``; a constraint without a normal is dropped): for
    each set ``S`` of violated constraints the minimiser of the quadratic
    ``|w − w0|² + ρ Σ_S (b_j − n_j·w)²`` (normal equations ``(I + ρ Σ_S n nᵀ) w = w0 + ρ Σ_S b_j n_j``);
    the true minimiser is one of them, the one of least true cost. Shapes as :func:`project`."""
    w0 = np.asarray(w0, dtype=np.float64)
    m = normals.shape[-2]
    n, b, valid, _ = _unit_constraints(normals, bounds, valid)
    subsets = np.array(list(itertools.product((False, True), repeat=m)), dtype=bool)  # [S, M]
    on = valid[..., None, :] & subsets  # [..., S, M]
    nn = np.where(on[..., None], n[..., None, :, :], 0.0)  # [..., S, M, 2]
    a = np.eye(2) + penalty * (nn[..., :, :, None] * nn[..., :, None, :]).sum(-3)  # [..., S, 2, 2]
    rhs = w0[..., None, :] + penalty * (np.where(on, b[..., None, :], 0.0)[..., None] * nn).sum(-2)
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]  # ≥ 1: I + a PSD matrix
    w = np.stack(((a[..., 1, 1] * rhs[..., 0] - a[..., 0, 1] * rhs[..., 1]) / det,
                  (a[..., 0, 0] * rhs[..., 1] - a[..., 1, 0] * rhs[..., 0]) / det), axis=-1)  # [..., S, 2]
    cost = _penalised(w, w0[..., None, :], n[..., None, :, :], b[..., None, :], valid[..., None, :], penalty)
    best = np.argmin(cost, axis=-1)
    return np.take_along_axis(w, best[..., None, None], axis=-2)[..., 0, :]


def _penalised(w: np.ndarray, w0: np.ndarray, n: np.ndarray, b: np.ndarray, valid: np.ndarray,
               penalty: float) -> np.ndarray:
    short = np.maximum(b - (n * w[..., None, :]).sum(-1), 0.0) * valid
    return ((w - w0) ** 2).sum(-1) + penalty * (short * short).sum(-1)


# --- the filter -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class FilterGeometry:
    """The constants of the filter for one robot model (m): output-point distance ``d``, the
    distances ``D`` to keep from a follower's output point and from the leader's centre, and the
    limits (m/s, rad/s)."""

    d: float
    to_follower: float
    to_leader: float
    body_radius: float
    v_max: float
    omega_max: float

    @classmethod
    def of(cls, robot: RobotParams, margin: float) -> FilterGeometry:
        """``D_follower = 2R + margin + 2d``, ``D_leader = 2R + margin + d`` (module docstring)."""
        base = 2.0 * robot.body_radius + margin + robot.d
        return cls(robot.d, base + robot.d, base, robot.body_radius, robot.v_max, robot.omega_max)


@dataclass
class Filtered:
    """The core's answer for a batch of followers: commands and what the filter did."""

    u: np.ndarray  #: [..., 2] float64 (v m/s, ω rad/s)
    acted: np.ndarray  #: [...] bool
    violated: np.ndarray  #: [..., K] bool, the constraints the wrapped command violated
    gap: np.ndarray  #: [...] smallest lower bound on a body gap (m), inf without neighbours
    infeasible: np.ndarray  #: [...] bool


def filter_core(u_nom: np.ndarray, block: np.ndarray, leader_ref: np.ndarray, geometry: FilterGeometry,
                options: FilterOptions) -> Filtered:
    """Filter the commands ``u_nom[..., 2]`` (m/s, rad/s) of followers whose neighbour slots are
    ``block[..., K, 3]`` (mask, x, y in m, as the observation holds them) and whose leader parent's
    reference point is ``leader_ref[..., 2]`` (inf where the leader is not a parent)."""
    u_nom = np.asarray(u_nom, dtype=np.float64)
    block = np.asarray(block, dtype=np.float64)
    g, o = geometry, options
    occupied = block[..., 0] > MASK_THRESHOLD
    r = block[..., 1:3]
    dist = np.sqrt((r * r).sum(-1))
    off = r - np.asarray(leader_ref, dtype=np.float64)[..., None, :]
    is_leader = occupied & (np.abs(off).max(axis=-1) <= SAME_POINT)
    reach = np.where(is_leader, g.to_leader, g.to_follower)
    h = dist * dist - reach * reach  # h_j = |r|² − D_j²
    share = np.where(is_leader, 1.0, o.share)
    # the leader may approach at leader_speed: the leader itself, and any neighbour of a follower
    # that cannot tell the leader apart (the leader is none of its parents)
    unknown = ~np.isfinite(np.asarray(leader_ref, dtype=np.float64)).all(axis=-1)
    speed = np.where(is_leader | unknown[..., None], o.leader_speed, 0.0)
    normals = -r  # −rᵀ w ≥ b
    bounds = -share * o.rate * h / 2.0 + dist * speed
    gap = np.where(occupied, dist - (reach - o.margin), np.inf).min(axis=-1, initial=np.inf)
    j = np.array((1.0, g.d))
    w0 = u_nom * j  # w = J u = (v, d ω)
    slack = (normals * w0[..., None, :]).sum(-1) - bounds
    violated = occupied & (slack < 0.0)
    acted = violated.any(axis=-1)
    infeasible = np.zeros_like(acted)
    if not acted.any():  # the usual case: every wrapped command is safe, and returned as it is
        return Filtered(u_nom, acted, violated, gap, infeasible)
    # the QP only where a constraint is violated: those rows, flattened
    lead = acted.shape
    rows = np.flatnonzero(acted.reshape(-1))
    k = occupied.shape[-1]

    def pick(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return a.reshape((-1,) + tail)[rows]

    w_rows, bad = _solve(pick(w0, (2,)), pick(r, (k, 2)), pick(dist, (k,)), pick(normals, (k, 2)),
                         pick(bounds, (k,)), pick(occupied, (k,)), pick(violated, (k,)), g, o)
    u = u_nom.reshape(-1, 2).copy()
    u[rows] = w_rows / j
    flat_bad = infeasible.reshape(-1)
    flat_bad[rows] = bad
    return Filtered(u.reshape(lead + (2,)), acted, violated, gap, flat_bad.reshape(lead))


def _solve(w0: np.ndarray, r: np.ndarray, dist: np.ndarray, normals: np.ndarray, bounds: np.ndarray,
           occupied: np.ndarray, violated: np.ndarray, g: FilterGeometry, o: FilterOptions
           ) -> tuple[np.ndarray, np.ndarray]:
    """The filtered ``w = J u`` of rows whose wrapped ``w0`` violates a constraint, and whether
    each was infeasible: the tie-break, the QP, the limits, the least-violating fallback."""
    # tie-break: a sideways push to the right of each violated neighbour, (r_y, −r_x)/|r| (keep right)
    safe = np.where(dist > 0.0, dist, 1.0)
    right = np.stack((r[..., 1], -r[..., 0]), axis=-1) / safe[..., None]
    speed0 = np.sqrt((w0 * w0).sum(-1))
    wb = w0 + o.bias * speed0[..., None] * (right * violated[..., None]).sum(-2)
    w, feasible = project(wb, normals, bounds, occupied)
    # limits: the policies' common factor; where it breaks a constraint, the QP with the limits
    w_lim = _scaled(w, g)
    broken = feasible & (occupied & ((normals * w_lim[..., None, :]).sum(-1) - bounds
                                     < -FEASIBLE_TOL * (1.0 + np.abs(bounds)))).any(axis=-1)
    if broken.any():
        box_n = np.array(((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)))
        box_b = -np.array((g.v_max, g.v_max, g.d * g.omega_max, g.d * g.omega_max))
        lead = w.shape[:-1]
        n_all = np.concatenate((normals, np.broadcast_to(box_n, lead + (4, 2))), axis=-2)
        b_all = np.concatenate((bounds, np.broadcast_to(box_b, lead + (4,))), axis=-1)
        v_all = np.concatenate((occupied, np.ones(lead + (4,), dtype=bool)), axis=-1)
        w_box, ok_box = project(wb, n_all, b_all, v_all)
        w_lim = np.where((broken & ok_box)[..., None], w_box, w_lim)
        feasible = feasible & ~(broken & ~ok_box)
    infeasible = ~feasible
    if infeasible.any():
        w_lv = _scaled(least_violating(wb, normals, bounds, occupied), g)
        w_lim = np.where(infeasible[..., None], w_lv, w_lim)
    return w_lim, infeasible


def _scaled(w: np.ndarray, g: FilterGeometry) -> np.ndarray:
    """``w = (v, d ω)`` limited by one common factor so that ``|v| ≤ v_max``, ``|ω| ≤ ω_max``
    (``baselines.navigation.saturate``'s ``"scale"``, vectorised)."""
    v, dw = np.abs(w[..., 0]), np.abs(w[..., 1])
    fv = np.where(v > g.v_max, g.v_max / np.where(v > 0.0, v, 1.0), 1.0)
    fw = np.where(dw > g.d * g.omega_max, g.d * g.omega_max / np.where(dw > 0.0, dw, 1.0), 1.0)
    return w * np.minimum(fv, fw)[..., None]


class SafetyFilter:
    """The wrapped ``policy``'s commands, filtered so that no two bodies come closer than
    ``margin`` (see the module docstring). ``neighbours`` is the env's K (≥ 1) and ``shape`` its
    shape mode: the neighbour block starts at ``neighbour_start(shape)`` of the observation (after
    the relayed leader frame in ``"leader"``)."""

    def __init__(self, policy: Any, formation: FormationSpec, robot: RobotParams, neighbours: int,
                 *, shape: str = "parent", **options: Any) -> None:
        try:
            self.options = FilterOptions(**options)
        except TypeError as err:
            raise TypeError(f"SafetyFilter: {err}") from None
        if type(neighbours) is not int or neighbours < 1:
            raise ValueError(
                f"the safety filter needs neighbours in the observation (neighbours = K ≥ 1, as "
                f"leader_follower_v1 gives by default); got neighbours={neighbours!r}"
            )
        if not callable(policy):
            raise TypeError(f"SafetyFilter wraps a policy (a callable of the Policy shape), got {policy!r}")
        self.policy = policy
        self.formation = formation
        self.robot = robot
        self.neighbours = neighbours
        self.geometry = FilterGeometry.of(robot, self.options.margin)
        self.agents = list(formation.agents)
        self.shape = check_shape(shape)
        self._start, self._stop = observation_size(0, shape), observation_size(neighbours, shape)
        #: per follower row: the parent slot's first REF index holding the leader, or −1
        self._leader_slot = np.array([_leader_slot(formation, k) for k in range(1, formation.n_robots)], dtype=np.intp)
        self._inner_size: int | None = getattr(policy, "obs_size", None)
        self.label = f"{getattr(policy, 'label', type(policy).__name__)}+filter"
        self.diagnostics: dict[str, FilterDiagnostics] = {}
        self.counters = Counters()

    @classmethod
    def for_env(cls, env: Any, policy: Any, **options: Any) -> SafetyFilter:
        """The filter of ``policy`` for ``env`` (a ``leader_follower_v1`` env, or v0 built with
        ``neighbours=K ≥ 1``; any wrapper)."""
        spec = env.unwrapped.spec
        return cls(policy, spec.formation, spec.robot, spec.neighbours, shape=spec.shape, **options)

    @property
    def privileged(self) -> bool:
        """Whether the wrapped policy reads privileged infos (the filter does not)."""
        return bool(getattr(self.policy, "privileged", False))

    def activation_distance(self, speed: float | None = None) -> float:
        """The distance (m) between the output point and a neighbour's reference point beyond which
        no command of speed ``|ṗ| ≤ speed`` (default: the fastest the limits allow) can violate its
        constraint, so the filter returns the wrapped command unchanged: the larger, over a follower
        neighbour and the leader, of the roots of ``s α (ρ² − D²) / 2 = ρ (|ṗ| + ν)`` (from
        ``|rᵀ ṗ| ≤ |r| |ṗ|``; ``ν`` the assumed leader speed: any neighbour may be the leader)."""
        g, o = self.geometry, self.options
        speed = math.hypot(g.v_max, g.d * g.omega_max) if speed is None else number("speed", speed, minimum=0.0)

        def root(share: float, reach: float, closing: float) -> float:
            k = share * o.rate / 2.0
            return (closing + math.sqrt(closing * closing + 4.0 * k * k * reach * reach)) / (2.0 * k)

        # a follower neighbour may be the leader, unseen as such (a follower without the leader as a parent)
        return max(root(o.share, g.to_follower, speed + o.leader_speed), root(1.0, g.to_leader, speed + o.leader_speed))

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the wrapped policy's reset, and the counters cleared."""
        self.policy.reset(seed)
        self.diagnostics = {}
        self.counters = Counters()

    def reset_batch(self) -> None:
        """The wrapped policy's ``reset_batch`` (where it has one), and the counters cleared."""
        reset = getattr(self.policy, "reset_batch", None)
        if reset is not None:
            reset()
        self.counters = Counters()

    # --- layout ---------------------------------------------------------------------------------
    def _split(self, obs: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray]:
        """The neighbour block ``[..., K, 3]`` and the observations for the wrapped policy."""
        if obs.shape[-1] != self._stop:  # exactly the env's layout: a longer vector is not "more slots"
            raise ValueError(
                f"observation of {who} has {obs.shape[-1]} entries; the safety filter reads the layout of "
                f"shape={self.shape!r} with {self.neighbours} neighbour slots: {self._stop} entries, the "
                f"neighbour slots at {self._start} to {self._stop - 1}"
            )
        block = obs[..., self._start : self._stop].reshape(obs.shape[:-1] + (self.neighbours, 3))
        if obs.dtype.kind not in "fiu" or not np.isfinite(block).all():  # the wrapped policy may not read it
            raise ValueError(f"observation of {who}: the neighbour slots (entries {self._start} to "
                             f"{self._stop - 1}) must be finite numbers, got {block.reshape(-1).tolist()}")
        if self._inner_size is None or self._inner_size >= obs.shape[-1]:
            return block, obs
        dropped = obs[..., self._inner_size :]  # e.g. the relayed leader frame a v0-layout policy does not read
        if not np.isfinite(dropped).all():
            raise ValueError(f"observation of {who}: entries {self._inner_size} to {obs.shape[-1] - 1}, which "
                             f"the wrapped policy does not read, must be finite numbers, got "
                             f"{dropped.reshape(-1).tolist()}")
        return block, obs[..., : self._inner_size]

    def _leader_refs(self, obs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``[..., 2]`` the leader parent's reference point of each follower row, inf where none."""
        slot = self._leader_slot[rows]
        index = np.where(slot >= 0, slot, 0)
        ref = np.stack((np.take_along_axis(obs, np.broadcast_to(index, obs.shape[:-1])[..., None], -1)[..., 0],
                        np.take_along_axis(obs, np.broadcast_to(index + 1, obs.shape[:-1])[..., None], -1)[..., 0]),
                       axis=-1).astype(np.float64)
        return np.where((slot >= 0)[..., None], ref, np.inf)

    # --- acting ---------------------------------------------------------------------------------
    def __call__(self, observations: dict[str, np.ndarray], infos: dict | None = None) -> dict[str, np.ndarray]:
        """The wrapped policy's commands, filtered; ``ValueError`` naming the follower as the wrapped
        policy raises it, or for an observation without the neighbour block."""
        check_agents(self.agents, observations, f"the safety filter of {self.policy_label}")
        agents = [a for a in self.agents if a in observations]
        if not agents:
            return {}
        inner_obs = {}
        for a in agents:  # shape first, every follower before the policy: it sees only its part
            obs = observations[a]
            if getattr(obs, "ndim", 1) != 1:
                raise ValueError(f"observation of {a} must be a vector, got shape {np.shape(obs)}")
            inner_obs[a] = self._split(np.asarray(obs), a)[1]
        commands = self.policy(inner_obs, infos)
        quick = [self._quick(a, observations[a], commands[a]) for a in agents]
        if not any(violated for violated, _ in quick):  # nothing to change: the policy's own arrays
            for a, (_, gap) in zip(agents, quick):
                self.diagnostics[a] = FilterDiagnostics(gap=gap)
            c = self.counters
            c.steps += len(agents)
            c.min_gap = min(c.min_gap, min(gap for _, gap in quick))
            return {a: commands[a] for a in agents}
        obs = np.array([np.asarray(observations[a], dtype=np.float64) for a in agents])
        rows = np.array([self.agents.index(a) for a in agents], dtype=np.intp)
        block, _ = self._split(obs, agents[0])
        u_nom = np.array([np.asarray(commands[a], dtype=np.float64) for a in agents])
        out = filter_core(u_nom, block, self._leader_refs(obs, rows), self.geometry, self.options)
        actions = {}
        for i, a in enumerate(agents):
            if out.acted[i]:
                actions[a] = out.u[i].astype(np.float32)
            else:
                actions[a] = commands[a]  # the wrapped policy's own array, bit for bit
            change = math.hypot(out.u[i, 0] - u_nom[i, 0], self.geometry.d * (out.u[i, 1] - u_nom[i, 1])) \
                if out.acted[i] else 0.0
            self.diagnostics[a] = FilterDiagnostics(
                bool(out.acted[i]), change, tuple(int(s) for s in np.flatnonzero(out.violated[i])),
                float(out.gap[i]), bool(out.infeasible[i]))
        self._count(out, u_nom)
        return actions

    def _quick(self, agent: str, obs: np.ndarray, command: np.ndarray) -> tuple[bool, float]:
        """Whether ``command`` violates a constraint of ``agent``'s neighbours, and the smallest gap
        bound: :func:`filter_core`'s test in Python floats, operation for operation (the same
        decision), for the usual call in which nothing is near."""
        g, o = self.geometry, self.options
        values = obs.tolist()
        slot = self._leader_slot[self.agents.index(agent)]
        lx, ly = (float(values[slot]), float(values[slot + 1])) if slot >= 0 else (math.inf, math.inf)
        v, w = float(command[0]), float(command[1])
        wx, wy = v * 1.0, w * g.d
        gap, violated = math.inf, False
        for base in range(self._start, self._stop, 3):
            if not values[base] > MASK_THRESHOLD:
                continue
            x, y = values[base + 1], values[base + 2]
            dist = math.sqrt(x * x + y * y)
            leader = max(abs(x - lx), abs(y - ly)) <= SAME_POINT
            reach = g.to_leader if leader else g.to_follower
            h = dist * dist - reach * reach
            closing = o.leader_speed if (leader or slot < 0) else 0.0
            bound = -(1.0 if leader else o.share) * o.rate * h / 2.0 + dist * closing
            violated = violated or (-x * wx + -y * wy) - bound < 0.0
            gap = min(gap, dist - (reach - o.margin))
        return violated, gap

    def batch(self, observations: Any, fresh: Any = None) -> np.ndarray:
        """Filtered ``(v, ω)`` of shape ``(num_envs, n_followers, 2)`` (float32) for observations
        ``(num_envs, n_followers, m)``; the wrapped policy must have ``batch(obs, fresh)``."""
        inner_batch = getattr(self.policy, "batch", None)
        if inner_batch is None:
            raise TypeError(f"the wrapped policy {self.policy_label} has no batch(observations, fresh)")
        obs = np.asarray(observations)
        if obs.ndim != 3 or obs.shape[1] != len(self.agents):
            raise ValueError(
                f"batch observations must have shape (num_envs, {len(self.agents)}, m), got {obs.shape}")
        block, inner = self._split(obs, "the batch")
        commands = np.asarray(inner_batch(inner, fresh))
        rows = np.broadcast_to(np.arange(len(self.agents)), obs.shape[:2])
        u_nom = commands.astype(np.float64)
        out = filter_core(u_nom, block, self._leader_refs(obs, rows), self.geometry, self.options)
        self.batch_diagnostics = out
        self._count(out, u_nom)
        return np.where(out.acted[..., None], out.u.astype(np.float32), commands).astype(commands.dtype, copy=False)

    def __getattr__(self, name: str) -> Any:
        """The wrapped policy's formation check (``check_formation``, ``trained_formation``), so
        that applications ask a filtered learned policy where it may run as they ask it."""
        if name in _DELEGATED and "policy" in self.__dict__:
            return getattr(self.__dict__["policy"], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def policy_label(self) -> str:
        return str(getattr(self.policy, "label", type(self.policy).__name__))

    def _count(self, out: Filtered, u_nom: np.ndarray) -> None:
        c = self.counters
        c.steps += int(out.acted.size)
        c.acted += int(out.acted.sum())
        c.infeasible += int(out.infeasible.sum())
        if out.gap.size:
            c.min_gap = min(c.min_gap, float(out.gap.min()))
        du = (out.u - u_nom) * np.array((1.0, self.geometry.d))
        c.total_change += float(np.sqrt((du * du).sum(-1)).sum())


def _leader_slot(formation: FormationSpec, k: int) -> int:
    """The observation index of ``ref x`` of the parent slot of follower ``k`` holding the leader, or −1."""
    for slot, j in enumerate(formation.parents(k)[:MAX_PARENTS]):
        if j == LEADER:
            return slot * SLOT_SIZE + REF
    return -1
