"""Every fenced ``python`` snippet of README.md runs as pasted.

The README is read when the tests run, so every snippet in it is covered, whoever wrote it.
Each snippet runs in a fresh ``python`` subprocess twice: as a script, and line by line
through the interactive console (what pasting into ``python`` does), where a block must end
with a blank line before the next dedented statement. A snippet that continues the one before
it says so on the line before its fence with ``<!-- snippet: continues the previous one -->``;
it then runs after that one, in the same process.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CONTINUES = "<!-- snippet: continues the previous one -->"
FENCE = re.compile(r"^```(\S*)[ \t]*$")

# Feeds stdin to the interactive console line by line, as the REPL does with a paste; exits 1
# at the first exception or syntax error (the REPL would print it and carry on).
CONSOLE_DRIVER = textwrap.dedent(
    """
    import code, sys

    class Strict(code.InteractiveConsole):
        def showsyntaxerror(self, filename=None, **kwargs):
            super().showsyntaxerror(filename)
            sys.exit(1)

        def showtraceback(self):
            super().showtraceback()
            sys.exit(1)

    console = Strict()
    for line in sys.stdin.read().splitlines():
        console.push(line)
    if console.push(""):  # the Enter a user presses after the paste
        sys.exit("incomplete input at the end of the snippet")
    """
)


def snippets(text: str) -> list[tuple[int, str, bool]]:
    """``(line number, code, continues the previous one)`` of every ```python block of ``text``."""
    found, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m is None:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and lines[j].rstrip() != "```":
            j += 1
        if j == len(lines):
            raise ValueError(f"{README.name}:{i + 1}: code fence never closed")
        if m.group(1) == "python":
            prev = lines[i - 1].strip() if i > 0 else ""
            found.append((i + 1, "\n".join(lines[i + 1 : j]) + "\n", prev == CONTINUES))
        i = j + 1
    return found


def programs(text: str) -> list[tuple[int, str]]:
    """Each snippet with the snippets it continues before it: ``(line number, code)``."""
    out: list[tuple[int, str]] = []
    for line, code, continues in snippets(text):
        if continues:
            if not out:
                raise ValueError(f"{README.name}:{line}: the first snippet cannot continue a previous one")
            code = out[-1][1] + "\n" + code
        out.append((line, code))
    return out


def run_python(args: list[str], stdin: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.update(SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, *args], input=stdin, capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=300)


def pasted(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return run_python(["-c", CONSOLE_DRIVER], code, cwd)


PROGRAMS = programs(README.read_text(encoding="utf-8"))


def test_the_readme_has_python_snippets():
    assert len(PROGRAMS) >= 3


@pytest.mark.parametrize(("line", "code"), PROGRAMS, ids=[f"README.md:{line}" for line, _ in PROGRAMS])
def test_snippet_runs_as_pasted(line, code, tmp_path):
    script = run_python(["-"], code, tmp_path)
    assert script.returncode == 0, f"README.md:{line} fails as a script:\n{script.stderr}"
    repl = pasted(code, tmp_path)
    assert repl.returncode == 0, f"README.md:{line} fails pasted into python:\n{repl.stderr}"


# --- the checker itself ------------------------------------------------------------------


def test_paste_check_rejects_a_block_without_its_blank_line(tmp_path):
    # the README's baseline snippet once read like this: fine as a script, a SyntaxError pasted
    code = "total = 0\nfor i in range(3):\n    total += i\nprint(total)\n"
    assert run_python(["-"], code, tmp_path).returncode == 0
    result = pasted(code, tmp_path)
    assert result.returncode == 1 and "SyntaxError" in result.stderr
    assert pasted(code.replace("\nprint", "\n\nprint"), tmp_path).returncode == 0


def test_paste_check_rejects_an_undefined_name(tmp_path):
    result = pasted("obs = env.reset(seed=0)\n", tmp_path)
    assert result.returncode == 1 and "NameError" in result.stderr


def test_snippets_are_extracted_with_their_continuations():
    text = "\n".join([
        "```python", "a = 1", "```", "```bash", "echo no", "```",
        CONTINUES, "```python", "b = a + 1", "```", "```python", "c = 3", "```",
    ])
    assert [(line, continues) for line, _, continues in snippets(text)] == [(1, False), (8, True), (11, False)]
    assert [code for _, code in programs(text)] == ["a = 1\n", "a = 1\n\nb = a + 1\n", "c = 3\n"]
    with pytest.raises(ValueError, match="never closed"):
        snippets("```python\nx = 1\n")
