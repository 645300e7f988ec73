"""The safety filter (``baselines/safety_filter.py``): its QP, its identity outside the barrier,
its batch, and closed loops in which robots ran into robots without it."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import baselines
from baselines import SafetyFilter, make_policy, policy_neighbours
from baselines.safety_filter import FilterGeometry, FilterOptions, filter_core, least_violating, project
from formation_env import FollowerSpec, FormationSpec, RobotParams, leader_follower_v0, leader_follower_v1
from formation_env.formation import preset
from formation_env.observation import observation_size

FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
ROBOT = RobotParams()
CONTACT = 2 * ROBOT.body_radius  # centre distance of touching bodies (m)
MARGIN = FilterOptions().margin

finite = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


@st.composite
def problems(draw, boxed=False):
    """A QP ``min |w − w0|² s.t. n_j·w ≥ b_j``: 1 to 3 constraints, some invalid, maybe the box."""
    m = draw(st.integers(1, 3))
    w0 = np.array([draw(finite), draw(finite)])
    normals = np.array([[draw(finite), draw(finite)] for _ in range(m)])
    short = np.hypot(normals[:, 0], normals[:, 1]) < 1e-3
    normals[short] = 0.0  # a normal is a distance of at least 1 mm, or none (two points at one place)
    # bounds 0 or at least 1e-6 from it: the LP judge below has its own 1e-9 tolerance
    bounds = np.array([draw(st.floats(-1.0, 1.0).filter(lambda b: b == 0.0 or abs(b) > 1e-6)) for _ in range(m)])
    valid = np.array([draw(st.booleans()) for _ in range(m)])
    if boxed:
        normals = np.concatenate((normals, [[1, 0], [-1, 0], [0, 1], [0, -1]]))
        bounds = np.concatenate((bounds, [-0.5, -0.5, -0.24, -0.24]))
        valid = np.concatenate((valid, [True] * 4))
    return w0, normals, bounds, valid


try:  # an independent judge where scipy is installed (it comes with the bench extra); else a grid
    import scipy.optimize as scipy_optimize
except ImportError:
    scipy_optimize = None


def _lp_feasible(normals, bounds, valid):
    """Whether ``n_j·w ≥ b_j`` has a solution (scipy's LP, an independent judge)."""
    linprog = scipy_optimize.linprog
    if not valid.any():
        return True
    res = linprog(np.zeros(2), A_ub=-normals[valid], b_ub=-bounds[valid], bounds=[(None, None)] * 2, method="highs")
    return res.status == 0


def _reference_qp(w0, normals, bounds, valid):
    """The QP solved by scipy's SLSQP from many starts: an independent minimum."""
    minimize = scipy_optimize.minimize

    cons = [{"type": "ineq", "fun": (lambda w, n=n, b=b: n @ w - b)} for n, b, v in zip(normals, bounds, valid) if v]
    best = None
    for start in (w0, np.zeros(2), w0 + 1.0, w0 - 1.0):
        res = minimize(lambda w: ((w - w0) ** 2).sum(), start, jac=lambda w: 2 * (w - w0), constraints=cons,
                       method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        if res.success and all(c["fun"](res.x) >= -1e-9 for c in cons):
            if best is None or res.fun < best.fun:
                best = res
    return best


# --- the QP --------------------------------------------------------------------------------------
@FUZZ
@given(problem=st.one_of(problems(), problems(boxed=True)))
def test_the_qp_meets_every_constraint_and_no_feasible_command_is_closer(problem):
    w0, normals, bounds, valid = problem
    w, ok = project(w0, normals, bounds, valid)
    grid = np.stack(np.meshgrid(np.linspace(-60, 60, 241), np.linspace(-60, 60, 241)), -1).reshape(-1, 2)
    on_grid = ((grid @ normals[valid].T - bounds[valid]) >= 0.0).all(axis=1)
    if scipy_optimize is not None:
        assert bool(ok) == _lp_feasible(normals, bounds, valid)
    elif not ok:  # no scipy: at least no point of a wide grid is feasible
        assert not on_grid.any()
    if not ok:
        assert np.array_equal(w, w0)
        return
    slack = normals[valid] @ w - bounds[valid]
    assert (slack >= -1e-9).all(), slack
    ref = _reference_qp(w0, normals, bounds, valid) if scipy_optimize is not None else None
    change = ((w - w0) ** 2).sum()
    # round-off of a squared distance: a few ulps of its size (at 2e7, one ulp is 4e-9)
    ulps = 1e-12 * change
    if ref is not None:  # minimal change: no feasible point closer to w0 than the exact answer
        assert change <= ref.fun + 1e-9 + ulps
    if on_grid.any():  # nor a feasible point of the grid
        assert (((grid[on_grid] - w0) ** 2).sum(1) >= change - 1e-9 - ulps).all()
    rng = np.random.default_rng(0)  # and none on a cloud of random points around it
    cloud = w + rng.normal(scale=0.3, size=(4000, 2))
    feasible = ((cloud @ normals[valid].T - bounds[valid]) >= 0.0).all(axis=1)
    if feasible.any():
        assert (((cloud[feasible] - w0) ** 2).sum(1) >= ((w - w0) ** 2).sum() - 1e-12).all()


@FUZZ
@given(problem=problems())
def test_the_qp_is_the_identity_when_the_nominal_command_is_feasible(problem):
    w0, normals, bounds, valid = problem
    bounds = np.where(valid, np.minimum(bounds, normals @ w0), bounds)  # w0 meets every constraint
    w, ok = project(w0, normals, bounds, valid)
    assert ok and np.array_equal(w, w0)


@FUZZ
@given(problem=problems())
def test_the_least_violating_command_is_no_worse_than_any_other(problem):
    w0, normals, bounds, valid = problem
    w = least_violating(w0, normals, bounds, valid, penalty=1e3)

    length = np.hypot(normals[:, 0], normals[:, 1])
    keep = valid & (length > 0.0)  # violations measured as distances: unit normals
    n, b = normals[keep] / length[keep, None], bounds[keep] / length[keep]

    def cost(x):
        short = np.maximum(b - n @ x, 0.0)
        return ((x - w0) ** 2).sum() + 1e3 * (short**2).sum()

    rng = np.random.default_rng(1)
    for other in w + rng.normal(scale=0.2, size=(500, 2)):
        assert cost(w) <= cost(other) + 1e-9


# --- the filter on observations -------------------------------------------------------------------
class Fixed:
    """A stateless policy of the Policy shape: the command of each follower is ``commands[k]``;
    ``batch`` the same for every env. Records what it was given."""

    label = "fixed"

    def __init__(self, agents, commands):
        self.agents, self.commands, self.diagnostics, self.seen = list(agents), commands, {}, None

    @classmethod
    def for_env(cls, env, commands=None):
        return cls(env.possible_agents, commands)

    def reset(self, seed=None):
        pass

    def __call__(self, observations, infos=None):
        self.seen = observations
        return {a: np.array(self.commands[self.agents.index(a)], dtype=np.float32) for a in observations}

    def batch(self, observations, fresh=None):
        obs = np.asarray(observations)
        return np.broadcast_to(np.asarray(self.commands, dtype=np.float32), obs.shape[:2] + (2,)).copy()


def _filter(formation="triangle", commands=None, **options):
    f = preset(formation)
    commands = commands if commands is not None else [(0.1, 0.5)] * f.n_followers
    return SafetyFilter(Fixed(f.agents, commands), f, ROBOT, 3, **options)


def _observation(neighbours, k=3, leader_ref=(0.5, 0.3)):
    """A v1 observation of a one-parent follower (the leader its parent at ``leader_ref``) with
    the neighbour slots ``neighbours`` [(x, y) or None]."""
    obs = np.zeros(observation_size(k), dtype=np.float32)
    obs[0], obs[1], obs[2], obs[3] = 1.0, leader_ref[0], leader_ref[1], 1.0
    for i, point in enumerate(neighbours):
        if point is not None:
            base = observation_size(0) + 3 * i
            obs[base : base + 3] = (1.0, point[0], point[1])
    return obs


far = st.floats(0.0, 2 * math.pi).map(lambda a: (math.cos(a), math.sin(a)))


@FUZZ
@given(directions=st.lists(far, min_size=0, max_size=3), extra=st.floats(0.0, 5.0),
       v=st.floats(-0.5, 0.5, width=32), w=st.floats(-6.0, 6.0, width=32))
def test_outside_the_activation_distance_the_command_is_the_policys_bit_for_bit(directions, extra, v, w):
    flt = _filter("line", [(v, w), (v, w)])
    reach = flt.activation_distance() + 1e-6 + extra
    obs = _observation([(reach * c, reach * s) for c, s in directions])
    inner = flt.policy({"follower_1": obs})
    got = flt({"follower_1": obs})["follower_1"]
    assert got.dtype == inner["follower_1"].dtype == np.float32
    assert np.array_equal(got, inner["follower_1"])
    assert not flt.diagnostics["follower_1"].acted and flt.diagnostics["follower_1"].change == 0.0
    batch = flt.batch(np.stack([obs, obs])[None])  # the batch too
    assert batch.dtype == np.float32 and np.array_equal(batch[0, 0], inner["follower_1"])


@FUZZ
@given(points=st.lists(st.tuples(finite, finite), min_size=1, max_size=3),
       v=st.floats(-0.5, 0.5, width=32), w=st.floats(-6.0, 6.0, width=32))
def test_a_filtered_command_meets_every_constraint_it_can_and_the_limits(points, v, w):
    flt = _filter("line", [(v, w), (v, w)])
    obs = _observation(points, leader_ref=(9.0, 9.0))
    u = flt({"follower_1": obs})["follower_1"]
    diag = flt.diagnostics["follower_1"]
    assert abs(float(u[0])) <= ROBOT.v_max * (1 + 1e-6) and abs(float(u[1])) <= ROBOT.omega_max * (1 + 1e-6)
    g, o = flt.geometry, flt.options
    r = np.array(points, dtype=np.float32).astype(np.float64)
    h = (r**2).sum(1) - g.to_follower**2
    lhs = -(r @ (np.array([u[0], g.d * u[1]], dtype=np.float64)))
    met = lhs >= -o.share * o.rate * h / 2 - 1e-5
    if not diag.infeasible:
        assert met.all(), (lhs, h)
    if diag.acted:
        assert diag.active
        du = np.float64(u) - np.float64(np.float32([v, w]))
        assert diag.change == pytest.approx(math.hypot(du[0], g.d * du[1]), abs=1e-6)
    else:
        assert np.array_equal(u, np.float32([v, w]))
    # the gap reported is the lower bound on the body gap: |r| − (D − margin)
    assert diag.gap == pytest.approx(np.sqrt((r**2).sum(1)).min() - (g.to_follower - o.margin), abs=1e-9)


def test_the_distances_keep_the_bodies_a_margin_apart():
    """D_follower = 2R + margin + 2d, D_leader = 2R + margin + d: the triangle inequality."""
    g = FilterGeometry.of(ROBOT, 0.01)
    assert g.to_follower == pytest.approx(2 * ROBOT.body_radius + 0.01 + 2 * ROBOT.d)
    assert g.to_leader == pytest.approx(2 * ROBOT.body_radius + 0.01 + ROBOT.d)
    rng = np.random.default_rng(3)
    for _ in range(2000):  # two followers with output points exactly D apart: bodies ≥ margin apart
        c1 = rng.normal(size=2)
        t1, t2, a = rng.uniform(0, 2 * np.pi, 3)
        p1 = c1 + ROBOT.d * np.array((np.cos(t1), np.sin(t1)))
        p2 = p1 + g.to_follower * np.array((np.cos(a), np.sin(a)))
        c2 = p2 - ROBOT.d * np.array((np.cos(t2), np.sin(t2)))
        assert np.linalg.norm(c1 - c2) - 2 * ROBOT.body_radius >= 0.01 - 1e-12
        leader = p1 + g.to_leader * np.array((np.cos(a), np.sin(a)))
        assert np.linalg.norm(c1 - leader) - 2 * ROBOT.body_radius >= 0.01 - 1e-12


def test_the_leader_is_told_apart_only_as_a_parent():
    flt = _filter("line", [(0.0, 0.0), (0.0, 0.0)], leader_speed=0.0)  # the distances alone
    g = flt.geometry
    between = 0.5 * (g.to_leader + g.to_follower)  # inside a follower's distance, outside the leader's
    toward = [(0.3, 0.0), (0.3, 0.0)]
    flt.policy.commands = toward
    as_parent = flt({"follower_1": _observation([(between, 0.0)], leader_ref=(between, 0.0))})["follower_1"]
    as_other = flt({"follower_1": _observation([(between, 0.0)], leader_ref=(5.0, 0.0))})["follower_1"]
    assert as_parent[0] > as_other[0]  # the leader's centre may come nearer than a follower's output point
    assert as_other[0] <= 0.0  # a follower neighbour inside D: no step toward it
    moving = _filter("line", [(0.3, 0.0), (0.3, 0.0)])  # the default assumes the leader may approach
    away = moving({"follower_1": _observation([(between, 0.0)], leader_ref=(between, 0.0))})["follower_1"]
    assert away[0] < as_parent[0] and away[0] < 0.0  # so it backs off the leader


def test_a_follower_started_beside_a_leader_driving_at_it_gets_away():
    """Found by benchmarks/contacts.py (line, seed 974): a random start inside the leader's distance,
    the leader driving at the follower at 0.12 m/s; with no leader speed assumed it touched."""
    kwargs = dict(formation="line", leader="random", init="random", dynamics="kinematic", max_cycles=601,
                  terminate_on_collision=False)
    for speed, touches in ((0.0, True), (None, False)):
        env = leader_follower_v1.parallel_env(**kwargs)
        policy = make_policy("nf+filter", env, **({} if speed is None else {"leader_speed": speed}))
        obs, infos = env.reset(seed=974)
        policy.reset(974)
        touched = False
        for _ in range(60):
            obs, _, _, _, infos = env.step(policy(obs, infos))
            touched |= any(i["collision"] for i in infos.values())
        assert touched == touches


def test_batch_equals_the_per_follower_filter():
    rng = np.random.default_rng(7)
    f = preset("diamond")
    commands = rng.uniform(-1, 1, size=(f.n_followers, 2)) * (ROBOT.v_max, ROBOT.omega_max)
    one = SafetyFilter(Fixed(f.agents, commands), f, ROBOT, 3, shape="leader")  # v1's default layout
    many = SafetyFilter(Fixed(f.agents, commands), f, ROBOT, 3, shape="leader")
    env = leader_follower_v1.vector_env(64, formation="diamond", init="random", leader="random")
    obs, _ = env.reset(seed=0)
    observations = [obs]
    # random observations inside the space too, with neighbours near
    space = env.single_observation_space
    rand = rng.uniform(space.low, space.high, size=(64, f.n_followers) + space.shape)
    start = observation_size(0, "leader")
    rand[..., start:] *= 0.3
    rand[..., start::3] = rng.integers(0, 2, size=rand[..., start::3].shape)
    rand[..., 0] = 1.0
    observations.append(rand.astype(np.float32))
    acted = 0
    for o in observations:
        got = many.batch(o)
        assert got.dtype == np.float32 and got.shape == (64, f.n_followers, 2)
        for i in range(64):
            row = one({a: o[i, k] for k, a in enumerate(f.agents)})
            for k, a in enumerate(f.agents):
                assert np.abs(got[i, k].astype(np.float64) - row[a]).max() <= 1e-9
                acted += one.diagnostics[a].acted
    assert acted > 10  # the comparison covered commands the filter changed
    assert many.counters.acted == one.counters.acted and many.counters.steps == one.counters.steps


# --- errors ----------------------------------------------------------------------------------------
def test_a_filter_without_neighbours_or_with_bad_options_says_what_is_allowed():
    with pytest.raises(ValueError, match="neighbours"):
        make_policy("nf+filter", leader_follower_v0.parallel_env())  # v0: no neighbour slots
    env = leader_follower_v1.parallel_env()
    with pytest.raises(ValueError, match="margin"):
        make_policy("nf+filter", env, margin=-1.0)
    with pytest.raises(ValueError, match="rate"):
        make_policy("nf+filter", env, rate=float("nan"))
    with pytest.raises(TypeError, match="SafetyFilter"):
        make_policy("nf+filter", env, colour="red")
    flt = make_policy("nf+filter", env)
    obs, _ = env.reset(seed=0)
    short = {a: o[: observation_size(1)] for a, o in obs.items()}
    with pytest.raises(ValueError, match="follower_1.*neighbour slots"):
        flt(short)
    with pytest.raises(ValueError, match="follower_9"):
        flt({"follower_9": obs["follower_1"]})
    with pytest.raises(ValueError, match="follower_1.*finite"):
        flt({"follower_1": np.full_like(obs["follower_1"], np.nan), "follower_2": obs["follower_2"]})
    parents_only = obs["follower_1"].copy()
    parents_only[1] = np.nan  # a parent slot: the wrapped policy's own check
    with pytest.raises(ValueError, match="follower_1 is not finite"):
        flt({"follower_1": parents_only, "follower_2": obs["follower_2"]})
    with pytest.raises(TypeError, match="batch"):
        SafetyFilter.for_env(env, make_policy("ll", env)).batch(np.stack([list(obs.values())]))


def test_filtered_names_are_registered_and_need_neighbours():
    for name in ("nf+filter", "learned+filter", "ll+filter", "lpsi+filter"):
        assert name in baselines.POLICIES and policy_neighbours(name) == leader_follower_v1.K_DEFAULT
    assert policy_neighbours("nf") == 0
    env = leader_follower_v1.parallel_env()
    learned = make_policy("learned+filter", env)
    assert learned.label == "learned+filter" and learned.policy.obs_size == observation_size(0)
    with pytest.raises(ValueError, match="wedge"):  # the learned policy's formation check, through the filter
        make_policy("learned+filter", leader_follower_v1.parallel_env(formation="wedge"))
    obs, _ = env.reset(seed=0)
    plain = baselines.make_policy("learned", leader_follower_v0.parallel_env())
    got, want = learned(obs), plain({a: o[: observation_size(0)] for a, o in obs.items()})
    assert all(np.array_equal(got[a], want[a]) for a in want)  # in formation, far apart: untouched


# --- closed loops ----------------------------------------------------------------------------------
def _run(name, formation="triangle", leader="stop", init="random", seed=0, poses=None, steps=600,
         dynamics="kinematic", shape="leader", **options):
    env = leader_follower_v1.parallel_env(formation=formation, leader=leader, init=init, dynamics=dynamics,
                                          max_cycles=steps, terminate_on_collision=False, shape=shape)
    policy = make_policy(name, env, **options)
    obs, infos = env.reset(seed=seed, options=None if poses is None else {"poses": poses})
    policy.reset(seed)
    closest, contacts, errors = math.inf, 0, []
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs, infos))
        closest = min(closest, min(i["min_center_distance"] for i in infos.values()))
        contacts += sum(i["collision"] for i in infos.values())
        errors.append(max(i["local_error"] for i in infos.values()))
    return closest, contacts, np.array(errors), policy


BESIDE = [(0.0, 0.0, 0.0), (-0.433, 0.25, 0.0), (0.0, 0.15, math.pi)]  # follower_2 beside the leader


@pytest.mark.parametrize("dynamics", ["kinematic", "pymunk"])
def test_beside_a_leader_driving_straight_the_filter_keeps_the_margin(dynamics):
    bare, _, _, _ = _run("nf", leader="straight", poses=BESIDE, steps=400, dynamics=dynamics)
    assert bare < 0.095  # the defect: the law alone touches the leader
    closest, contacts, errors, policy = _run("nf+filter", leader="straight", poses=BESIDE, steps=400,
                                             dynamics=dynamics)
    assert contacts == 0 and closest >= CONTACT + MARGIN - 1e-3, closest
    assert policy.counters.acted > 0 and policy.counters.infeasible == 0
    assert errors[-1] < 0.05  # and the follower still gets to its place


@pytest.mark.parametrize("formation", ["column", "wedge", "diamond"])
def test_random_starts_with_the_leader_stopped_give_no_contact(formation):
    seeds = range(6)
    # the defect: the law alone, in the wedge of the paper's goals (v0's shape)
    if formation == "wedge":
        assert sum(_run("nf", formation, seed=s, steps=300, shape="parent")[1] > 0 for s in seeds) > 0
    for shape in ("parent", "leader"):
        for seed in seeds:
            closest, contacts, _, _ = _run("nf+filter", formation, seed=seed, steps=300, shape=shape)
            assert contacts == 0 and closest > CONTACT, (shape, seed, closest)


SWAP = FormationSpec([FollowerSpec((0,), (-1.0, 0.4)), FollowerSpec((0,), (-1.0, -0.4))], name="swap")
HEAD_ON = [(0.0, 0.0, 0.0), (-1.04, -0.4, math.pi / 2), (-1.04, 0.4, -math.pi / 2)]  # goals swapped, facing


def test_a_head_on_swap_stalls_without_the_tie_break_and_resolves_with_it():
    _, _, stuck, _ = _run("nf+filter", SWAP, poses=HEAD_ON, init="formation", steps=800, bias=0.0)
    assert stuck[-1] > 0.4  # deadlock: both stand where their constraints meet
    closest, contacts, errors, policy = _run("nf+filter", SWAP, poses=HEAD_ON, init="formation", steps=800)
    assert contacts == 0 and closest > CONTACT + MARGIN - 1e-3
    assert errors[-1] < 1e-3 and policy.counters.infeasible == 0  # both keep right and pass


def test_filter_core_of_a_follower_inside_its_distance_moves_it_away():
    g, o = FilterGeometry.of(ROBOT, 0.01), FilterOptions()
    block = np.array([[[1.0, 0.1, 0.0], [1.0, -0.1, 0.0], [0.0, 0.0, 0.0]]])  # squeezed front and back
    out = filter_core(np.array([[0.3, 0.0]]), block, np.full((1, 2), np.inf), g, o)
    assert out.infeasible[0] and out.acted[0]
    assert abs(out.u[0, 0]) < 1e-3  # the least-violating command: no push into either neighbour


# --- the applications --------------------------------------------------------------------------
def test_compare_runs_filtered_policies_in_envs_with_neighbours():
    from formation_env.apps.compare import Suite, run_compare

    tiny = Suite("tiny", leaders=("straight",), starts=("random",), seeds=1, max_cycles=60, representative=())
    report = run_compare(["nf", "nf+filter", "learned+filter"], suite=tiny, out_dir=None, workers=1, progress=False,
                         plots=False)
    rows = {r["policy"]: r for r in report.by_policy}
    assert set(rows) == {"nf", "nf+filter", "learned+filter"}
    assert rows["nf+filter"]["mean_error_mean"] == pytest.approx(rows["nf"]["mean_error_mean"], rel=0.05)


def test_demo_runs_a_filtered_policy(tmp_path, capsys):
    from formation_env.apps.cli import main

    assert main(["demo", "--policy", "nf+filter", "--formation", "wedge", "--dynamics", "kinematic",
                 "--max-cycles", "20", "--out", "", "--quiet"]) == 0
    assert "policy nf+filter: 20 steps" in capsys.readouterr().out


#: closed-loop examples: each an episode; ``FUZZ_EXAMPLES`` scales them as the other fuzz tests
CLOSED_LOOP = settings(max_examples=max(4, int(os.environ.get("FUZZ_EXAMPLES", "60")) // 6), deadline=None,
                       suppress_health_check=[HealthCheck.too_slow])


@CLOSED_LOOP
@given(formation=st.sampled_from(["triangle", "line", "column", "wedge", "diamond"]),
       leader=st.sampled_from(["stop", "straight", "random", "circle"]), seed=st.integers(0, 10_000),
       name=st.sampled_from(["nf+filter", "learned+filter"]))
def test_random_closed_loops_with_the_filter_never_touch(formation, leader, seed, name):
    """The class of the defects above: any preset, start and leader, NF or the learned policy."""
    import warnings

    from baselines.learned import OtherFormationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OtherFormationWarning)
        options = {"allow_other_formation": True} if name.startswith("learned") else {}
        closest, contacts, _, policy = _run(name, formation, leader=leader, seed=seed, steps=200, **options)
    assert contacts == 0 and closest > CONTACT, (closest, policy.counters)


@pytest.mark.parametrize("name", ["nf+filter", "learned+filter"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_neighbour_slot_is_refused_naming_the_follower(name, bad):
    """The learned policy reads only the v0 prefix: the filter checks the neighbour slots itself
    (a NaN there was passed through, the command unchanged)."""
    env = leader_follower_v1.parallel_env()
    policy = make_policy(name, env)
    obs, _ = env.reset(seed=0)
    for index in range(observation_size(0, "leader"), observation_size(3, "leader")):
        o = {a: x.copy() for a, x in obs.items()}
        o["follower_2"][index] = bad
        with pytest.raises(ValueError, match="follower_2.*neighbour slots"):
            policy(o)
        batch = np.stack([o[a] for a in env.possible_agents])[None]
        if name == "learned+filter":
            with pytest.raises(ValueError, match="neighbour slots"):
                policy.batch(batch)


@FUZZ
@given(points=st.lists(st.tuples(finite, finite), min_size=1, max_size=3),
       v=st.floats(-0.5, 0.5, width=32), w=st.floats(-6.0, 6.0, width=32))
def test_in_leader_mode_the_filter_reads_the_neighbours_after_the_relayed_frame(points, v, w):
    """v1's default observation has the relayed leader frame (4 entries) before the neighbour
    slots: the filter of a leader-mode env must act exactly as the parent-mode filter does on
    the same scene, whatever the relayed frame holds."""
    f = preset("line")
    parent = SafetyFilter(Fixed(f.agents, [(v, w)] * 2), f, ROBOT, 3)
    leader = SafetyFilter(Fixed(f.agents, [(v, w)] * 2), f, ROBOT, 3, shape="leader")
    obs = _observation(points, leader_ref=(0.4, 0.2))
    relayed = np.concatenate([obs[:16], np.float32([7.0, -7.0, 0.0, 1.0]), obs[16:]])
    assert relayed.shape == (observation_size(3, "leader"),)
    a = parent({"follower_1": obs})["follower_1"]
    b = leader({"follower_1": relayed})["follower_1"]
    assert np.array_equal(a, b)
    assert parent.diagnostics["follower_1"].acted == leader.diagnostics["follower_1"].acted
    assert np.array_equal(parent.batch(np.stack([obs, obs])[None]), leader.batch(np.stack([relayed, relayed])[None]))


def test_a_v1_env_gives_its_filter_the_leader_mode_layout():
    env = leader_follower_v1.parallel_env(formation="wedge", dynamics="kinematic")
    flt = make_policy("nf+filter", env)
    assert env.unwrapped.spec.shape == "leader" and flt.shape == "leader"
    assert flt._start == observation_size(0, "leader") == 20


@pytest.mark.parametrize("name", ["nf+filter", "learned+filter"])
def test_a_non_finite_relayed_frame_is_refused_naming_the_follower(name):
    """The relayed leader frame of v1 sits before the neighbour slots; a policy of v0's layout
    inside the filter does not read it, so the filter checks it (never a silent NaN)."""
    env = leader_follower_v1.parallel_env()
    policy = make_policy(name, env)
    obs, _ = env.reset(seed=0)
    for index in range(observation_size(0), observation_size(0, "leader")):
        o = {a: x.copy() for a, x in obs.items()}
        o["follower_2"][index] = np.nan
        with pytest.raises(ValueError, match="follower_2"):
            policy(o)


def test_the_plain_general_policy_is_registered_inside_the_filter_for_any_formation():
    """``ppo_general+filter``: the plain formation-general PPO policy fed the v0 prefix of the v1
    observation, on a formation other than the triangle; far apart in formation the filter passes
    its commands through unchanged."""
    env = leader_follower_v1.parallel_env(formation="wedge", shape="parent")
    filtered_policy = make_policy("ppo_general+filter", env)
    assert filtered_policy.label == "ppo_general+filter" and policy_neighbours("ppo_general+filter") > 0
    obs, _ = env.reset(seed=0)
    plain = make_policy("ppo_general", leader_follower_v0.parallel_env(formation="wedge"))
    assert plain.label == "ppo_general"
    got, want = filtered_policy(obs), plain({a: o[: observation_size(0)] for a, o in obs.items()})
    assert all(np.array_equal(got[a], want[a]) for a in want)
