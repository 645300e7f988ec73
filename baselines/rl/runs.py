"""What a training run is made of, for both backends (SB3 and RLlib): the algorithms'
hyperparameters, the task the command line describes, the versions recorded beside the model,
and the end-of-run evaluation in the pymunk world."""

from __future__ import annotations

import argparse
import importlib.metadata
import platform
from pathlib import Path
from typing import Any

from baselines import NavigationFunctionPolicy, ZeroPolicy, make_policy
from baselines.rl.tasks import DEFAULT_TASK, EVALUATION_DYNAMICS, evaluate
from formation_env.formation import PRESETS

ALGOS = ("ppo", "sac", "residual")


def sb3_algo(algo: str) -> str:
    """The SB3 algorithm of ``--algo``: the residual policy's correction is learned with PPO."""
    return "sac" if algo == "sac" else "ppo"

#: PPO hyperparameters of the default task (per sub-environment: n_steps)
PPO_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "n_steps": 512,
    "batch_size": 256,
    "n_epochs": 10,
    "gamma": 0.98,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
}
#: env copies of a run on :class:`~baselines.rl.vec_env.FollowerVecEnv` (one env object per copy)
N_ENVS = 8
#: env copies of a run on the vector env (:class:`~baselines.rl.vec_env.VectorFollowerVecEnv`)
VECTOR_N_ENVS = 256
#: PPO on the vector env: what differs from :data:`PPO_DEFAULTS`. A rollout is 256 envs × 2
#: followers × 64 steps = 32768 samples (4× today's 8192) and 64 steps of 0.05 s = 3.2 s outrun the
#: 2.5 s horizon of γ = 0.98, so GAE still sees whole discounted futures. 4 minibatches of 8192 ×
#: 3 epochs = 12 gradient steps per rollout instead of 320: each gradient is averaged over 32× more
#: samples, so it is far less noisy and takes a 5× larger step (1.5e-3) without leaving the clip
#: region. Fewer, larger updates are what makes PPO fast on one torch thread (the updates are ~70 %
#: of its time on FollowerVecEnv); on 300k samples of the default task it reaches a lower error than
#: the FollowerVecEnv defaults (benchmarks/RESULTS.md, train_throughput).
PPO_VECTOR_DEFAULTS: dict[str, Any] = {"learning_rate": 1.5e-3, "n_steps": 64, "batch_size": 8192, "n_epochs": 3}
#: PPO for ``--algo residual``: what differs again. The residual starts at the navigation function
#: with its feedforward, already far better than NF on every moving-leader cell; PPO's exploration
#: noise and large steps then drift the learned term away from that start on average (measured: with
#: the log std at -1 and 1.5e-3 the evaluation error rose 16-28 % in 1M steps, at -2 by 5 %, at -2.5
#: and 5e-4 by 0.4-1.7 %; ``baselines/trained/README.md``), so the residual learns with small noise
#: and steps.
RESIDUAL_DEFAULTS: dict[str, Any] = {"learning_rate": 5e-4}
#: the initial log std of the normalised actions: PPO's, and the residual's (see above)
LOG_STD_INIT = -1.0
RESIDUAL_LOG_STD_INIT = -2.5
#: SAC hyperparameters of the default task
SAC_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 300_000,
    "learning_starts": 5_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 2,
}
#: VecNormalize's clip of the normalised reward (SB3's default is 10)
REWARD_CLIP = 100.0

#: arguments that override a hyperparameter of the algorithm (argparse dest -> SB3 keyword)
HYPER_ARGS = {
    "lr": "learning_rate",
    "n_steps": "n_steps",
    "batch_size": "batch_size",
    "n_epochs": "n_epochs",
    "gamma": "gamma",
    "gae_lambda": "gae_lambda",
    "ent_coef": "ent_coef",
    "clip_range": "clip_range",
    "target_kl": "target_kl",
}
PPO_ONLY = {"n_steps", "n_epochs", "gae_lambda", "clip_range", "target_kl"}


def task_from_args(args: argparse.Namespace):
    """The :class:`~baselines.rl.tasks.Task` the arguments describe (unset reward weights: those of
    :data:`~baselines.rl.tasks.DEFAULT_TASK`)."""

    if args.formation == "general":
        from baselines.rl.general import GeneralTask  # noqa: PLC0415 (general needs SB3, the rl extra)

        extra = {name: getattr(args, name) for name in ("error_scale", "effort_weight", "collision_penalty")
                 if getattr(args, name, None) is not None}
        return GeneralTask(seed=args.seed, n_random=getattr(args, "random_formations", 3),
                           max_cycles=args.max_cycles, leaders=getattr(args, "leader_mix", "default"), **extra)
    if getattr(args, "leader_mix", "default") != "default":
        raise ValueError(f"--leader-mix {args.leader_mix} needs --formation general (the task of one preset "
                         "takes --leader)")
    reward = {
        name: getattr(args, name)
        for name in ("error_scale", "effort_weight", "collision_penalty")
        if getattr(args, name, None) is not None
    }
    return DEFAULT_TASK.replace(
        formation=args.formation,
        leader=args.leader,
        init=args.init,
        dynamics=args.dynamics,
        max_cycles=args.max_cycles,
        **reward,
    )


def use_vector(args: argparse.Namespace) -> bool:
    """Whether an SB3 run trains on the vector env: ``--vector``/``--no-vector`` if given, else when
    the task's world is kinematic; ``ValueError`` for ``--vector`` with another world."""
    vector = getattr(args, "vector", None)
    dynamics = getattr(args, "dynamics", DEFAULT_TASK.dynamics)
    needs_vector = getattr(args, "formation", None) == "general" or getattr(args, "algo", None) == "residual"
    if needs_vector:
        if vector is False or dynamics != "kinematic" or getattr(args, "backend", "sb3") != "sb3":
            raise ValueError("--formation general and --algo residual train on the vector env: they need "
                             "--dynamics kinematic, --vector and --backend sb3")
        return True
    if vector is None:
        return getattr(args, "backend", "sb3") == "sb3" and dynamics == "kinematic"
    if vector and dynamics != "kinematic":
        raise ValueError(f"--vector needs --dynamics kinematic (the vector env's world), got {dynamics!r}")
    return bool(vector)


def resolve_n_envs(args: argparse.Namespace) -> int:
    """``--n-envs``, or its default: :data:`VECTOR_N_ENVS` on the vector env, else :data:`N_ENVS`
    (stored back into ``args``)."""
    if getattr(args, "n_envs", None) is None:
        args.n_envs = VECTOR_N_ENVS if use_vector(args) else N_ENVS
    return args.n_envs


def hyperparameters(args: argparse.Namespace) -> dict[str, Any]:
    """SB3 keyword arguments of the algorithm (defaults — those of the vector env for PPO on it —
    then the options given)."""
    ppo = sb3_algo(args.algo) == "ppo"
    params = dict(PPO_DEFAULTS if ppo else SAC_DEFAULTS)
    if ppo and use_vector(args):
        params.update(PPO_VECTOR_DEFAULTS)
    if args.algo == "residual":
        params.update(RESIDUAL_DEFAULTS)
    for dest, key in HYPER_ARGS.items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        if not ppo and dest in PPO_ONLY:
            raise ValueError(f"--{dest.replace('_', '-')} is a PPO option")
        params[key] = value
    net = [int(x) for x in str(args.net).split(",") if x.strip()]
    if not net or min(net) < 1:
        raise ValueError(f"--net must list positive layer sizes, got {args.net!r}")
    if ppo:
        params["policy_kwargs"] = {"net_arch": {"pi": net, "vf": net}, "log_std_init": log_std_init(args)}
    else:
        params["policy_kwargs"] = {"net_arch": net}
    return params


def log_std_init(args: argparse.Namespace) -> float:
    """``--log-std-init``, or its default: :data:`RESIDUAL_LOG_STD_INIT` for ``--algo residual``,
    else :data:`LOG_STD_INIT`."""
    given = getattr(args, "log_std_init", None)
    if given is not None:
        return float(given)
    return RESIDUAL_LOG_STD_INIT if getattr(args, "algo", "ppo") == "residual" else LOG_STD_INIT


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("formation-env", "torch", "stable-baselines3", "numpy", "gymnasium", "pettingzoo", "pymunk"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def evaluate_run(npz: str | Path, task, episodes: int, seed: int = 10_000) -> dict[str, Any]:
    """Mean local error (m), final error and collisions of the exported policy, the
    navigation-function baseline and the zero policy on the same ``episodes`` episodes of
    ``task`` in the pymunk world (:data:`~baselines.rl.tasks.EVALUATION_DYNAMICS`), whatever
    world it was trained in."""

    task = task.replace(dynamics=EVALUATION_DYNAMICS)
    env = task.make_env()
    out = {}
    for name, policy in (
        ("learned", make_policy(str(npz), env)),
        ("nf", NavigationFunctionPolicy.for_env(env)),
        ("zero", ZeroPolicy.for_env(env)),
    ):
        ev = evaluate(policy, task, episodes, seed=seed, env=env)
        out[name] = {
            "mean_local_error": ev.mean_local_error,
            "final_local_error": ev.final_local_error,
            "collisions": ev.collisions,
            "mean_return": ev.mean_return,
            "episodes": ev.per_episode,
        }
    env.close()
    return out


def evaluate_general(npz: str | Path, episodes: int, max_cycles: int = 600, seed: int = 10_000) -> dict[str, Any]:
    """:func:`evaluate_run` on the default task of every preset (pymunk world): ``{preset: results}``."""
    return {name: evaluate_run(npz, DEFAULT_TASK.replace(formation=name, max_cycles=max_cycles), episodes, seed)
            for name in PRESETS.names()}
