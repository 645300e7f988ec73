"""``formation-env train --backend rllib``: learn the shared follower policy with RLlib (extra ``ray``).

RLlib's PPO on its current API stack (RLModule, Learner, EnvRunner, ConnectorV2)
trains one module, :data:`MODULE_ID`, that every follower maps to (parameter
sharing, as the stable-baselines3 backend does). The env is a task of
:mod:`baselines.rl.tasks` (the same options as ``formation-env train``: formation,
leader, start, dynamics, episode length, reward weights), one
``leader_follower_v0`` parallel env per RLlib sub-environment, through
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``. Sampling runs on
``--num-env-runners`` Ray actors (0: in this process), each with
``--envs-per-runner`` copies of the env; the learner runs in this process.

Steps count follower-steps, as in the SB3 backend (``count_steps_by="agent_steps"``):
one update uses ``n_steps × n_envs × followers`` of them (8192 by default, the same
rollout size as the SB3 backend's PPO) and ``--timesteps`` is reached in whole
updates. Hyperparameters map from :data:`baselines.rl.runs.PPO_DEFAULTS` (and the
same options) to RLlib's names (:data:`RLLIB_NAMES`); the value loss is not clipped
(``vf_clip_param = inf``), as in SB3. Rewards and observations are not normalised
(RLlib has no VecNormalize); ``--history`` > 1, ``--norm-obs`` and SAC are refused.
Actions are RLlib's normalised ``[−1, 1]`` actions, mapped to ``(v, ω)`` by the
action space's bounds and clipped, which is what the exported
:class:`baselines.learned.NumpyMLPPolicy` does too.

The output directory ``--out`` (default ``runs/rllib_ppo_<formation>_<seed>``) gets
``config.json`` (arguments, RLlib settings, task, versions, where it ran, then the
results), ``progress.csv`` (one row per training iteration), ``checkpoint/``
(``Algorithm.from_checkpoint``), ``checkpoints/iter_<n>`` every ``--checkpoint-every``
timesteps, ``policy.npz`` (the deterministic actor, run by
:class:`~baselines.learned.NumpyMLPPolicy` without torch or Ray) and, with
``--eval-episodes``, ``evaluation.json`` against the navigation-function baseline.

Ray: ``--address`` as for ``ray.init`` (default: Ray's own choice, i.e. the cluster in
``RAY_ADDRESS`` or a new local instance; ``ray://host:10001`` for the Ray Client).
A Ray session that is already initialised in the process is used and left running.
RLlib's sampling is parallel, so runs with the same seed are close but not
bit-identical. This module imports Ray and torch only inside its functions.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from baselines.learned import NumpyMLPPolicy
from baselines.policy_file import mlp_arrays
from baselines.rl.export import FORMAT, FORMAT_VERSION, write_policy_npz
from baselines.rl.runs import N_ENVS, PPO_DEFAULTS, evaluate_run, hyperparameters, task_from_args, versions
from baselines.rl.tasks import Task

#: the one RLModule every follower maps to
MODULE_ID = "follower"
#: registered env name
ENV_NAME = "formation_env_leader_follower_v0"
#: default number of EnvRunner actors
DEFAULT_ENV_RUNNERS = 2
#: SB3 PPO names of :data:`baselines.rl.runs.PPO_DEFAULTS` -> ``PPOConfig.training`` keywords
RLLIB_NAMES = {
    "learning_rate": "lr",
    "batch_size": "minibatch_size",
    "n_epochs": "num_epochs",
    "gamma": "gamma",
    "gae_lambda": "lambda_",
    "clip_range": "clip_param",
    "ent_coef": "entropy_coeff",
    "vf_coef": "vf_loss_coeff",
    "max_grad_norm": "grad_clip",
}
INSTALL_HINT = "pip install 'formation-env[ray]'"


def add_rllib_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the RLlib backend (the task and PPO options are ``formation-env train``'s)."""
    g = parser.add_argument_group("RLlib backend (--backend rllib, extra 'ray')")
    g.add_argument("--num-env-runners", type=int, default=DEFAULT_ENV_RUNNERS,
                   help=f"RLlib EnvRunner actors sampling in parallel (default {DEFAULT_ENV_RUNNERS}; "
                        "0: sample in this process)")
    g.add_argument("--envs-per-runner", type=int, default=None,
                   help="env copies per EnvRunner (default: --n-envs spread over the runners)")
    g.add_argument("--address", default=None,
                   help="Ray cluster to run on, as for ray.init: 'auto', host:port or ray://host:10001 "
                        "(default: RAY_ADDRESS, else a new local Ray instance)")


# --- the pieces -----------------------------------------------------------------------------------
def _require_ray():
    try:
        import ray
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except ImportError as err:
        raise ImportError(f"the rllib backend needs Ray RLlib ({err}); install the 'ray' extra: {INSTALL_HINT}"
                          ) from None
    try:
        import torch  # noqa: F401
    except ImportError as err:
        raise ImportError(f"the rllib backend needs torch ({err}): install torch==2.13.0 (the CPU build) and the "
                          "'rl' extra") from None
    return ray


def make_rllib_env(env_config: dict[str, Any]):
    """RLlib's env creator: ``env_config["task"]`` (the fields of a :class:`~baselines.rl.tasks.Task`)
    as a ``ParallelPettingZooEnv``."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    return ParallelPettingZooEnv(Task(**dict(env_config["task"])).make_env())


def rllib_hyperparameters(params: dict[str, Any], rollout: int, timesteps: int,
                          lr_schedule: str = "constant") -> dict[str, Any]:
    """``PPOConfig.training`` keywords from SB3-named PPO ``params`` (see :data:`RLLIB_NAMES`);
    ``rollout`` follower-steps per update."""
    out: dict[str, Any] = {"train_batch_size_per_learner": int(rollout), "vf_clip_param": math.inf,
                           "grad_clip_by": "global_norm", "use_kl_loss": False}
    for key, value in params.items():
        if key in RLLIB_NAMES:
            out[RLLIB_NAMES[key]] = value
    if out["minibatch_size"] > rollout:
        raise ValueError(f"--batch-size {out['minibatch_size']} is larger than one rollout ({rollout} steps)")
    if lr_schedule == "linear":
        out["lr"] = [[0, float(out["lr"])], [int(timesteps), 0.0]]
    return out


def build_config(task, *, seed: int = 0, num_env_runners: int = DEFAULT_ENV_RUNNERS, envs_per_runner: int = 1,
                 training: dict[str, Any], net: tuple[int, ...] = (64, 64), activation: str = "tanh"):
    """The ``PPOConfig`` of a run: new API stack, the task's env, every follower mapped to
    :data:`MODULE_ID`, separate actor and critic MLPs of sizes ``net``."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_rllib_env)
    model = DefaultModelConfig(fcnet_hiddens=list(net), fcnet_activation=activation, vf_share_layers=False)
    return (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .framework("torch")
        .environment(ENV_NAME, env_config={"task": dataclasses.asdict(task)}, normalize_actions=True,
                     clip_actions=False)
        .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=envs_per_runner,
                     num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies={MODULE_ID}, policy_mapping_fn=_to_shared_module, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={MODULE_ID: RLModuleSpec(model_config=model)}))
        .training(**training)
        .debugging(seed=seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=20)
    )


def _to_shared_module(agent_id, episode=None, **kwargs) -> str:
    """Every follower maps to the one shared module (parameter sharing)."""
    return MODULE_ID


def _agent_steps(result: dict[str, Any]) -> int:
    """Follower-steps sampled so far, from a training result."""
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_AGENT_STEPS_SAMPLED_LIFETIME

    for where in (result, result.get(ENV_RUNNER_RESULTS, {})):
        value = where.get(NUM_AGENT_STEPS_SAMPLED_LIFETIME)
        if isinstance(value, dict):
            return int(sum(value.values()))
        if value is not None:
            return int(value)
    return 0


def _row(result: dict[str, Any], iteration: int, steps: int, elapsed: float) -> dict[str, Any]:
    """One ``progress.csv`` row: returns (per episode: summed over followers; per follower), losses."""
    env = result.get("env_runners", {})
    learner = result.get("learners", {}).get(MODULE_ID, {})
    agent_returns = [v for v in (env.get("agent_episode_returns_mean", {}) or {}).values() if v is not None]

    def num(value: Any) -> float:
        try:
            return float(value)
        except (TypeError, ValueError):
            return math.nan

    return {
        "iteration": iteration,
        "timesteps": steps,
        "seconds": elapsed,
        "episodes": num(env.get("num_episodes_lifetime")),
        "episode_return_mean": num(env.get("episode_return_mean")),
        "follower_return_mean": num(np.mean(agent_returns)) if agent_returns else math.nan,
        "episode_len_mean": num(env.get("episode_len_mean")),
        "policy_loss": num(learner.get("policy_loss")),
        "vf_loss": num(learner.get("vf_loss")),
        "entropy": num(learner.get("entropy")),
        "mean_kl": num(learner.get("mean_kl_loss")),
    }


# --- export ---------------------------------------------------------------------------------------
def _linear_layers(module: Any) -> tuple[list[tuple[np.ndarray, np.ndarray]], set[str]]:
    from torch import nn

    names = {nn.Tanh: "tanh", nn.ReLU: "relu", nn.ELU: "elu", nn.SiLU: "silu"}
    layers, acts = [], set()
    for m in module.modules():
        if isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float32)
            b = (m.bias.detach().cpu().numpy() if m.bias is not None else np.zeros(w.shape[0])).astype(np.float32)
            layers.append((w, b))
        elif type(m) in names:
            acts.add(names[type(m)])
        elif type(m) is nn.ELU:
            raise ValueError("only ELU with alpha = 1 is supported")
    return layers, acts


def actor_arrays(module: Any, action_dim: int) -> dict[str, Any]:
    """The deterministic actor of RLlib's default PPO torch module (separate actor encoder, Gaussian
    head ``[mean, log_std]``) in the layout of :mod:`baselines.rl.export`: hidden layers, then the
    mean rows of the head; output ``clip`` (normalised action in ``[−1, 1]``)."""
    encoder = getattr(module.encoder, "actor_encoder", None)
    if encoder is None:
        raise ValueError("only a module with a separate actor encoder (vf_share_layers=False) can be exported")
    hidden, acts = _linear_layers(encoder)
    head, head_acts = _linear_layers(module.pi)
    if len(head) != 1 or head_acts:
        raise ValueError("only a single linear policy head can be exported")
    w, b = head[0]
    if w.shape[0] not in (action_dim, 2 * action_dim):
        raise ValueError(f"the policy head has {w.shape[0]} outputs for {action_dim} actions")
    if len(acts) > 1:
        raise ValueError(f"the hidden layers mix activations {sorted(acts)}")
    layers = hidden + [(w[:action_dim].copy(), b[:action_dim].copy())]
    return mlp_arrays(layers, activation=acts.pop() if acts else "tanh")


def export_rllib_policy(module: Any, path: str | Path, *, action_low: np.ndarray, action_high: np.ndarray,
                        obs_size: int = 16, env_settings: dict[str, Any] | None = None,
                        metadata: dict[str, Any] | None = None) -> Path:
    """Write the shared module's deterministic actor to ``path`` (``.npz``, the format of
    :mod:`baselines.rl.export`, read by :class:`baselines.learned.NumpyMLPPolicy`)."""

    arrays = actor_arrays(module, len(np.atleast_1d(action_low)))
    if arrays["W0"].shape[1] != obs_size:
        raise ValueError(f"the policy takes {arrays['W0'].shape[1]} inputs, not {obs_size}")
    arrays.update(
        format=np.str_(FORMAT), format_version=np.int64(FORMAT_VERSION), history=np.int64(1),
        obs_size=np.int64(obs_size), obs_norm=np.int64(0),
        action_low=np.asarray(action_low, dtype=np.float32), action_high=np.asarray(action_high, dtype=np.float32),
        env_json=np.str_(json.dumps(env_settings or {}, sort_keys=True, default=str)),
        meta_json=np.str_(json.dumps(metadata or {}, sort_keys=True, default=str)),
    )
    return write_policy_npz(arrays, path)


def learner_module(algo: Any) -> Any:
    """The shared module with the learner's current weights (the local learner's, or the local
    EnvRunner's after a weight sync)."""
    group = algo.learner_group
    if getattr(group, "is_local", False) and getattr(group, "_learner", None) is not None:
        return group._learner.module[MODULE_ID]
    algo.env_runner_group.sync_weights(from_worker_or_learner_group=group, inference_only=True)
    return algo.get_module(MODULE_ID)


def export_error(module: Any, npz: str | Path, obs_size: int, samples: int = 64, seed: int = 0) -> float:
    """Largest difference between the module's clipped deterministic action (normalised) and the
    exported policy's on ``samples`` random observations: the export is exact to float32 rounding."""
    import torch

    policy = NumpyMLPPolicy.load(npz)
    obs = np.random.default_rng(seed).normal(0.0, 0.5, size=(samples, obs_size)).astype(np.float32)
    with torch.no_grad():
        out = module.forward_inference({"obs": torch.from_numpy(obs)})
    mean = out["action_dist_inputs"].numpy()[:, : policy.action_low.size]
    return float(np.max(np.abs(np.clip(mean, -1.0, 1.0) - policy.normalised_actions(obs))))


# --- training -------------------------------------------------------------------------------------
def train_rllib(
    task,
    *,
    timesteps: int = 1_000_000,
    seed: int = 0,
    num_env_runners: int = DEFAULT_ENV_RUNNERS,
    envs_per_runner: int | None = None,
    n_envs: int = 8,
    address: str | None = None,
    params: dict[str, Any] | None = None,
    lr_schedule: str = "constant",
    net: tuple[int, ...] = (64, 64),
    out: str | Path | None = None,
    checkpoint_every: int | None = None,
    eval_episodes: int = 0,
    quiet: bool = True,
    arguments: dict[str, Any] | None = None,
    ray_init: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train the shared follower module with RLlib PPO on ``task`` for at least ``timesteps``
    follower-steps; write ``out`` (if given) and return the results: ``iterations``,
    ``timesteps``, ``learn_seconds``, ``timesteps_per_second``, ``episode_return_mean`` and
    ``follower_return_mean`` of the last iteration, ``history`` (one row per iteration), where it
    ran, and the paths written. ``params``: SB3-named PPO hyperparameters (default
    :data:`baselines.rl.runs.PPO_DEFAULTS`); ``n_steps × n_envs × followers`` follower-steps per
    update. ``ray_init``: extra ``ray.init`` keywords if Ray is started here."""
    ray = _require_ray()
    import torch

    for name, value, minimum in (("timesteps", timesteps, 1), ("num_env_runners", num_env_runners, 0),
                                 ("n_envs", n_envs, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{name} must be an integer ≥ {minimum}, got {value!r}")
    params = {**PPO_DEFAULTS, **(params or {})}
    probe = task.make_env()
    followers = list(probe.possible_agents)
    space = probe.action_space(followers[0])
    obs_size = int(np.prod(probe.observation_space(followers[0]).shape))
    probe.close()
    if envs_per_runner is None:
        envs_per_runner = max(1, math.ceil(n_envs / max(1, num_env_runners)))
    if envs_per_runner < 1:
        raise ValueError(f"envs_per_runner must be ≥ 1, got {envs_per_runner}")
    rollout = int(params["n_steps"]) * n_envs * len(followers)
    training = rllib_hyperparameters(params, rollout, timesteps, lr_schedule)

    torch.set_num_threads(1)
    owned = False
    if not ray.is_initialized():
        kwargs = {"logging_level": "warning", **(ray_init or {})}
        if not (address or "").startswith("ray://"):
            kwargs.setdefault("include_dashboard", False)
        try:
            ray.init(address=address, **kwargs)
        except ConnectionError as err:
            raise ValueError(f"cannot connect to Ray at {address!r}: {err}") from None
        owned = True
    algo = None
    try:
        resources = ray.cluster_resources()
        where = {"address": address or "default", "cluster": ray.get_runtime_context().gcs_address,
                 "cpus": float(resources.get("CPU", 0.0)),
                 "nodes": sum(1 for n in ray.nodes() if n.get("Alive")), "ray": ray.__version__}
        config = build_config(task, seed=seed, num_env_runners=num_env_runners, envs_per_runner=envs_per_runner,
                              training=training, net=tuple(net))
        algo = config.build_algo()
        out_dir = Path(out) if out is not None else None
        settings: dict[str, Any] = {
            "backend": "rllib", "algo": "ppo", "api_stack": "new (RLModule, Learner, EnvRunner, ConnectorV2)",
            "arguments": arguments or {}, "module": MODULE_ID, "followers": followers,
            "policy_mapping": {a: MODULE_ID for a in followers}, "net": list(net), "sb3_hyperparameters": params,
            "rllib_training": training, "num_env_runners": num_env_runners, "envs_per_runner": envs_per_runner,
            "rollout_follower_steps": rollout, "task": task.to_dict(), "where": where, "versions": versions(),
            "torch_threads": 1, "seed": seed,
        }
        settings["versions"]["ray"] = ray.__version__
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "config.json").write_text(json.dumps(settings, indent=2, default=str) + "\n", encoding="utf-8")
        history: list[dict[str, Any]] = []
        t0 = time.perf_counter()
        steps, iteration, next_checkpoint = 0, 0, checkpoint_every or math.inf
        while steps < timesteps:
            result = algo.train()
            iteration += 1
            steps = _agent_steps(result)
            row = _row(result, iteration, steps, time.perf_counter() - t0)
            history.append(row)
            if not quiet:
                print(f"iteration {iteration}: {steps} timesteps, episode return {row['episode_return_mean']:.2f} "
                      f"(per follower {row['follower_return_mean']:.2f}), {row['seconds']:.1f} s", flush=True)
            if out_dir is not None and steps >= next_checkpoint:
                algo.save_to_path(str((out_dir / "checkpoints" / f"iter_{iteration}").resolve()))
                next_checkpoint = (steps // checkpoint_every + 1) * checkpoint_every
        learn = time.perf_counter() - t0
        results: dict[str, Any] = {
            "iterations": iteration, "timesteps": steps, "learn_seconds": learn,
            "timesteps_per_second": steps / learn if learn > 0 else math.nan,
            "episode_return_mean": history[-1]["episode_return_mean"],
            "follower_return_mean": history[-1]["follower_return_mean"],
            "history": history, "where": where,
        }
        if out_dir is not None:
            _write_progress(out_dir / "progress.csv", history)
            results["checkpoint"] = str(algo.save_to_path(str((out_dir / "checkpoint").resolve())))
            npz = export_rllib_policy(
                learner_module(algo), out_dir / "policy.npz", action_low=space.low, action_high=space.high,
                obs_size=obs_size, env_settings=task.to_dict(),
                metadata={"config": settings, "timesteps": steps, "backend": "rllib"},
            )
            results["policy"] = str(npz)
            results["export_max_error"] = export_error(learner_module(algo), npz, obs_size)
            if eval_episodes:

                results["evaluation"] = evaluate_run(npz, task, eval_episodes)
                (out_dir / "evaluation.json").write_text(json.dumps(results["evaluation"], indent=2) + "\n",
                                                         encoding="utf-8")
            settings["results"] = {k: v for k, v in results.items() if k != "history"}
            (out_dir / "config.json").write_text(json.dumps(settings, indent=2, default=str) + "\n", encoding="utf-8")
            results["out"] = str(out_dir)
        return results
    finally:
        if algo is not None:
            algo.stop()
        if owned:
            ray.shutdown()


def _write_progress(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# --- command line ---------------------------------------------------------------------------------
def train_rllib_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`train_rllib` for the parsed options of ``formation-env train`` (with
    :func:`add_rllib_arguments`'s); ``ValueError`` for an option the backend does not support."""

    if getattr(args, "algo", "ppo") != "ppo":
        raise ValueError("the rllib backend trains PPO only (--algo ppo)")
    if getattr(args, "history", 1) != 1:
        raise ValueError("the rllib backend does not stack observations (--history 1)")
    if getattr(args, "norm_obs", False):
        raise ValueError("the rllib backend does not normalise observations (drop --norm-obs)")
    if getattr(args, "n_envs", None) is None:
        args.n_envs = N_ENVS
    for name, minimum in (("timesteps", 1), ("n_envs", 1), ("num_env_runners", 0), ("max_cycles", 1),
                          ("eval_episodes", 0), ("checkpoint_every", 1)):
        if getattr(args, name, minimum) < minimum:
            raise ValueError(f"--{name.replace('_', '-')} must be ≥ {minimum}, got {getattr(args, name)}")
    params = hyperparameters(args)
    net = tuple(params.pop("policy_kwargs")["net_arch"]["pi"])
    out = args.out or f"runs/rllib_ppo_{args.formation}_{args.seed}"
    return train_rllib(
        task_from_args(args), timesteps=args.timesteps, seed=args.seed, num_env_runners=args.num_env_runners,
        envs_per_runner=args.envs_per_runner, n_envs=args.n_envs, address=args.address, params=params,
        lr_schedule=getattr(args, "lr_schedule", "constant"), net=net, out=out,
        checkpoint_every=getattr(args, "checkpoint_every", None), eval_episodes=args.eval_episodes,
        quiet=args.quiet, arguments={k: v for k, v in vars(args).items() if k != "func"},
    )


def run_rllib_from_args(args: argparse.Namespace) -> int:
    """``formation-env train --backend rllib``: train, print a summary; exit code 0, or 2 with a
    message (Ray missing, an unsupported option)."""
    try:
        _require_ray()
    except ImportError as err:
        print(f"formation-env train --backend rllib: {err}", file=sys.stderr)
        return 2
    try:
        results = train_rllib_from_args(args)
    except ValueError as err:
        print(f"formation-env train --backend rllib: {err}", file=sys.stderr)
        return 2
    where = results["where"]
    print(f"trained {results['timesteps']} timesteps in {results['iterations']} iterations, "
          f"{results['learn_seconds']:.1f} s ({results['timesteps_per_second']:.0f} timesteps/s) on Ray "
          f"{where['ray']} at {where['cluster']} ({where['nodes']} node(s), {where['cpus']:g} CPUs, "
          f"{args.num_env_runners} env runner(s)); last episode return {results['episode_return_mean']:.2f}, "
          f"per follower {results['follower_return_mean']:.2f}")
    for name, row in (results.get("evaluation") or {}).items():
        print(f"  {name:8s} mean local error {row['mean_local_error']:.4f} m, final {row['final_local_error']:.4f} m, "
              f"collisions {row['collisions']}/{len(row['episodes'])}")
    print(f"wrote {results['policy']}, {results['checkpoint']}, config.json, progress.csv in {results['out']}")
    return 0
