"""The learned policy the project ships: present, small, torch-free, and genuinely trained."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from baselines import SHIPPED_POLICY, make_policy
from baselines.learned import OtherFormationWarning
from formation_env import FormationSpec, leader_follower_v0, preset
from formation_env.apps import compare
from formation_env.formation import PRESETS


def test_the_shipped_policy_is_small_and_documented():
    assert SHIPPED_POLICY.exists() and SHIPPED_POLICY.stat().st_size < 500_000
    folder = SHIPPED_POLICY.parent
    config = json.loads((folder / "ppo_triangle.config.json").read_text())
    assert config["command"].startswith("formation-env train")
    assert "ppo_triangle" in (folder / "README.md").read_text()


def test_the_shipped_policy_runs_without_torch():
    code = (
        "import sys; from baselines import make_policy; from formation_env import leader_follower_v0; "
        "env = leader_follower_v0.parallel_env(); p = make_policy('learned', env); obs, _ = env.reset(seed=0); "
        "a = p(obs); print('torch' in sys.modules, sorted(a))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "False"


def test_its_actions_are_inside_the_action_space():
    env = leader_follower_v0.parallel_env(init="random", leader="random")
    policy = make_policy("learned", env)
    obs, _ = env.reset(seed=4)
    policy.reset()
    for _ in range(50):
        actions = policy(obs)
        for agent, a in actions.items():
            assert a.dtype == np.float32 and env.action_space(agent).contains(a)
        obs, *_ = env.step(actions)


def test_it_is_far_better_than_zero_and_random_and_never_collides():
    report = compare.run_compare(["learned", "zero", "random"], suite="default", seeds=1, max_cycles=400,
                                 out_dir=None, workers=2, progress=False, plots=False)
    by_policy = {}
    for episode in report.episodes:
        by_policy.setdefault(episode.policy, []).append(episode.metrics)
    learned = by_policy["learned"]
    mean = {name: np.mean([m["mean_error"] for m in runs]) for name, runs in by_policy.items()}
    assert mean["learned"] < 0.2 * mean["zero"] and mean["learned"] < 0.2 * mean["random"]
    assert not any(m["collided"] for m in learned)
    assert len(learned) == 32  # 8 leader programs × 4 starts


@pytest.mark.parametrize("missing", ["x.npz"])
def test_a_missing_policy_file_is_a_clear_error(tmp_path, missing):
    with pytest.raises(ValueError, match="no learned policy"):
        make_policy(str(tmp_path / missing), leader_follower_v0.parallel_env())


def test_it_performs_alike_in_the_kinematic_training_world_and_in_pymunk():
    """The default task trains in the kinematic world (episodes end at the first contact, so
    pymunk's contact physics never acts in training): a policy must do as well in pymunk."""
    from baselines.learned import NumpyMLPPolicy
    from baselines.rl.tasks import DEFAULT_TASK, EVALUATION_DYNAMICS, evaluate

    assert DEFAULT_TASK.dynamics == "kinematic" and EVALUATION_DYNAMICS == "pymunk"
    errors = {}
    for dynamics in ("kinematic", "pymunk"):
        task = DEFAULT_TASK.replace(dynamics=dynamics, max_cycles=300)
        env = task.make_env()
        assert env.unwrapped.spec.dynamics == dynamics
        ev = evaluate(NumpyMLPPolicy.for_env(env, SHIPPED_POLICY), task, 6, seed=10_000, env=env)
        assert ev.collisions == 0
        errors[dynamics] = ev.mean_local_error
    assert errors["pymunk"] == pytest.approx(errors["kinematic"], rel=0.1), errors


# --- the formation it was trained on ------------------------------------------------------------
OTHER_PRESETS = [name for name in PRESETS if name != "triangle"]


def test_the_shipped_file_records_its_training_formation():
    from baselines.learned import NumpyMLPPolicy

    policy = NumpyMLPPolicy.load(SHIPPED_POLICY)
    assert policy.env_settings["formation"] == "triangle"
    assert policy.trained_formation == preset("triangle")


def test_it_loads_silently_for_the_triangle_by_any_name():
    same = FormationSpec(preset("triangle").followers, name="my_triangle")
    with warnings.catch_warnings():
        warnings.simplefilter("error", OtherFormationWarning)
        make_policy("learned", leader_follower_v0.parallel_env())
        make_policy("learned", leader_follower_v0.parallel_env(formation=same))


@pytest.mark.parametrize("formation", OTHER_PRESETS)
def test_it_is_refused_for_another_formation_naming_both(formation):
    env = leader_follower_v0.parallel_env(formation=formation)
    with pytest.raises(ValueError, match=f"trained on the 'triangle' formation; this env's formation is '{formation}'"):
        make_policy("learned", env)


def test_a_triangle_of_another_size_is_another_formation():
    env = leader_follower_v0.parallel_env(formation=preset("triangle", side=0.7))
    with pytest.raises(ValueError, match="allow_other_formation=True"):
        make_policy("learned", env)


@pytest.mark.parametrize("formation", OTHER_PRESETS)
def test_allow_other_formation_loads_it_with_a_warning_of_our_own(formation):
    env = leader_follower_v0.parallel_env(formation=formation)
    with pytest.warns(OtherFormationWarning, match="trained on the 'triangle'"):
        policy = make_policy("learned", env, allow_other_formation=True)
    obs, _ = env.reset(seed=0)
    assert set(policy(obs)) == set(env.possible_agents)
    with warnings.catch_warnings():  # users can silence exactly this warning
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", OtherFormationWarning)
        make_policy("learned", env, allow_other_formation=True)


@pytest.mark.parametrize("recorded", [None, "hexagon", 3])
def test_a_file_that_records_no_known_formation_warns_that_it_cannot_be_checked(tmp_path, recorded):
    from baselines.learned import NumpyMLPPolicy

    with np.load(SHIPPED_POLICY, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    settings = json.loads(str(arrays["env_json"]))
    settings.pop("formation")
    if recorded is not None:
        settings["formation"] = recorded
    arrays["env_json"] = np.str_(json.dumps(settings))
    path = tmp_path / "p.npz"
    np.savez(path, **arrays)
    with pytest.warns(OtherFormationWarning, match="records no training formation"):
        NumpyMLPPolicy.load(path).bind_env(leader_follower_v0.parallel_env(formation="line"))


def test_the_shipped_files_record_the_command_by_name_not_by_a_path_of_the_training_machine():
    """The recorded ``argv[0]`` is the bare command, so the files say nothing of the machine they came from."""
    config = json.loads((SHIPPED_POLICY.with_name("ppo_triangle.config.json")).read_text())
    assert config["argv"][0] == "formation-env"
    meta = json.loads(str(np.load(SHIPPED_POLICY)["meta_json"]))
    assert "/venv/" not in json.dumps(meta) and "/venv/" not in json.dumps(config)
