"""Fuzzing the command line the way a careless user would: hostile numbers and paths for every
subcommand's options.

Whatever the arguments, a command exits 0 having written what it says, or exits 2 with a one-line
``error:`` message (argparse's usage errors included), and never shows a traceback. Valid values are
kept tiny (a few steps, one seed) so that every example runs in well under a second or two.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formation_env.apps.cli import main

#: examples per subcommand: bounded in CI; ``FUZZ_EXAMPLES=500 pytest tests/test_cli_fuzz.py`` digs deeper
_SCALE = int(os.environ.get("FUZZ_EXAMPLES", "60")) / 60


def _fuzz(examples: int) -> settings:
    return settings(max_examples=max(1, round(examples * _SCALE)), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


#: hostile texts for a numeric option, whatever it means
_HOSTILE = st.one_of(
    st.integers(max_value=0).map(str),
    st.integers(min_value=-(2**70), max_value=-(2**60)).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "-1e309", "", " ", "0x10", "3.5", "1e2", "one", "--", "-", "١",
                     "1_0", "0b1", "+1", "-0", "5 5", "\x00", "🤖"]),
    st.text(max_size=6),
)


def _too_big(text: str, limit: float) -> bool:
    """Whether ``text`` parses as a number above ``limit`` (a run that long is valid but slow)."""
    try:
        value = float(text)
    except (ValueError, OverflowError):
        return False
    return math.isfinite(value) and value > limit


def number(valid: st.SearchStrategy, limit: float) -> st.SearchStrategy[str]:
    """The text of a numeric option: a valid (small) value or a hostile one that is not a long run."""
    return st.one_of(valid.map(str), _HOSTILE.filter(lambda text: not _too_big(text, limit)))


def path(suffixes: tuple[str, ...]) -> st.SearchStrategy[str]:
    """An output path relative to a scratch folder holding a file ``file`` and a folder ``dir.gif``."""
    name = st.text(st.characters(codec="utf-8", exclude_characters="/\x00"), min_size=1, max_size=8)
    return st.one_of(
        st.sampled_from(["", ".", "file", "file/sub", "dir.gif", "new/deep", "/proc/forbidden", "a\x00b"]),
        st.builds(lambda n, s: n + s, name, st.sampled_from([*suffixes, ".txt", "", ".GIF"])),
        st.builds(lambda s: "file/x" + s, st.sampled_from(suffixes or ("",))),
    )


def _option(flag: str, value: str) -> list[str]:
    """``--flag=value`` (so a value that starts with ``-`` is a value, not an option)."""
    return [f"{flag}={value}"]


def run(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` in a scratch folder: exit code, stdout, stderr. Any exception escapes (a failure)."""
    out, err = io.StringIO(), io.StringIO()
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as scratch:
        os.chdir(scratch)
        try:
            (Path(scratch) / "file").write_text("a file, not a folder")
            (Path(scratch) / "dir.gif").mkdir()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = main(argv)
                except SystemExit as exit_info:
                    code = exit_info.code
        finally:
            os.chdir(cwd)
    return code, out.getvalue(), err.getvalue()


def check(argv: list[str]) -> None:
    code, out, err = run(argv)
    assert code in (0, 2), (argv, code, err)
    assert "Traceback" not in err + out, (argv, err)
    if code == 2:
        assert "error:" in err, (argv, err)
    else:
        assert out.strip(), argv  # a finished command says what it did


@_fuzz(40)
@given(
    max_cycles=number(st.integers(1, 4), 4),
    seed=number(st.one_of(st.integers(0, 3), st.just(2**64), st.just(10**30)), 10**40),
    out=path((".gif", ".png")),
    plot=st.one_of(st.none(), path((".png", ".pdf", ".svg"))),
    policy=st.sampled_from(["nf", "zero", "random", "lpsi", "learned", "x.npz", "telepathy", "", "a=nf", "ll+ff"]),
    show=st.booleans(),
)
def test_demo_never_shows_a_traceback(max_cycles, seed, out, plot, policy, show):
    argv = ["demo", "--dynamics", "kinematic", "--quiet", *_option("--max-cycles", max_cycles),
            *_option("--seed", seed), *_option("--out", out), *_option("--policy", policy)]
    argv += [] if plot is None else _option("--plot", plot)
    argv += ["--show"] if show else []
    check(argv)


@_fuzz(30)
@given(
    length=st.one_of(
        st.tuples(st.just("--max-cycles"), number(st.integers(1, 3), 3)),
        st.tuples(st.just("--seconds"), number(st.sampled_from([0.05, 0.1, 0.01, 1e-9]), 0.15)),
    ),
    seeds=number(st.just(1), 1),
    workers=number(st.just(1), 1),
    out=path(()),
    policies=st.lists(st.sampled_from(["zero", "random", "x=zero", "y=random", "telepathy", "x.npz", "", "="]),
                      min_size=1, max_size=2),
)
def test_compare_never_shows_a_traceback(length, seeds, workers, out, policies):
    argv = ["compare", "--suite", "quick", "--dynamics", "kinematic", "--no-plots", "--quiet",
            *_option(*length), *_option("--seeds", seeds), *_option("--workers", workers), *_option("--out", out)]
    for policy in policies:
        argv += _option("--policy", policy)
    check(argv)


@_fuzz(20)
@given(steps=number(st.integers(1, 3), 3), out=path(()))
def test_compare_laws_never_shows_a_traceback(steps, out):
    argv = ["compare-laws", "--scenario", "mirror", "--policy", "nf", "--dynamics", "kinematic", "--quiet",
            *_option("--steps", steps), *_option("--out", out)]
    check(argv)


@_fuzz(12)
@given(steps=number(st.integers(1, 3), 3), out=path(()))
def test_reproduce_paper_never_shows_a_traceback(steps, out):
    check(["reproduce-paper", "--dynamics", "kinematic", "--quiet", *_option("--steps", steps),
           *_option("--out", out)])
