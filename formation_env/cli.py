"""The ``formation-env`` command line.

``formation-env demo`` runs one episode and writes an animation and the
trajectory/error plot (the paper's Figs. 12–14), or opens a window.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from formation_env.formation import PRESETS
from formation_env.leaders import PROGRAMS
from formation_env.starts import INITS


def _demo(args: argparse.Namespace) -> int:
    from baselines import POLICIES, make_policy
    from formation_env import leader_follower_v0
    from formation_env.plotting import plot_episode, save_animation
    from formation_env.rollout import run_episode

    if args.policy not in POLICIES:
        print(f"unknown policy {args.policy!r}; choose from {sorted(POLICIES)}", file=sys.stderr)
        return 2
    render_mode = "human" if args.show else ("rgb_array" if args.out else None)
    env = leader_follower_v0.parallel_env(
        formation=args.formation,
        leader=args.leader,
        init=args.init,
        dynamics=args.dynamics,
        max_cycles=args.max_cycles,
        render_mode=render_mode,
    )
    policy = make_policy(args.policy, env, seed=args.seed)
    result = run_episode(env, policy, seed=args.seed, render=render_mode is not None, progress=not args.quiet)
    env.close()
    record = result.record
    print(
        f"{args.formation} / {args.leader} / policy {args.policy}: {result.steps} steps "
        f"({result.steps * env.unwrapped.spec.dt:.1f} s), final local error "
        f"{record.local_error[-1].max():.4f} m, mean {record.local_error.mean():.4f} m"
        + (", collision" if result.collided else "")
    )
    outputs = []
    if args.out and not args.show:
        outputs.append(save_animation(result.frames, args.out, fps=env.metadata["render_fps"]))
    plot_path = Path(args.plot) if args.plot else (Path(args.out).with_suffix(".png") if args.out else None)
    if args.show and not args.plot:
        plot_path = None  # a window was asked for, not files
    if plot_path is not None:
        if args.out and plot_path == Path(args.out):
            plot_path = plot_path.with_name(plot_path.stem + "_plot.png")
        title = f"{args.formation}, leader {args.leader}, policy {args.policy}, {args.dynamics}"
        plot_episode(record, plot_path, title=title)
        outputs.append(plot_path)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _reproduce_paper(args: argparse.Namespace) -> int:
    from formation_env.paper import run_from_args

    return run_from_args(args)


def _compare_laws(args: argparse.Namespace) -> int:
    from formation_env.laws import DEFAULT_POLICIES, markdown_table, run_laws
    from formation_env.scenarios import SINGULAR_SCENARIOS

    dynamics = ("kinematic", "pymunk") if args.dynamics == "both" else (args.dynamics,)
    report = run_laws(
        args.out,
        scenarios=args.scenario or SINGULAR_SCENARIOS,
        policies=args.policy or DEFAULT_POLICIES,
        dynamics=dynamics,
        steps=args.steps,
        progress=not args.quiet,
    )
    print(markdown_table(report.rows))
    for path in [report.table, *report.figures]:
        print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="formation-env", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run one episode, write an animation and a plot")
    demo.add_argument(
        "--policy", default="nf", help="policy for every follower: nf (navigation functions), ll, lpsi, zero, random"
    )
    demo.add_argument("--formation", default="triangle", choices=PRESETS)
    demo.add_argument("--leader", default="circle", choices=sorted(PROGRAMS))
    demo.add_argument("--init", default="random", choices=INITS, help="starting state (default: random)")
    demo.add_argument("--dynamics", default="pymunk", choices=("pymunk", "kinematic"))
    demo.add_argument("--max-cycles", type=int, default=600, help="steps of 0.05 s (default 600 = 30 s)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument(
        "--out", default="demo.gif", help="animation file (.gif, or .png for the last frame); '' for none"
    )
    demo.add_argument("--plot", default=None, help="trajectory/error plot (default: beside --out, .png)")
    demo.add_argument("--show", action="store_true", help="open a window instead of writing an animation")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)
    from formation_env.paper import add_arguments as add_paper_arguments

    paper = sub.add_parser(
        "reproduce-paper",
        help="run the paper's scenarios (Figs. 12-14) with the navigation-function controller, check them",
    )
    add_paper_arguments(paper)
    paper.set_defaults(func=_reproduce_paper)
    _add_compare_laws(sub)
    _add_lazy(sub, "compare", "formation_env.compare",
              "evaluate the baselines and the learned policy on the benchmark suite: tables, metrics, plots")
    _add_lazy(sub, "train", "baselines.rl.train", "train a follower policy with stable-baselines3 (extra 'rl')")
    _add_lazy(
        sub, "robots", "formation_env.hardware.cli", "real 3pi robots (extra 'hardware'): calibrate | check | run"
    )
    return parser


def _add_compare_laws(sub) -> None:
    from baselines import POLICIES
    from formation_env.scenarios import SCENARIOS

    laws = sub.add_parser(
        "compare-laws",
        help="navigation function against the conventional l-l law where they differ: table and figures",
    )
    laws.add_argument("--out", default="laws_results", help="output folder (default: laws_results)")
    laws.add_argument("--scenario", action="append", choices=sorted(SCENARIOS),
                      help="scenario to run (repeatable; default: mirror, near_line, column_on_line)")
    laws.add_argument("--policy", action="append", choices=sorted(POLICIES),
                      help="policy to compare (repeatable; default: nf, ll, ll+ff)")
    laws.add_argument("--dynamics", default="both", choices=("kinematic", "pymunk", "both"))
    laws.add_argument("--steps", type=int, default=None, help="steps per run (default: the scenario's length)")
    laws.add_argument("--quiet", action="store_true", help="no progress bar")
    laws.set_defaults(func=_compare_laws)


def _add_lazy(sub, name: str, module: str, help_text: str) -> None:
    """A subcommand whose arguments and handler live in ``module`` (``add_arguments(parser)`` and
    ``run_from_args(args) -> int``); the module is imported when the parser is built, so it must
    keep heavy imports (torch) inside ``run_from_args``."""
    import importlib

    target = importlib.import_module(module)
    parser = sub.add_parser(name, help=help_text)
    target.add_arguments(parser)
    parser.set_defaults(func=target.run_from_args)


def main(argv: list[str] | None = None) -> int:
    from baselines.policy_file import PolicyFileError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PolicyFileError as err:  # a bad policy file is a message, not a traceback
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
