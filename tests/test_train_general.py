"""The shipped plain formation-general PPO policy (``baselines/trained/ppo_general.npz``): how it
was made, that it serves every formation, and that ``compare`` loads it by name and by path."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import baselines
from baselines import NumpyMLPPolicy, make_policy
from baselines.policy_file import read_policy_arrays
from formation_env import leader_follower_v0
from formation_env.formation import PRESETS

PATH = baselines.SHIPPED_PPO_GENERAL


def test_the_shipped_plain_policy_records_how_it_was_made():
    arrays = read_policy_arrays(PATH)
    meta = json.loads(str(arrays["meta_json"]))
    command = meta["config"]["command"]
    assert command.startswith("formation-env train") and "--algo ppo" in command
    assert "--formation general" in command and "--norm-reward" in command and "--seed" in command
    assert meta["config"]["torch_threads"] == 1 and meta["config"]["versions"]["stable-baselines3"]
    assert json.loads(str(arrays["env_json"]))["formation"] == "general"
    config = json.loads((PATH.parent / "ppo_general.config.json").read_text())
    assert config["command"] == command
    evaluation = json.loads((PATH.parent / "ppo_general.evaluation.json").read_text())
    cells = evaluation["compare_episodes"]  # "formation/leader/start" -> policy -> episodes
    assert len(cells) == 56 and all({"nf", "ppo_general"} <= set(by_policy) for by_policy in cells.values())


@pytest.mark.parametrize("formation", PRESETS.names())
def test_the_registered_plain_policy_serves_every_preset_and_equals_its_file(formation):
    env = leader_follower_v0.parallel_env(formation=formation, leader="circle", dynamics="kinematic", max_cycles=30)
    by_name, by_path = make_policy("ppo_general", env), make_policy(str(PATH), env)
    assert isinstance(by_name, NumpyMLPPolicy)
    obs, _ = env.reset(seed=3)
    by_name.reset(seed=3)
    by_path.reset(seed=3)
    while env.agents:
        a, b = by_name(obs), by_path(obs)
        assert set(a) == set(env.agents)
        for agent in a:
            assert a[agent].tobytes() == b[agent].tobytes() and env.action_space(agent).contains(a[agent])
        obs, *_ = env.step(a)


def test_compare_loads_the_plain_policy_by_label_and_path(tmp_path):
    from formation_env.apps.cli import main

    out = tmp_path / "c"
    argv = ["compare", "--suite", "quick", "--policy", "nf", "--policy", f"ppo_general={PATH}",
            "--policy", "registered=ppo_general", "--no-plots", "--quiet", "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    rows = list(csv.DictReader((out / "compare_episodes.csv").open()))
    mine = [float(r["mean_error"]) for r in rows if r["policy"] == "ppo_general"]
    registered = [float(r["mean_error"]) for r in rows if r["policy"] == "registered"]
    assert mine and mine == registered and all(np.isfinite(mine))
