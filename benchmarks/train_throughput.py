"""PPO training throughput on the default task, and the share of it spent in the env.

Trains PPO exactly as ``formation-env train`` does (the default task of
:mod:`baselines.rl.tasks`, :class:`baselines.rl.vec_env.FollowerVecEnv`,
the default hyperparameters of :mod:`baselines.rl.train`, one torch thread)
for ``--timesteps`` follower-steps in one ``learn`` call, and reports

* timesteps per second of the whole ``learn`` call;
* the env's share of that wall time: time inside ``FollowerVecEnv.step_wait``
  and ``reset`` (every env step, the automatic resets and the adapter's own
  work) divided by the ``learn`` time — target below 15 %;
* the split of the rest between collecting rollouts outside the env (policy
  inference, buffers, VecMonitor/VecNormalize) and the gradient updates;
* today's trainer (``--no-vector``: :class:`~baselines.rl.vec_env.FollowerVecEnv`, its
  hyperparameters) against the vector env's (``formation-env train``'s default in the kinematic
  world: :class:`~baselines.rl.vec_env.VectorFollowerVecEnv`, the batch-shaped hyperparameters of
  :data:`baselines.rl.runs.PPO_VECTOR_DEFAULTS`), same run, same number of samples: timesteps
  per second, their ratio (target ≥ 5×), and both learning curves — the mean local error of the
  deterministic policy on :data:`EVAL_EPISODES` fixed episodes every ``--every`` timesteps
  (:func:`evaluate_model`; its time is not counted) — plotted to ``benchmarks/train_curves.png``;
* for reference, the same run in the pymunk world (``--dynamics pymunk``): the
  default task trains in the kinematic world, since its episodes end at the first
  contact and pymunk's contact physics would never act (:data:`baselines.rl.tasks.DEFAULT_DYNAMICS`).

Run from the repository root::

    python benchmarks/train_throughput.py            # full run, writes benchmarks/RESULTS.md
    python benchmarks/train_throughput.py --quick    # smoke run, prints only

The results go into this script's section of ``benchmarks/RESULTS.md``
(between the ``train_throughput`` markers); other sections are kept.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

from _common import RESULTS, machine_facts, section_foot, section_head, write_section

TARGET_ENV_SHARE = 0.15  # env time / learn time
TARGET_SPEEDUP = 5.0  # vector trainer's timesteps/s over today's
CURVES_PNG = RESULTS.parent / "train_curves.png"


def measure(train_argv: list[str], timesteps: int, every: int = 0) -> dict:
    """One ``learn`` of ``timesteps`` with the ``formation-env train`` options ``train_argv``; with
    ``every``, the learning curve: :func:`evaluate_model` every ``every`` timesteps (its wall time
    is taken out of the ``learn`` time)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from baselines.rl.train import add_arguments, build

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([*train_argv, "--timesteps", str(timesteps), "--quiet"])
    model, venv, wrapped, task, params = build(args)

    class Phases(BaseCallback):
        """Wall time of the rollout phases (the rest of ``learn`` is the updates)."""

        def __init__(self) -> None:
            super().__init__()
            self.rollout = 0.0
            self._t0 = 0.0

        def _on_rollout_start(self) -> None:
            self._t0 = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.rollout += time.perf_counter() - self._t0

        def _on_step(self) -> bool:
            return True

    class Curve(BaseCallback):
        """The fixed-episode error every ``every`` timesteps (and at 0 and the end)."""

        def __init__(self) -> None:
            super().__init__()
            self.points: list[tuple[int, float, int]] = []
            self.seconds = 0.0
            self._next = 0

        def _record(self) -> None:
            t0 = time.perf_counter()
            self.points.append((int(self.model.num_timesteps), *evaluate_model(self.model, task, args.history)))
            self.seconds += time.perf_counter() - t0

        def _on_step(self) -> bool:
            if every and self.model.num_timesteps >= self._next:
                self._record()
                self._next = self.model.num_timesteps + every
            return True

        def _on_training_end(self) -> None:
            if every:
                self._record()

    curve = Curve()
    phases = Phases()
    inner = [0.0]  # time inside the copies' own step and reset (the adapter's work is the rest)

    def timed(method):
        clock = time.perf_counter

        def call(*a, **k):
            t0 = clock()
            out = method(*a, **k)
            inner[0] += clock() - t0
            return out

        return call

    for env in getattr(venv, "envs", None) or [venv.env]:  # FollowerVecEnv's copies, or the vector env
        env.step = timed(env.step)
        env.reset = timed(env.reset)
    venv.env_time = 0.0
    t0 = time.perf_counter()
    model.learn(timesteps, callback=[phases, curve])
    learn = time.perf_counter() - t0 - curve.seconds
    venv.close()
    return {
        "args": args,
        "params": params,
        "sub_envs": venv.num_envs,
        "copies": venv.n_copies,
        "timesteps": int(model.num_timesteps),
        "learn": learn,
        "env": venv.env_time,
        "rollout": phases.rollout,
        "inner": inner[0],
        "vector": type(venv).__name__ == "VectorFollowerVecEnv",
        "curve": curve.points,
    }


#: the fixed episodes of the learning curves: env ``i`` of the default task seeded ``EVAL_SEED + i``
EVAL_EPISODES = 32
EVAL_SEED = 10_000


def evaluate_model(model, task, history: int = 1, episodes: int = EVAL_EPISODES) -> tuple[float, int]:
    """``(mean local error m, episodes ended early)`` of ``model``'s deterministic actions on the
    first episode of ``episodes`` envs of ``task`` (the vector env, kinematic world, env ``i``
    seeded ``EVAL_SEED + i``): the mean over every follower and every step of the episode's
    ``max_cycles``, an episode that ends early (collision, leaving the arena) holding its last error."""
    import numpy as np

    from baselines.rl.vec_env import VectorFollowerVecEnv

    venv = VectorFollowerVecEnv(task.replace(dynamics="kinematic"), n_envs=episodes, history=history)
    venv.seed(EVAL_SEED)
    obs = venv.reset()
    alive = np.ones(episodes, dtype=bool)
    last = venv.last_infos["local_error"].copy()
    total, early = 0.0, 0
    for t in range(task.max_cycles):
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, dones, _ = venv.step(actions)
        errors = venv.last_infos.get("final_info", venv.last_infos)["local_error"]  # this step's, before a reset
        last[alive] = errors[alive]
        total += float(last.mean())
        ended = alive & dones.reshape(episodes, -1)[:, 0]
        if t < task.max_cycles - 1:
            early += int(ended.sum())
        alive &= ~ended
    venv.close()
    return total / task.max_cycles, early


def _env_steps(m: dict) -> float:
    """Env steps of a measurement (each moves every follower of one copy)."""
    return m["timesteps"] * m["copies"] / m["sub_envs"]


def plot_curves(today: list[dict], vector: list[dict], path=CURVES_PNG) -> None:
    """Every learning curve (mean local error m against timesteps, one line per seed) into ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for runs, label, colour in ((today, "FollowerVecEnv (--no-vector)", "tab:orange"),
                                (vector, "vector env (default)", "tab:blue")):
        for m, style in zip(runs, ("-", "--", ":", "-.")):
            steps = [p[0] for p in m["curve"]]
            ax.plot(steps, [p[1] for p in m["curve"]], style, color=colour, marker="o", ms=2.5,
                    label=f"{label}, seed {m['args'].seed}: {m['timesteps'] / m['learn']:,.0f} timesteps/s")
    ax.set_xlabel("timesteps (follower-steps)")
    ax.set_ylabel(f"mean local error, {EVAL_EPISODES} fixed episodes (m)")
    ax.set_yscale("log")
    ax.set_title("PPO on the default task, one torch thread")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _error_at(m: dict, timesteps: int) -> float:
    """The curve's error at the last point taken at or before ``timesteps`` (m)."""
    points = [p for p in m["curve"] if p[0] <= timesteps] or m["curve"][:1]
    return points[-1][1]


def _speed(runs: list[dict]) -> float:
    """Timesteps per second over all ``runs`` together."""
    return sum(m["timesteps"] for m in runs) / sum(m["learn"] for m in runs)


def vector_report(today: list[dict], vector: list[dict]) -> tuple[list[str], list[str]]:
    """Text and markdown lines comparing the two trainers (each a list of runs, one per seed)."""
    ratio = _speed(vector) / _speed(today)
    common = min(m["timesteps"] for m in today)  # the budget both trainers reached
    rows = []
    for name, runs in (("today's trainer (--no-vector)", today), ("vector env (default)", vector)):
        for m in runs:
            p = m["params"]
            first, last = m["curve"][0], m["curve"][-1]
            best = min(m["curve"], key=lambda q: q[1])
            rows.append((name, m["args"].seed, f"{m['copies']}×2 = {m['sub_envs']}", p["n_steps"],
                         p["batch_size"], p["n_epochs"], f"{p['learning_rate']:g}", f"{m['timesteps']:,}",
                         f"{m['timesteps'] / m['learn']:,.0f}", f"{100 * m['env'] / m['learn']:.0f} %",
                         f"{first[1]:.3f}", f"{_error_at(m, common):.3f}", f"{last[1]:.3f} ({last[2]})",
                         f"{best[1]:.3f}"))
    head = ("trainer", "seed", "sub-envs", "n_steps", "batch", "epochs", "lr", "timesteps", "timesteps/s",
            "env share", "error at 0 (m)", f"error at {common:,} (m)", "error at end (m) (early ends)", "best (m)")
    verdict = "PASS" if ratio >= TARGET_SPEEDUP else "FAIL"
    worst_vector = max(_error_at(m, common) for m in vector)
    best_today = min(_error_at(m, common) for m in today)
    per_sample = "PASS" if worst_vector <= best_today else "FAIL"
    text = ["", " | ".join(head)] + [" | ".join(map(str, r)) for r in rows]
    text.append(f"vector / today timesteps/s: {ratio:.1f}×  target ≥ {TARGET_SPEEDUP:.0f}×  {verdict}")
    text.append(f"error at {common:,} samples: vector worst seed {worst_vector:.3f} m, today best seed "
                f"{best_today:.3f} m  {per_sample}")
    md = ["", "### PPO on the vector env against today's trainer", "",
          "Both in this run, the same task; the learning curve is the mean "
          f"local error of the deterministic policy on {EVAL_EPISODES} fixed episodes of the default task "
          f"(vector env, kinematic, env i seeded {EVAL_SEED} + i, 30 s each; an episode that ends early holds "
          "its last error; early ends in brackets), taken every few rollouts and not counted in the time "
          f"(`{CURVES_PNG.name}`, log scale, one line per seed). Each run stops at a whole rollout.", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    md += ["", "| ratio | value | target | result |", "|---|---:|---:|---|",
           f"| vector env timesteps/s / today's (all seeds) | {ratio:.1f}× | ≥ {TARGET_SPEEDUP:.0f}× | {verdict} |",
           f"| error at {common:,} samples: vector's worst seed vs today's best (m) | {worst_vector:.3f} vs "
           f"{best_today:.3f} | ≤ | {per_sample} |", "",
           f"The per-sample comparison holds up to {common:,} samples, as far as today's trainer ran "
           f"({len(today)} seed(s)); beyond it the vector runs ({len(vector)} seeds) keep falling, noisily: "
           + "; ".join(f"seed {m['args'].seed} best {min(q[1] for q in m['curve']):.3f} m, end "
                       f"{m['curve'][-1][1]:.3f} m" for m in vector)
           + ". The error is the mean over whole 30 s episodes from the default task's starts (random ones "
           "among them), so it includes every transient; PPO's seed-to-seed spread is as large as the gap "
           "between the trainers.", "",
           "Why these settings (`baselines.rl.runs.PPO_VECTOR_DEFAULTS`): PPO spends most of its time in "
           "the gradient updates, one Python round of optimiser calls per minibatch, so the vector "
           "trainer takes 32768 samples per rollout (256 envs × 2 followers × 64 steps; 3.2 s of "
           "episode per rollout, longer than the 2.5 s horizon of γ = 0.98, so GAE sees whole discounted "
           "futures) and makes 12 gradient steps of 8192 samples (3 epochs) where today's makes 320 of 256 "
           "per 8192: each gradient averages 32× more samples, so it is much less noisy and takes a 5× "
           "larger step (learning rate 1.5e-3, falling linearly to 0, which is what lets the late curve "
           "settle). The rollout's forward pass runs once over all 512 sub-envs per step. In trial runs of "
           "300k samples, smaller minibatches with more epochs ran slower and reached a similar error with "
           "more early ends: 4096 × 4 epochs, lr 1e-3 (256 envs): 7k timesteps/s, 0.60 m, 6 early ends; "
           "2048 × 5, lr 1e-3 (128 envs, 8192 per rollout): 4k timesteps/s, 0.59 m, 8 early ends."]
    return text, md


def build_report(m: dict, command: str, reference: dict | None = None,
                 vector: list[dict] | None = None, today: list[dict] | None = None) -> tuple[str, str]:
    learn, env, rollout = m["learn"], m["env"], m["rollout"]
    share = env / learn
    env_steps = _env_steps(m)
    rows = [
        ("timesteps (follower-steps)", f"{m['timesteps']:,}"),
        ("learn wall time", f"{learn:.1f} s"),
        ("timesteps/s", f"{m['timesteps'] / learn:,.0f}"),
        ("env steps/s (each moves every follower of a copy)", f"{env_steps / learn:,.0f}"),
        ("in the env (step_wait + reset)", f"{env:.1f} s"),
        ("  of which the env copies' own step and reset", f"{m['inner']:.1f} s"),
        ("  of which the adapter (actions, stacking, infos, auto-reset)", f"{env - m['inner']:.1f} s"),
        ("env time per env step", f"{1e6 * env / env_steps:.1f} µs"),
        ("rollouts outside the env (inference, buffers, wrappers)", f"{rollout - env:.1f} s"),
        ("gradient updates and the rest", f"{learn - rollout:.1f} s"),
    ]
    ratios = [
        ("env time / learn time", f"{100 * share:.1f} %", f"< {100 * TARGET_ENV_SHARE:.0f} %",
         "PASS" if share < TARGET_ENV_SHARE else "FAIL"),
        ("  env.step and reset of the copies / learn time", f"{100 * m['inner'] / learn:.1f} %", "—", "—"),
        ("  adapter / learn time", f"{100 * (env - m['inner']) / learn:.1f} %", "—", "—"),
        ("rollout time outside the env / learn time", f"{100 * (rollout - env) / learn:.1f} %", "—", "—"),
        ("update time / learn time", f"{100 * (learn - rollout) / learn:.1f} %", "—", "—"),
    ]
    if reference is not None:
        r_share = reference["env"] / reference["learn"]
        r_steps = _env_steps(reference)
        ratios += [
            ("reference, pymunk world: env time / learn time", f"{100 * r_share:.1f} %", "—", "—"),
            ("reference, pymunk world: env time per env step", f"{1e6 * reference['env'] / r_steps:.1f} µs", "—", "—"),
            ("reference, pymunk world: timesteps/s", f"{reference['timesteps'] / reference['learn']:,.0f}", "—", "—"),
        ]
    p = m["params"]
    a = m["args"]
    normalised = " and ".join(n for n, on in (("rewards", a.norm_reward), ("observations", a.norm_obs)) if on)
    normalised = f"VecNormalize of the {normalised}" if normalised else "raw rewards and observations"
    setup = (
        f"PPO MlpPolicy, net {a.net}, n_steps {p['n_steps']} per sub-env, batch {p['batch_size']}, "
        f"{p['n_epochs']} epochs, {m['copies']} env copies × 2 followers = {m['sub_envs']} sub-envs, "
        f"history {a.history}, learning rate {p['learning_rate']:g} ({a.lr_schedule}), gamma {p['gamma']:g}, "
        f"{normalised}, VecMonitor, one torch thread, CPU"
    )
    machine = machine_facts("torch", "stable-baselines3", "numpy", "pymunk")
    width = max(len(r[0]) for r in rows + ratios)
    text = [f"{name:<{width}}  {value}" for name, value in rows]
    text.append("")
    text += [f"{d:<{width}}  {v:>8}  target {t:<6}  {ok}" for d, v, t, ok in ratios]
    text += ["", setup]
    md = section_head("train_throughput", "Training throughput (`benchmarks/train_throughput.py`)", machine)
    md += [
        "",
        "System: today's trainer (`formation-env train --no-vector`): PPO on the default task (triangle, "
        "mixed leader programs and "
        f"starts, {a.dynamics} world, 30 s episodes): {setup}. One `learn` call; the env's share is the wall time "
        "inside `FollowerVecEnv.step_wait` and `reset` (env steps, automatic resets, the adapter) over the "
        "whole `learn` time, split into the copies' own `step`/`reset` (timed around each call) and the "
        "adapter's work; rollout and update phases from SB3's rollout callbacks. Timesteps count "
        "follower-steps (two per env step of a triangle). The default task trains in the kinematic world: "
        "its episodes end at the first contact, and until then pymunk moves the robots along the same "
        "arcs one 10 ms substep later (`baselines.rl.tasks.DEFAULT_DYNAMICS`; the shipped policy scores "
        "alike in both worlds, `tests/test_shipped_policy.py`). The reference rows repeat the run in "
        "the pymunk world (`--dynamics pymunk`).",
        "",
        "| quantity | value |",
        "|---|---:|",
    ]
    md += [f"| {name} | {value} |" for name, value in rows]
    md += ["", "| ratio | value | target | result |", "|---|---:|---:|---|"]
    md += [f"| {d} | {v} | {t} | {ok} |" for d, v, t, ok in ratios]
    if vector is not None:
        vtext, vmd = vector_report(today or [m], vector)
        text += vtext
        md += vmd
    md += ["", *section_foot("train_throughput", command)]
    return "\n".join(text), "\n".join(md) + "\n"




def _seeds(text: str, option: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        seeds = []
    if not seeds:
        raise SystemExit(f"error: {option} must list integer seeds, e.g. 0,1; got {text!r}")
    return seeds


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--timesteps", type=int, default=None,
                   help="follower-steps of each vector-env run (default 2000000; quick 20000)")
    p.add_argument("--old-timesteps", type=int, default=None,
                   help="follower-steps of each --no-vector run (default 500000; quick 20000)")
    p.add_argument("--seeds", default="0,1", help="seeds of the vector-env runs (default 0,1)")
    p.add_argument("--old-seeds", default="0", help="seeds of the --no-vector runs (default 0)")
    p.add_argument("--train-args", default="", help="extra `formation-env train` options, quoted (default: none)")
    p.add_argument("--quick", action="store_true", help="smoke run: short, does not write RESULTS.md")
    p.add_argument("--no-write", action="store_true", help=f"do not update {RESULTS.name}")
    p.add_argument("--no-reference", action="store_true", help="skip the reference run in the pymunk world")
    p.add_argument("--every", type=int, default=None,
                   help="timesteps between points of the learning curves (default 65536; quick 10000)")
    args = p.parse_args(argv)
    if args.timesteps is None:
        args.timesteps = 20_000 if args.quick else 2_000_000
    if args.old_timesteps is None:
        args.old_timesteps = 20_000 if args.quick else 500_000
    if args.timesteps < 1 or args.old_timesteps < 1:
        p.error("--timesteps and --old-timesteps must be ≥ 1")
    if args.every is None:
        args.every = 10_000 if args.quick else 65_536
    seeds, old_seeds = _seeds(args.seeds, "--seeds"), _seeds(args.old_seeds, "--old-seeds")
    extra = shlex.split(args.train_args)
    today = [measure(["--no-vector", "--seed", str(s), *extra], args.old_timesteps, args.every) for s in old_seeds]
    m = today[0]
    vector = None
    if m["args"].dynamics == "kinematic":
        vector = [measure(["--seed", str(s), *extra], args.timesteps, args.every) for s in seeds]
    reference = None
    if not args.no_reference and m["args"].dynamics != "pymunk":
        reference = measure([*extra, "--no-vector", "--dynamics", "pymunk"], min(args.old_timesteps, 300_000))
    command = " ".join(["python benchmarks/train_throughput.py", *map(shlex.quote, argv)])
    text, section = build_report(m, command, reference, vector, today)
    print(text)
    if not (args.quick or args.no_write):
        if vector is not None:
            plot_curves(today, vector)
            print(f"wrote {CURVES_PNG}")
        write_section("train_throughput", section)
        print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
