"""The ``formation-env`` command line.

``formation-env demo`` runs one episode and writes an animation and the
trajectory/error plot (the paper's Figs. 12–14), or opens a window.

Exit status: 0 when a command has done what it says; 2 with a one-line
``error:`` message on stderr for a bad argument, an unusable output path (all
checked before any episode runs), a policy that cannot be loaded, or ``demo
--show`` without a display. No command shows a traceback for bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from baselines import POLICIES, policy_neighbours
from formation_env import leader_follower_v0
from formation_env.apps.compare import load_policy, policy_spec
from formation_env.apps.laws import DEFAULT_POLICIES, markdown_table, run_laws
from formation_env.apps.options import EVERY_WORLD, add_world_option, chosen_worlds, int_option
from formation_env.apps.paper import add_arguments as add_paper_arguments
from formation_env.apps.paper import run_from_args
from formation_env.apps.plotting import plot_episode, save_animation
from formation_env.apps.rollout import check_output_file, run_episode
from formation_env.apps.scenarios import SCENARIOS, SINGULAR_SCENARIOS
from formation_env.formation import PRESETS
from formation_env.leaders import LEADERS
from formation_env.starts import INITS

#: files ``demo`` writes: the animation (``--out``) and the plot (``--plot``)
ANIMATION_SUFFIXES = (".gif", ".png")
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def has_display() -> bool:
    """Whether a window can be opened: SDL is not told to draw off screen, and on Linux/BSD an X11
    or Wayland display is set."""
    import os

    if os.environ.get("SDL_VIDEODRIVER", "").lower() in ("dummy", "offscreen"):
        return False
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _demo_outputs(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """The animation and plot paths of ``demo``, checked before the episode runs (``ValueError``)."""

    animation = None if args.show or not args.out else check_output_file(args.out, ANIMATION_SUFFIXES, "--out")
    if args.plot:
        plot = check_output_file(args.plot, PLOT_SUFFIXES, "--plot")
    elif args.out and not args.show:
        plot = Path(args.out).with_suffix(".png")
        if plot == Path(args.out):
            plot = plot.with_name(plot.stem + "_plot.png")
        check_output_file(plot, PLOT_SUFFIXES, "--out (its plot)")
    else:
        plot = None  # a window was asked for, or no files
    if animation is not None and plot is not None and animation.resolve() == plot.resolve():
        raise ValueError(f"--plot {plot}: the same file as --out; give another name")
    return animation, plot


def _demo(args: argparse.Namespace) -> int:

    if args.show and not has_display():
        raise ValueError("--show needs a display (no DISPLAY or WAYLAND_DISPLAY, or SDL_VIDEODRIVER is "
                         "dummy/offscreen); write files instead with --out demo.gif")
    animation, plot_path = _demo_outputs(args)
    spec, warning = policy_spec(args.policy)
    if spec is None:
        raise ValueError(f"--policy {args.policy}: {str(warning).split(': ', 2)[-1]}")
    render_mode = "human" if args.show else ("rgb_array" if animation is not None else None)
    env = leader_follower_v0.parallel_env(
        formation=args.formation,
        leader=args.leader,
        init=args.init,
        dynamics=args.dynamics,
        max_cycles=args.max_cycles,
        render_mode=render_mode,
        neighbours=policy_neighbours(spec),  # a filtered policy sees its neighbours
    )
    try:
        policy = load_policy(spec, env, seed=args.seed, name=args.policy)
        result = run_episode(env, policy, seed=args.seed, render=render_mode is not None, progress=not args.quiet)
    finally:
        env.close()
    record = result.record
    print(
        f"{args.formation} / {args.leader} / policy {args.policy}: {result.steps} steps "
        f"({result.steps * env.unwrapped.spec.dt:.1f} s), final error local "
        f"{record.local_error[-1].max():.4f} m, global {record.global_error[-1].max():.4f} m; mean local "
        f"{record.local_error.mean():.4f} m, global {record.global_error.mean():.4f} m"
        + (", collision" if result.collided else "")
    )
    print("local: each follower from the point its parents' actual poses ask of it; "
          "global: from its slot in the formation anchored at the leader's actual pose")
    outputs = []
    if animation is not None:
        outputs.append(save_animation(result.frames, animation, fps=env.metadata["render_fps"]))
    if plot_path is not None:
        title = f"{args.formation}, leader {args.leader}, policy {args.policy}, {args.dynamics}"
        plot_episode(record, plot_path, title=title)
        outputs.append(plot_path)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _reproduce_paper(args: argparse.Namespace) -> int:

    return run_from_args(args)


def _compare_laws(args: argparse.Namespace) -> int:

    dynamics = chosen_worlds(args.dynamics)
    report = run_laws(
        args.out,
        scenarios=args.scenario or SINGULAR_SCENARIOS,
        policies=args.policy or DEFAULT_POLICIES,
        dynamics=dynamics,
        steps=args.steps,
        progress=not args.quiet,
    )
    print(markdown_table(report.rows))
    if report.cleared:
        print(f"cleared {len(report.cleared)} file(s) of an earlier run from {args.out}")
    for path in [report.table, *report.figures]:
        print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:

    parser = argparse.ArgumentParser(prog="formation-env", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run one episode, write an animation and a plot")
    demo.add_argument(
        "--policy", default="nf", metavar="NAME_OR_PATH",
        help=f"policy for every follower: {', '.join(POLICIES)} (baselines.POLICIES) or a .npz file; "
             "the same as compare's",
    )
    demo.add_argument("--formation", default="triangle", choices=PRESETS.names())
    demo.add_argument("--leader", default="circle", choices=sorted(LEADERS))
    demo.add_argument("--init", default="random", choices=INITS.names(), help="starting state (default: random)")
    add_world_option(demo, "pymunk")
    demo.add_argument("--max-cycles", type=int_option(1), default=600, help="steps of 0.05 s (default 600 = 30 s)")
    demo.add_argument("--seed", type=int_option(0), default=0, help="seed of the start and the policy (≥ 0)")
    demo.add_argument(
        "--out", default="demo.gif", help="animation file (.gif, or .png for the last frame); '' for none"
    )
    demo.add_argument("--plot", default=None,
                      help="trajectory/error plot, .png, .pdf or .svg (default: beside --out, .png)")
    demo.add_argument("--show", action="store_true",
                      help="open a window instead of writing an animation (needs a display: exit 2 without)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)

    paper = sub.add_parser(
        "reproduce-paper",
        help="run the paper's scenarios (Figs. 12-14) with the navigation-function controller, check them",
    )
    add_paper_arguments(paper)
    paper.set_defaults(func=_reproduce_paper)
    _add_compare_laws(sub)
    _add_lazy(sub, "compare", "formation_env.apps.compare",
              "evaluate the baselines and the learned policy on the benchmark suite: tables, metrics, plots")
    _add_lazy(sub, "train", "baselines.rl.train", "train a follower policy with stable-baselines3 (extra 'rl')")
    _add_lazy(
        sub, "robots", "formation_env.apps.robots", "real 3pi robots (extra 'hardware'): calibrate | check | run"
    )
    return parser


def _add_compare_laws(sub) -> None:

    laws = sub.add_parser(
        "compare-laws",
        help="navigation function against the conventional l-l law where they differ: table and figures",
    )
    laws.add_argument("--out", default="laws_results", help="output folder (default: laws_results)")
    laws.add_argument("--scenario", action="append", choices=sorted(SCENARIOS),
                      help="scenario to run (repeatable; default: mirror, near_line, column_on_line)")
    laws.add_argument("--policy", action="append", choices=sorted(POLICIES),
                      help="policy to compare (repeatable; default: nf, ll, ll+ff)")
    add_world_option(laws, EVERY_WORLD, every=True)
    laws.add_argument("--steps", type=int_option(1), default=None,
                      help="steps per run, ≥ 1 (default: the scenario's length)")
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
    """Run the command line; exit status 0, or 2 with a one-line message for a bad argument (argparse
    prints usage and exits 2 itself for a malformed one)."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a == "--" or a.endswith("=--") for a in argv):  # argparse turns '--' into an empty list
        parser.error("unexpected '--': no command takes positional arguments, and '--' is no value")
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:  # bad input found by the command (policy files, outputs, values)
        print(f"{parser.prog} {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
