"""``formation-env train``: learn a follower policy with stable-baselines3 (extra ``rl``).

One policy drives every follower (parameter sharing) through
:class:`baselines.rl.vec_env.FollowerVecEnv` over a task of
:mod:`baselines.rl.tasks` (default :data:`~baselines.rl.tasks.DEFAULT_TASK`:
triangle, mixed leader programs and starts, kinematic world, 30 s episodes;
the policy is evaluated in pymunk at the end). The
output directory ``--out`` (default ``runs/<algo>_<formation>_<seed>``) gets

================================ ===========================================================
``config.json``                  every argument, the resolved hyperparameters, the task, the
                                 versions, the command line; the results once done
``model.zip``                    the SB3 model (``PPO.load`` / ``SAC.load``)
``vecnormalize.pkl``             normalisation statistics (``--norm-obs``, ``--norm-reward``)
``policy.npz``                   the deterministic actor for :class:`baselines.learned.NumpyMLPPolicy`
``progress.csv``, ``events.*``   SB3's logs (CSV, TensorBoard)
``checkpoints/``                 ``model_<steps>_steps.zip`` every ``--checkpoint-every`` steps
``evaluation.json``              mean local error (m) and collisions of the learned policy and of
                                 the navigation-function baseline on ``--eval-episodes`` episodes
================================ ===========================================================

The default task changes one reward weight of the env: a collision costs 300,
not 10 (:data:`baselines.rl.tasks.DEFAULT_COLLISION_PENALTY`); ``config.json``
lists the weights that differ from the env's defaults. Rewards reach PPO
unscaled unless ``--norm-reward``.

In the kinematic world (the default) the run steps all its env copies at once in
the vector env (:class:`baselines.rl.vec_env.VectorFollowerVecEnv`, ``--vector``);
``--no-vector``, or ``--dynamics pymunk``, keeps one env object per copy
(:class:`baselines.rl.vec_env.FollowerVecEnv`); ``config.json`` records which
(``vector_env``). Defaults (PPO): MLP 128×128 (tanh) for actor and critic, initial
log std −1, γ = 0.98 (a 2.5 s horizon at 0.05 s per step), GAE λ = 0.95, clip 0.2,
learning rate falling linearly to 0; on the vector env 256 env copies (512
sub-environments), 64 steps per sub-environment per rollout, minibatch 8192, 3 epochs,
learning rate 1.5e-3 (why: :data:`baselines.rl.runs.PPO_VECTOR_DEFAULTS`); without it 8
copies (16 sub-environments), 512 steps, minibatch 256, 10 epochs, learning rate 3e-4.

Timesteps count follower-steps: one env step of a triangle copy is two. Runs
with the same ``--seed`` give the same weights (one torch thread, seeded
envs). This module imports torch and SB3 only inside its functions: the
command line builds its parser from :func:`add_arguments`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from baselines.residual import DELTA_MAX, GateOptions
from baselines.rl.export import export_policy, export_residual
from baselines.rl.rllib_train import add_rllib_arguments, run_rllib_from_args
from baselines.rl.runs import (
    ALGOS,
    HYPER_ARGS,
    REWARD_CLIP,
    evaluate_general,
    evaluate_run,
    hyperparameters,
    log_std_init,
    resolve_n_envs,
    task_from_args,
    use_vector,
    versions,
)
from baselines.rl.tasks import DEFAULT_DYNAMICS, EVALUATION_DYNAMICS, LEADER_MIXES
from formation_env.formation import PRESETS
from formation_env.leader_follower_v0 import LeaderFollowerEnv
from formation_env.leaders import LEADERS
from formation_env.starts import INITS
from formation_env.worlds import WORLDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``formation-env train``."""
    parser.description = "Train one shared follower policy with stable-baselines3 (PPO or SAC)."
    g = parser.add_argument_group("task")
    g.add_argument("--formation", default="triangle", choices=[*PRESETS.names(), "general"],
                   help="a preset, or 'general': every preset and --random-formations random ones, each with "
                        "its own robot parameters, noise and latency (baselines.rl.general)")
    g.add_argument("--random-formations", type=int, default=3,
                   help="with --formation general: random valid formations beside the presets (default 3)")
    g.add_argument("--leader", default="mixed", choices=["mixed", *sorted(p for p in LEADERS if p != "external")],
                   help="leader program, or 'mixed' (a program drawn at every reset; default)")
    g.add_argument("--leader-mix", default="default", choices=sorted(LEADER_MIXES),
                   help="with --formation general: the leader programs of the mixture (default: those of the "
                        "default task; fast: also faster circles, arcs and lines up to 0.25 m/s and stop-and-go "
                        "of other rhythms, baselines.rl.tasks.FAST_LEADERS)")
    g.add_argument("--init", default="mixed", choices=["mixed", *INITS.names()],
                   help="start, or 'mixed' (a start drawn at every reset; default)")
    g.add_argument("--dynamics", default=DEFAULT_DYNAMICS, choices=WORLDS.names(),
                   help=f"world to train in (default {DEFAULT_DYNAMICS}: episodes end at the first contact, so "
                        f"pymunk's contact physics would not act; the end-of-run evaluation uses "
                        f"{EVALUATION_DYNAMICS})")
    g.add_argument("--max-cycles", type=int, default=600, help="steps of 0.05 s per episode (default 600 = 30 s)")
    g.add_argument("--error-scale", type=float, default=None, help="reward: error scale in m (default 0.1)")
    g.add_argument("--effort-weight", type=float, default=None, help="reward: effort weight (default 0.01)")
    g.add_argument("--collision-penalty", type=float, default=None,
                   help="reward: collision penalty (default 300; the env's own default is 10)")
    g = parser.add_argument_group("training")
    g.add_argument("--backend", default="sb3", choices=("sb3", "rllib"),
                   help="sb3: stable-baselines3 in this process (extra 'rl'); rllib: Ray RLlib PPO, sampling "
                        "on --num-env-runners Ray actors (extra 'ray')")
    g.add_argument("--algo", default="ppo", choices=ALGOS,
                   help="ppo, sac, or residual: PPO learns a bounded correction of the navigation function "
                        "that vanishes with the parents at rest (baselines.residual)")
    g.add_argument("--delta-max", default=None,
                   help="residual: the correction's bound 'v,omega' in m/s and rad/s (default 0.3,2.5)")
    g.add_argument("--gate-window", type=int, default=None,
                   help="residual: samples of the motion gate's least-squares fit (default 20 = 1 s; its "
                        "threshold follows the window, eq. R3 of docs/residual.md)")
    g.add_argument("--feedforward", action=argparse.BooleanOptionalAction, default=None,
                   help="residual: the gated correction carries the goal's estimated velocity besides the learned "
                        "term (eqs. R6-R8 of docs/residual.md; the default); --no-feedforward: the learned term alone")
    g.add_argument("--timesteps", type=int, default=1_000_000, help="follower-steps to train (default 1M)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--n-envs", type=int, default=None,
                   help="copies of the env; each gives one sub-environment per follower (default 256 on the "
                        "vector env, 8 without)")
    g.add_argument("--vector", action=argparse.BooleanOptionalAction, default=None,
                   help="step the env copies at once in the vector env (leader_follower_v0.vector_env; "
                        "default when --dynamics is kinematic, which it needs); --no-vector: one env per copy")
    g.add_argument("--history", type=int, default=1, help="observations stacked per follower (default 1: none)")
    g.add_argument("--net", default="128,128", help="hidden layer sizes of actor and critic (default 128,128)")
    g.add_argument("--log-std-init", type=float, default=None,
                   help="PPO: initial log std of the normalised actions (default -1; --algo residual -2.5)")
    g.add_argument("--lr", type=float, default=None,
                   help="learning rate (default 3e-4; PPO on the vector env 1.5e-3; --algo residual 5e-4)")
    g.add_argument("--lr-schedule", default="linear", choices=("constant", "linear"),
                   help="learning rate falling linearly to 0 at the end (default), or constant")
    g.add_argument("--n-steps", type=int, default=None,
                   help="PPO: steps per sub-environment per rollout (64 on the vector env, else 512)")
    g.add_argument("--batch-size", type=int, default=None,
                   help="minibatch size (PPO: 8192 on the vector env, else 256; SAC 256)")
    g.add_argument("--n-epochs", type=int, default=None, help="PPO: epochs per rollout (3 on the vector env, else 10)")
    g.add_argument("--gamma", type=float, default=None, help="discount per 0.05 s step (PPO 0.98, SAC 0.99)")
    g.add_argument("--gae-lambda", type=float, default=None, help="PPO: GAE lambda (0.95)")
    g.add_argument("--clip-range", type=float, default=None, help="PPO: clip range (0.2)")
    g.add_argument("--target-kl", type=float, default=None, help="PPO: stop a rollout's epochs past this KL (none)")
    g.add_argument("--ent-coef", type=float, default=None, help="entropy coefficient (PPO 0; SAC: auto)")
    g.add_argument("--norm-obs", action="store_true",
                   help="normalise observations (running statistics, exported to policy.npz)")
    g.add_argument("--norm-reward", action="store_true",
                   help="scale rewards by the running std of the discounted return (default: raw rewards)")
    g.add_argument("--checkpoint-every", type=int, default=100_000, help="timesteps between checkpoints (100k)")
    g = parser.add_argument_group("output")
    g.add_argument("--out", default=None, help="output directory (default runs/<algo>_<formation>_<seed>)")
    g.add_argument("--eval-episodes", type=int, default=5,
                   help="episodes to evaluate the learned policy and the NF baseline on at the end (default 5)")
    g.add_argument("--eval-every", type=int, default=100_000,
                   help="timesteps between evaluations of the deterministic policy on fixed kinematic episodes, "
                        "shown on the progress bar and logged to eval_curve.csv (default 100000; 0: none)")
    g.add_argument("--quiet", action="store_true", help="no progress bar, no log table on stdout")

    add_rllib_arguments(parser)


def reward_changes(task) -> dict[str, dict[str, float]]:
    """The reward weights of ``task`` that differ from the env's defaults (``{name: {task, env}}``)."""
    import inspect

    defaults = inspect.signature(LeaderFollowerEnv.__init__).parameters
    out = {}
    for name in ("error_scale", "effort_weight", "collision_penalty"):
        env_default = defaults[name].default
        if getattr(task, name) != env_default:
            out[name] = {"task": getattr(task, name), "env_default": env_default}
    return out


def command_line(args: argparse.Namespace, task=None, params: dict[str, Any] | None = None) -> str:
    """A ``formation-env train`` command with every option spelled out, defaults resolved from
    ``task`` (reward weights) and ``params`` (hyperparameters), so that it reproduces the run."""
    values = {k: v for k, v in vars(args).items() if k not in ("func", "command")}
    if task is not None:
        for name in ("error_scale", "effort_weight", "collision_penalty"):
            if values.get(name) is None:
                values[name] = getattr(task, name)
    if params is not None:
        for dest, key in HYPER_ARGS.items():
            if values.get(dest) is None and key in params and params[key] is not None:
                values[dest] = params[key]
    if values.get("algo") == "residual" and values.get("delta_max") is None:  # the bound, resolved
        values["delta_max"] = ",".join(f"{x:g}" for x in delta_max(args))
    if values.get("formation") != "general":
        values.pop("random_formations", None)
    if "vector" in values and values["vector"] is None:  # resolved, so that the command says which env
        values["vector"] = values.get("dynamics") == "kinematic"
    if "log_std_init" in values and values["log_std_init"] is None and values.get("backend", "sb3") == "sb3":
        values["log_std_init"] = log_std_init(args)  # resolved, so that the command says which
    if values.get("algo") == "residual" and values.get("feedforward") is None:
        values["feedforward"] = True
    parts = ["formation-env", "train"]
    for key, value in values.items():
        if key in ("vector", "feedforward") and value is False:
            parts.append("--no-" + key)
            continue
        if value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        parts += [flag] if value is True else [flag, str(value)]
    return shlex.join(parts)


def _check(args: argparse.Namespace) -> None:
    resolve_n_envs(args)
    use_vector(args)
    for name, minimum in (("timesteps", 1), ("n_envs", 1), ("history", 1), ("checkpoint_every", 1),
                          ("max_cycles", 1), ("eval_episodes", 0), ("eval_every", 0), ("random_formations", 0)):
        if getattr(args, name, minimum) < minimum:
            raise ValueError(f"--{name.replace('_', '-')} must be ≥ {minimum}, got {getattr(args, name)}")
    if args.algo != "residual":
        for name in ("feedforward", "gate_window", "delta_max"):
            if getattr(args, name, None) is not None:
                raise ValueError(f"--{name.replace('_', '-')} is an option of --algo residual, not --algo {args.algo}")
    if args.algo == "residual":
        delta_max(args)
        gate_options(args)
        if args.history != 1:
            raise ValueError("--algo residual stacks no history (its gate keeps the parents' motion): use --history 1")


class LinearSchedule:
    """Learning rate ``initial · progress_remaining`` (SB3 passes 1 → 0 over the run)."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


def delta_max(args: argparse.Namespace) -> tuple[float, float]:
    """``--delta-max`` as ``(v m/s, ω rad/s)``, both ≥ 0 (default :data:`baselines.residual.DELTA_MAX`)."""

    text = getattr(args, "delta_max", None)
    if text is None:
        return DELTA_MAX
    try:
        values = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        values = ()
    if len(values) != 2 or not all(0.0 <= x < float("inf") for x in values):
        raise ValueError(f"--delta-max must be 'v,omega', two finite numbers ≥ 0 (m/s, rad/s), got {text!r}")
    return values


def gate_options(args: argparse.Namespace) -> GateOptions:
    """The residual's motion gate of ``--gate-window`` (default :class:`baselines.residual.GateOptions`)
    and ``--feedforward`` (default on); ``ValueError`` naming the option for a window outside
    3–10000 samples."""
    window = getattr(args, "gate_window", None)
    feedforward = getattr(args, "feedforward", None)
    feedforward = True if feedforward is None else bool(feedforward)
    try:
        return GateOptions(**({} if window is None else {"window": window}), feedforward=feedforward, relay=True)
    except ValueError as err:
        raise ValueError(f"--gate-window: {err}") from None


def make_venv(args: argparse.Namespace, task, n_envs: int | None = None):
    """The SB3 ``VecEnv`` a run trains on (``n_envs`` copies, default ``--n-envs``): the
    formation-general members (:mod:`baselines.rl.general`), one task's vector env or its env
    copies, plain or as the residual's learning problem."""
    from baselines.rl.general import GeneralTask, build_general_env, residual_single_env  # noqa: PLC0415
    from baselines.rl.vec_env import FollowerVecEnv, VectorFollowerVecEnv  # noqa: PLC0415

    n_envs = args.n_envs if n_envs is None else n_envs
    residual = args.algo == "residual"
    if isinstance(task, GeneralTask):
        return build_general_env(task, n_envs, residual, delta_max(args), gate_options(args) if residual else None)
    if residual:
        venv = VectorFollowerVecEnv(task, n_envs=n_envs)
        return residual_single_env(venv, task.recipe().formation, delta_max(args), gate_options(args))
    adapter = VectorFollowerVecEnv if use_vector(args) else FollowerVecEnv
    return adapter(task, n_envs=n_envs, history=args.history)


def build(args: argparse.Namespace, task=None):
    """``(model, venv, vec_normalize, task, hyperparameters)`` for ``args``; seeds everything."""
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    task = task_from_args(args) if task is None else task
    resolve_n_envs(args)
    params = hyperparameters(args)
    venv = make_venv(args, task)
    gamma = params["gamma"]
    # raw rewards by default. With --norm-reward they are scaled by the running std of the discounted
    # return (which remembers the large errors of the first iterations and then shrinks the rewards of
    # a good policy to almost nothing); the clip is wide so that a collision's penalty keeps its size
    wrapped = VecNormalize(
        VecMonitor(venv), norm_obs=args.norm_obs, norm_reward=args.norm_reward, gamma=gamma, clip_reward=REWARD_CLIP
    )
    cls = SAC if args.algo == "sac" else PPO
    kwargs = dict(params)
    if getattr(args, "lr_schedule", "constant") == "linear":
        kwargs["learning_rate"] = LinearSchedule(params["learning_rate"])
    model = cls("MlpPolicy", wrapped, seed=args.seed, device="cpu", verbose=0, **kwargs)
    return model, venv, wrapped, task, params


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train as ``args`` say, write the output directory, return the results."""
    _check(args)
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import configure

    from baselines.rl.progress import EvaluationProgress  # noqa: PLC0415

    out = Path(args.out or f"runs/{args.algo}_{args.formation}_{args.seed}")
    out.mkdir(parents=True, exist_ok=True)
    model, venv, wrapped, task, params = build(args)
    formats = ["csv", "tensorboard"]
    model.set_logger(configure(str(out), formats))
    gate = gate_options(args) if args.algo == "residual" else None
    config: dict[str, Any] = {
        "command": command_line(args, task, params),
        "argv": list(sys.argv),
        "arguments": {k: v for k, v in vars(args).items() if k != "func"},
        "algo": args.algo,
        "hyperparameters": {**params, "learning_rate_schedule": args.lr_schedule},
        "normalisation": {
            "reward": bool(args.norm_reward), "observation": bool(args.norm_obs), "gamma": params["gamma"],
            "clip_reward": REWARD_CLIP,
        },
        "task": task.to_dict(),
        "reward_weights_changed_from_env_defaults": reward_changes(task),
        "vector_env": use_vector(args),
        "sub_environments": venv.num_envs,
        "env_copies": venv.n_copies,
        "followers": venv.agents,
        "history": args.history,
        "delta_max": list(delta_max(args)) if args.algo == "residual" else None,
        "feedforward": gate.feedforward if gate else None,
        "gate_relay": gate.relay if gate else None,
        "action_low": venv.robot_action_space.low.tolist(),
        "action_high": venv.robot_action_space.high.tolist(),
        "versions": versions(),
        "torch_threads": 1,
    }
    (out / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n", encoding="utf-8")
    every = max(1, args.checkpoint_every // venv.num_envs)
    checkpoints = CheckpointCallback(every, str(out / "checkpoints"), name_prefix="model", save_vecnormalize=True)
    eval_copies = 32 if args.formation == "general" else 16
    progress = EvaluationProgress(
        args.timesteps, args.eval_every, lambda: make_venv(args, task, n_envs=eval_copies), task.max_cycles,
        out / "eval_curve.csv", bar=not args.quiet,
    )
    t0 = time.perf_counter()
    model.learn(args.timesteps, callback=CallbackList([checkpoints, progress]))
    learn_time = time.perf_counter() - t0 - progress.seconds
    model.save(out / "model.zip")
    wrapped.save(str(out / "vecnormalize.pkl"))
    metadata = {"config": config, "timesteps": int(model.num_timesteps), "eval_curve": progress.points}
    if args.algo == "residual":
        npz = export_residual(model, out / "policy.npz", delta_max=delta_max(args), gate=gate_options(args),
                              vec_normalize=wrapped,
                              env_settings=task.to_dict(), metadata=metadata)
    else:
        npz = export_policy(
            model,
            out / "policy.npz",
            action_low=venv.robot_action_space.low,
            action_high=venv.robot_action_space.high,
            history=args.history,
            obs_size=venv.obs_size,
            vec_normalize=wrapped,
            env_settings=task.to_dict(),
            metadata=metadata,
        )
    results: dict[str, Any] = {
        "timesteps": int(model.num_timesteps),
        "learn_seconds": learn_time,
        "timesteps_per_second": model.num_timesteps / learn_time,
        "env_seconds": venv.env_time,
        "env_share": venv.env_time / learn_time,
        "eval_curve": progress.points,
        "eval_seconds": progress.seconds,
    }
    if args.eval_episodes:
        if args.formation == "general":
            results["evaluation"] = evaluate_general(npz, args.eval_episodes, args.max_cycles)
        else:
            results["evaluation"] = evaluate_run(npz, task, args.eval_episodes)
        (out / "evaluation.json").write_text(json.dumps(results["evaluation"], indent=2) + "\n", encoding="utf-8")
    config["results"] = results
    (out / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n", encoding="utf-8")
    venv.close()
    return {"out": str(out), "model": str(out / "model.zip"), "policy": str(npz), **results}


def run_from_args(args: argparse.Namespace) -> int:
    if getattr(args, "backend", "sb3") == "rllib":

        return run_rllib_from_args(args)
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as err:
        print(f"formation-env train needs the 'rl' extra (torch, stable-baselines3): {err}", file=sys.stderr)
        return 2
    try:
        results = train(args)
    except ValueError as err:
        print(f"formation-env train: {err}", file=sys.stderr)
        return 2
    print(
        f"trained {results['timesteps']} timesteps in {results['learn_seconds']:.1f} s "
        f"({results['timesteps_per_second']:.0f} timesteps/s, env {100 * results['env_share']:.1f} % of it)"
    )
    ev = results.get("evaluation")
    if ev and args.formation == "general":
        for formation, rows in ev.items():
            print(f"  {formation}: " + ", ".join(
                f"{name} {row['mean_local_error']:.4f} m ({row['collisions']} collisions)"
                for name, row in rows.items()))
    elif ev:
        for name, row in ev.items():
            print(
                f"  {name:8s} mean local error {row['mean_local_error']:.4f} m, "
                f"final {row['final_local_error']:.4f} m, "
                f"collisions {row['collisions']}/{len(row['episodes'])}"
            )
    print(f"wrote {results['model']}, {results['policy']}, config.json, logs in {results['out']}")
    return 0
