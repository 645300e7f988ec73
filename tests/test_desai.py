"""Desai's conventional laws: where they are singular, where they are ambiguous, what feed-forward buys."""

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from baselines import SeparationBearingPolicy, SeparationSeparationPolicy, make_policy
from baselines.desai import ll_determinant, reference_velocity, separation_separation
from formation_env import PRESETS, RobotParams, leader_follower_v0
from formation_env.apps.laws import run_laws
from formation_env.apps.rollout import run_episode
from formation_env.apps.scenarios import SCENARIOS, scenario
from formation_env.geometry import output_point, unicycle_arc

IDEAL = RobotParams.ideal()
coord = st.floats(-2, 2)


@given(coord, coord, coord, coord, st.floats(-3, 3), st.floats(0.01, 0.1))
def test_ll_determinant_vanishes_exactly_on_the_line_through_the_references(ax, ay, bx, by, t, d):
    assume(math.hypot(bx - ax, by - ay) > 0.1 and abs(t) > 0.05 and abs(t - 1) > 0.05)
    p = (ax + t * (bx - ax), ay + t * (by - ay))
    assert ll_determinant(p, (ax, ay), (bx, by), d) == pytest.approx(0.0, abs=1e-9)
    # seen from p (follower frame = world here): the law's own determinant agrees
    parents = [(ax - p[0], ay - p[1], 1.0, 0.0), (bx - p[0], by - p[1], 1.0, 0.0)]
    _, det = separation_separation(*parents, 0.5, 0.5, 3.0, d)
    assert det == pytest.approx(0.0, abs=1e-9)
    # off the line it is not zero, and it changes sign across the line
    nx, ny = -(by - ay), bx - ax
    side = [ll_determinant((p[0] + s * 0.01 * nx, p[1] + s * 0.01 * ny), (ax, ay), (bx, by), d) for s in (-1, 1)]
    assert side[0] * side[1] < 0


@given(st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5), st.floats(-5, 5), st.booleans())
def test_reference_velocity_is_the_motion_of_the_reference_point(phi, v, w, is_leader):
    d = 0.04
    dt = 1e-6
    x1, y1, t1 = unicycle_arc(0.0, 0.0, phi, v, w, dt)
    p0 = (0.0, 0.0) if is_leader else output_point(0.0, 0.0, phi, d)
    p1 = (x1, y1) if is_leader else output_point(x1, y1, t1, d)
    expected = ((p1[0] - p0[0]) / dt, (p1[1] - p0[1]) / dt)
    got = reference_velocity((0.0, 0.0, math.cos(phi), math.sin(phi)), (v, w), is_leader, d)
    assert got == pytest.approx(expected, abs=1e-4)


def test_mirror_start_l_l_settles_on_the_mirror_image_while_nf_reaches_the_goal():
    sc = scenario("mirror")
    results = {}
    for name in ("nf", "ll"):
        env = sc.make_env(leader="stop", robot=IDEAL, dynamics="kinematic")
        results[name] = run_episode(env, make_policy(name, env), seed=0)
    assert results["nf"].final_error < 1e-4
    ll = results["ll"]
    assert ll.final_error == pytest.approx(math.sqrt(3) * 0.5, abs=1e-3)  # the mirror image, 0.866 m away
    assert not ll.collided
    # both of l-l's distances are right: it cannot tell the formation from its mirror image
    poses = ll.record.poses[-1]
    p2 = output_point(*poses[2], IDEAL.d)
    p1 = output_point(*poses[1], IDEAL.d)
    assert math.dist(p2, poses[0][:2]) == pytest.approx(0.5, abs=1e-6)
    assert math.dist(p2, p1) == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("dynamics", ["kinematic", "pymunk"])
def test_privileged_feed_forward_gives_l_psi_zero_steady_error_behind_a_straight_leader(dynamics):
    errors = {}
    for feedforward in ("none", "privileged"):
        env = leader_follower_v0.parallel_env(
            leader="straight", init="random", robot=IDEAL, dynamics=dynamics, max_cycles=800
        )
        policy = SeparationBearingPolicy.for_env(env, feedforward=feedforward)
        errors[feedforward] = run_episode(env, policy, seed=1).record.local_error[-1]
    assert errors["privileged"].max() < 1e-6
    assert errors["none"].min() > 0.01  # without it the moving leader leaves a steady error


def test_near_the_singular_line_commands_blow_up_but_actions_stay_physical():
    env = scenario("near_line").make_env(robot=IDEAL, dynamics="kinematic", max_cycles=5)
    policy = SeparationSeparationPolicy.for_env(env)
    obs, infos = env.reset(seed=0)
    policy.reset()
    actions = policy(obs, infos)
    diag = policy.diagnostics["follower_2"]
    assert abs(diag.det) < 2e-3 and diag.law == "l-l"
    assert abs(diag.commanded[1]) > 100.0  # rad/s: unbounded near the singularity
    assert diag.peak_commanded_omega == abs(diag.commanded[1])
    high = env.action_space("follower_2").high
    assert np.all(np.abs(actions["follower_2"]) <= high + 1e-6)
    assert diag.saturation < 0.1


def test_privileged_policies_need_infos_and_say_so():
    env = leader_follower_v0.parallel_env()
    policy = SeparationSeparationPolicy.for_env(env, feedforward="privileged")
    obs, infos = env.reset(seed=0)
    with pytest.raises(ValueError, match="infos"):
        policy(obs)
    assert policy.privileged and "privileged" in policy.label
    assert not SeparationSeparationPolicy.for_env(env).privileged
    with pytest.raises(ValueError, match="feedforward"):
        SeparationBearingPolicy.for_env(env, feedforward="oracle")
    with pytest.raises(ValueError, match="a_l"):
        SeparationBearingPolicy.for_env(env, a_l=0.0)


def test_parent_velocities_in_infos_are_the_parents_actual_motion():
    env = leader_follower_v0.parallel_env(formation="diamond", leader="circle", robot=IDEAL)
    env.reset(seed=0)
    *_, infos = env.step({a: np.array([0.1, 0.3], np.float32) for a in env.agents})
    state = env.state().reshape(4, 6)
    assert np.array(infos["follower_1"]["parent_velocities"]) == pytest.approx(np.array([[0.1, 0.1], [0.0, 0.0]]))
    assert infos["follower_1"]["parent_mask"] == (True, False) and infos["follower_3"]["parent_mask"] == (True, True)
    expected = np.array([[state[1, 4], state[1, 5]], [state[2, 4], state[2, 5]]])
    assert np.array(infos["follower_3"]["parent_velocities"]) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("formation", PRESETS)
def test_separation_separation_serves_every_preset(formation):
    env = leader_follower_v0.parallel_env(formation=formation, init="random", leader="stop", robot=IDEAL,
                                          dynamics="kinematic", max_cycles=800, terminate_on_collision=False)
    result = run_episode(env, SeparationSeparationPolicy.for_env(env), seed=2)
    assert result.steps == 800 and np.isfinite(result.record.local_error).all()


def test_compare_laws_writes_a_table_with_every_policy_and_scenario_and_the_figures(tmp_path):
    report = run_laws(tmp_path, dynamics=("kinematic",), steps=60, progress=False)
    table = (tmp_path / "laws_table.md").read_text()
    for name in ("mirror", "near_line", "column_on_line"):
        assert name in table and (tmp_path / f"laws_{name}_kinematic.png").exists()
    assert len(report.rows) == 9
    assert {r.policy for r in report.rows} == {"navigation function", "l-l", "l-l + privileged feed-forward"}
    assert "privileged" in table
    csv_lines = (tmp_path / "laws_table.csv").read_text().splitlines()
    assert len(csv_lines) == 10 and csv_lines[0].startswith("scenario,dynamics,policy")
    near = [r for r in report.rows if r.scenario == "near_line" and r.policy == "l-l"][0]
    nf = [r for r in report.rows if r.scenario == "near_line" and r.policy == "navigation function"][0]
    assert near.peak_commanded_omega > 10 * nf.peak_commanded_omega


def test_the_scenario_library_knows_its_scenarios():
    assert {"paper_outside", "paper_inside", "mirror", "near_line", "column_on_line"} <= set(SCENARIOS)
    with pytest.raises(ValueError, match="known"):
        scenario("nowhere")
    env = scenario("column_on_line").make_env()
    assert env.unwrapped.spec.formation.parents(2) == (0, 1)
