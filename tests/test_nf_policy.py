"""The navigation-function policy in closed loop: stability, safety, recovery, observation-only."""

import math

import numpy as np
import pytest

from baselines import NavigationFunctionPolicy
from baselines.nf_policy import FollowerController, NFOptions, follower_geometry
from baselines.observations import parents_from_poses
from formation_env import FollowerSpec, FormationSpec, RobotParams, leader_follower_v0, preset
from formation_env.apps.paper import equilibrium_residuals, paper_equilibrium
from formation_env.geometry import centre_from_output_point, output_point

PAPER = RobotParams.ideal(body_radius=0.05)


def run(env, policy, seed=0, options=None, steps=None, on_step=None):
    obs, infos = env.reset(seed=seed, options=options)
    policy.reset()
    closest = math.inf
    n = 0
    while env.agents and (steps is None or n < steps):
        obs, _, _, _, infos = env.step(policy(obs))
        closest = min(closest, min(i["min_center_distance"] for i in infos.values()))
        n += 1
        if on_step:
            on_step(env, policy, infos)
    return infos, closest


def poses_with(follower_2_output_point, theta2, robot=PAPER):
    """Leader at the origin, follower 1 at its goal, follower 2's output point given."""
    p1 = preset("triangle").followers[0].desired
    c1 = centre_from_output_point(*p1, 0.0, robot.d)
    c2 = centre_from_output_point(*follower_2_output_point, theta2, robot.d)
    return [(0.0, 0.0, 0.0), (c1[0], c1[1], 0.0), (c2[0], c2[1], theta2)]


def test_parents_at_rest_V_never_increases_and_the_error_vanishes_from_both_domains():
    """Leader stopped and follower 1 at its goal: follower 2's active V never rises (kinematic),
    from random starts in either domain, and its final error is below 1e-6 m."""
    env = leader_follower_v0.parallel_env(
        dynamics="kinematic", leader="stop", robot=PAPER, max_cycles=1200, terminate_on_collision=False
    )
    policy = NavigationFunctionPolicy.for_env(env)
    rng = np.random.default_rng(0)
    started_in = {"inside": 0, "outside": 0}
    while min(started_in.values()) < 6:
        p2 = rng.uniform((-1.4, -1.2), (0.6, 1.2))
        poses = poses_with(p2, rng.uniform(-math.pi, math.pi))
        if min(math.dist(poses[2][:2], q[:2]) for q in poses[:2]) < 0.12:
            continue
        values = []

        def record(env, policy, infos, values=values):
            diag = policy.diagnostics["follower_2"]
            values.append((diag.active, diag.V[diag.active] if diag.active else math.nan, diag.mode))

        infos, closest = run(env, policy, options={"poses": poses}, on_step=record)
        first = values[0][0]
        if first is None:
            continue  # a start outside every domain: covered by the recovery test
        started_in[first] += 1
        for (name0, v0, _), (name1, v1, _) in zip(values, values[1:]):
            if name0 == name1:
                assert v1 <= v0 + 1e-12, (p2, name0, v0, v1)
        assert infos["follower_2"]["local_error"] < 1e-6
        assert infos["follower_1"]["local_error"] < 1e-6  # it stays at its goal


def test_follower_1_V_never_increases_with_the_leader_at_rest():
    env = leader_follower_v0.parallel_env(
        dynamics="kinematic", leader="stop", robot=PAPER, init="random", max_cycles=800, formation="column"
    )
    policy = NavigationFunctionPolicy.for_env(env)
    for seed in range(8):
        values = []
        run(env, policy, seed=seed,
            on_step=lambda e, p, i, values=values: values.append(p.diagnostics["follower_1"].V["one"]))
        assert all(b <= a + 1e-12 for a, b in zip(values, values[1:]))
        assert values[-1] < 1e-10


def test_leader_on_the_circle_follower_1_settles_at_the_analytic_equilibrium():
    eq = paper_equilibrium()  # k1 l̃ (1 + ka/(l − a1)) = −v0 cos ψ10,  k2 ψ̃ = v0 sin ψ10 / l10 − ω0
    g = follower_geometry(preset("triangle"), 1, PAPER, NFOptions())
    residuals = equilibrium_residuals(eq.l, eq.psi, g.l_des, g.psi_des, g.a, 0.1, 0.1)
    assert max(map(abs, residuals)) < 1e-12
    expected = eq.error
    assert expected == pytest.approx(0.026, abs=0.001)  # docs/navigation-function.md §10: about 0.0255 m
    env = leader_follower_v0.parallel_env(
        dynamics="kinematic", leader="circle", robot=PAPER, max_cycles=3000, dt=0.01
    )
    infos, _ = run(env, NavigationFunctionPolicy.for_env(env))
    assert infos["follower_1"]["local_error"] == pytest.approx(expected, abs=1e-3)


@pytest.mark.parametrize("dynamics", ["kinematic", "pymunk"])
@pytest.mark.parametrize("init", ["paper_outside", "paper_inside"])
@pytest.mark.parametrize("robot", [PAPER, RobotParams()], ids=["paper", "3pi"])
def test_the_papers_starts_are_collision_free_and_settle(dynamics, init, robot):
    env = leader_follower_v0.parallel_env(dynamics=dynamics, init=init, leader="circle", robot=robot, max_cycles=1000)
    policy = NavigationFunctionPolicy.for_env(env)
    tail = []

    def record(env, policy, infos):
        if env.unwrapped.cycle > 800:
            tail.append([i["local_error"] for i in infos.values()])

    _, closest = run(env, policy, on_step=record)
    assert env.unwrapped.cycle == 1000  # no collision ended it
    assert closest > 2 * robot.body_radius
    tail = np.array(tail)
    assert np.ptp(tail, axis=0).max() < 2e-3  # settled (the 3pi's dead band leaves a few mm)
    assert tail[-1].max() < 0.1


def outside_every_domain(k, poses, robot):
    controller = FollowerController(follower_geometry(preset("triangle"), k, robot, NFOptions()), robot, NFOptions())
    evals = controller.evaluate(parents_from_poses(poses, preset("triangle"), robot.d, k))
    return all(math.isinf(e.V) for e in evals.values())


def crescent_start(robot):
    """Follower 1 at its goal; follower 2's output point in the crescent round the leader,
    outside both of its functions, facing the leader so that no bodies overlap."""
    for angle in np.linspace(-math.pi / 2, math.pi / 2, 37):
        for dist in (0.06, 0.07, 0.08):
            p2 = (dist * math.cos(angle), dist * math.sin(angle))
            poses = poses_with(p2, angle + math.pi, robot)
            gaps = [math.dist(a[:2], b[:2]) for i, a in enumerate(poses) for b in poses[i + 1:]]
            if min(gaps) > 2 * robot.body_radius and outside_every_domain(2, poses, robot):
                return poses
    raise AssertionError("no start found in the crescent")


def follower_1_too_close(robot):
    """Follower 1's output point 0.1 m from the leader (inside a1 = 2h + d), facing it."""
    c1 = centre_from_output_point(-0.1, 0.0, 0.0, robot.d)
    poses = [(0.0, 0.0, 0.0), (c1[0], c1[1], 0.0), (-0.9, -0.6, 0.0)]
    assert outside_every_domain(1, poses, robot)
    return poses


@pytest.mark.parametrize("case, who", [(crescent_start, "follower_2"), (follower_1_too_close, "follower_1")])
def test_a_start_outside_every_domain_recovers_and_converges(case, who):
    robot = RobotParams.ideal()
    env = leader_follower_v0.parallel_env(dynamics="kinematic", leader="stop", robot=robot, max_cycles=1500)
    policy = NavigationFunctionPolicy.for_env(env)
    modes = []
    infos, _ = run(env, policy, options={"poses": case(robot)},
                   on_step=lambda e, p, i: modes.append(p.diagnostics[who].mode))
    assert modes[0] == "recovery" and modes[-1] == "nf"
    assert env.unwrapped.cycle == 1500
    assert max(i["local_error"] for i in infos.values()) < 1e-4


@pytest.mark.parametrize("noise", [0.0])
def test_actions_from_observations_equal_actions_from_the_true_state(noise):
    env = leader_follower_v0.parallel_env(init="random", leader="random", formation="diamond", max_cycles=300)
    from_obs = NavigationFunctionPolicy.for_env(env)
    from_state = NavigationFunctionPolicy.for_env(env)
    obs, _ = env.reset(seed=3)
    from_obs.reset()
    from_state.reset()
    while env.agents:
        a = from_obs(obs)
        b = from_state.act_from_poses(env.unwrapped.poses())
        for agent in a:
            assert a[agent] == pytest.approx(b[agent], rel=1e-4, abs=1e-5)
            assert from_obs.diagnostics[agent].active == from_state.diagnostics[agent].active
        obs, *_ = env.step(a)


@pytest.mark.parametrize("formation", ["triangle", "line", "column", "wedge", "diamond"])
def test_every_preset_formation_is_served(formation):
    # a follower avoids only its parents (docs/navigation-function.md §8), so robots may touch on the way: they pass
    # through each other in the kinematic world, and the run goes on
    env = leader_follower_v0.parallel_env(
        formation=formation, init="random", leader="stop", dynamics="kinematic", robot=RobotParams.ideal(),
        max_cycles=1500, terminate_on_collision=False,
    )
    policy = NavigationFunctionPolicy.for_env(env)
    for seed in range(3):
        infos, _ = run(env, policy, seed=seed)
        # a stopped output point leaves its heading free, so followers of followers meet their
        # goals relative to their parents' actual headings: the local error vanishes
        assert max(i["local_error"] for i in infos.values()) < 1e-4


def test_a_moving_leader_is_followed_by_every_preset_in_pymunk():
    for formation in ("wedge", "diamond"):
        env = leader_follower_v0.parallel_env(formation=formation, leader="circle", max_cycles=600)
        infos, closest = run(env, NavigationFunctionPolicy.for_env(env))
        assert env.unwrapped.cycle == 600 and closest > 0.095
        assert max(i["local_error"] for i in infos.values()) < 0.1


# --- options ----------------------------------------------------------------------------------


def command(options, parents, robot=PAPER, k=2, formation=None):
    formation = formation or preset("triangle")
    opts = NFOptions(**options)
    return FollowerController(follower_geometry(formation, k, robot, opts), robot, opts).command(parents)


PARENTS_2 = [(0.45, 0.27, 1.0, 0.0), (0.02, 0.52, 1.0, 0.0)]  # follower 2 near its goal: both domains


def test_options_change_the_command_as_documented():
    base_v, base_w, base = command({}, PARENTS_2)
    assert base.mode == "nf" and all(math.isfinite(v) for v in base.V.values())
    results = {
        "uniform": command({"a_in": "uniform"}, PARENTS_2),
        "no scaling": command({"scaling": False}, PARENTS_2),
        "gains": command({"gains": __import__("baselines").navigation.Gains(k1=1.0)}, PARENTS_2),
    }
    for name, (v, w, diag) in results.items():
        assert diag.mode == "nf", name
        assert (v, w) != (base_v, base_w) or diag.V != base.V, name


def test_inside_rate_option_matters_only_inside():
    parents = [(0.3, 0.4, 1.0, 0.0), (0.2, 0.2, 1.0, 0.0)]
    a = command({}, parents)
    b = command({"inside_rate": "gradient"}, parents)
    assert a[2].active == b[2].active
    assert (a[0] != b[0]) == (a[2].active == "inside")


def test_saturation_options():
    far = [(3.0, 0.5, 1.0, 0.0)]  # follower 1 far from its leader: a large command
    robot = RobotParams.ideal()
    v, w, d = command({}, far, robot=robot, k=1)
    raw_v, raw_w = d.commanded
    assert max(abs(raw_v) / robot.v_max, abs(raw_w) / robot.omega_max) > 1
    assert v / w == pytest.approx(raw_v / raw_w)  # scaled by one factor ...
    assert max(abs(v) / robot.v_max, abs(w) / robot.omega_max) == pytest.approx(1)  # ... onto the limit
    v, w, _ = command({"saturation": "clip"}, far, robot=robot, k=1)
    assert abs(v) <= robot.v_max and abs(w) <= robot.omega_max and v / w != pytest.approx(raw_v / raw_w)
    v, w, _ = command({"saturation": "none"}, far, robot=robot, k=1)
    assert (v, w) == (raw_v, raw_w)


def test_a1_option_and_safe_clearances():
    spec = FormationSpec([FollowerSpec((0,), (-1.0, 0.5)), FollowerSpec((0, 1), (-1.0, -0.5))])
    robot = RobotParams()
    NavigationFunctionPolicy(spec, robot, clearance="safe")  # a large triangle is served safely
    with pytest.raises(ValueError, match=r"follower_2.*inside function infeasible.*short by"):
        NavigationFunctionPolicy(preset("triangle"), robot, clearance="safe")
    with pytest.raises(ValueError, match=r"follower_1.*a1 = 0.6000 m must be below.*short by"):
        NavigationFunctionPolicy(preset("triangle"), robot, a1=0.6)
    policy = NavigationFunctionPolicy(preset("triangle"), robot, a1=0.3)
    assert policy.controllers["follower_1"].geometry.a == 0.3


@pytest.mark.parametrize(
    "options, message",
    [
        ({"clearance": "huge"}, "clearance"),
        ({"inside_rate": "fast"}, "inside_rate"),
        ({"a_in": "big"}, "a_in"),
        ({"saturation": "soft"}, "saturation"),
        ({"scaling": 1}, "scaling"),
        ({"k2": -1.0}, "k2"),
        ({"ridge_delta": -0.1}, "ridge_delta"),
        ({"recovery_speed": math.nan}, "recovery_speed"),
    ],
)
def test_bad_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        NavigationFunctionPolicy(preset("triangle"), RobotParams(), **options)


def test_unknown_option_is_a_type_error():
    with pytest.raises(TypeError, match="speed"):
        NavigationFunctionPolicy(preset("triangle"), RobotParams(), speed=2)


def test_for_env_sets_the_ridge_hysteresis_with_noise():
    noisy = leader_follower_v0.parallel_env(pose_noise=0.005)
    assert NavigationFunctionPolicy.for_env(noisy).options.ridge_delta == 0.05
    assert NavigationFunctionPolicy.for_env(leader_follower_v0.parallel_env()).options.ridge_delta == 0.0
    assert NavigationFunctionPolicy.for_env(leader_follower_v0.env()).agents == ["follower_1", "follower_2"]


def test_reset_forgets_the_active_function():
    env = leader_follower_v0.parallel_env(init="paper_inside", robot=PAPER)
    policy = NavigationFunctionPolicy.for_env(env)
    obs, _ = env.reset(seed=0)
    policy(obs)
    assert policy.controllers["follower_2"].active == "inside"
    policy.reset()
    assert policy.controllers["follower_2"].active is None and policy.diagnostics == {}
    assert output_point(0, 0, 0, 0.04) == (0.04, 0.0)
