"""What every benchmark script shares: machine facts and writing its section of RESULTS.md."""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import os
import platform
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"


def version(dist: str) -> str:
    """The installed version of a distribution, or ``"not installed"``."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_facts(*packages: str) -> list[tuple[str, str]]:
    """``(name, value)`` rows of the machine: platform, CPU, Python, then the versions of ``packages``."""
    return [
        ("platform", platform.platform()),
        ("cpu", f"{cpu_model()}, {os.cpu_count()} logical CPUs"),
        ("python", f"{platform.python_implementation()} {platform.python_version()}"),
        *[(package, version(package)) for package in packages],
    ]


def section_head(name: str, title: str, machine: list[tuple[str, str]]) -> list[str]:
    """The first lines of benchmark ``name``'s section: its start marker, ``title``, the date and
    the ``machine`` rows as a list."""
    return [
        markers(name)[0],
        f"## {title}",
        "",
        f"Date: {_dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
        "",
        "Machine:",
        "",
        *[f"- {k}: {v}" for k, v in machine],
    ]


def section_foot(name: str, command: str) -> list[str]:
    """The last lines of benchmark ``name``'s section: the ``command`` that reproduces it and its end marker."""
    return ["Reproduce (from the repository root):", "", "```", command, "```", markers(name)[1]]


def markers(name: str) -> tuple[str, str]:
    """The start and end markers of benchmark ``name``'s section."""
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def write_section(name: str, section: str, path: Path = RESULTS) -> None:
    """Replace benchmark ``name``'s section of ``path`` (between its markers) with ``section``,
    or append it; every other section is kept."""
    start_mark, end_mark = markers(name)
    if path.exists():
        old = path.read_text(encoding="utf-8")
        start, end = old.find(start_mark), old.find(end_mark)
        if start != -1 and end > start:
            new = old[:start] + section.rstrip("\n") + old[end + len(end_mark):]
        else:
            new = old.rstrip("\n") + "\n\n" + section
    else:
        new = "# Benchmark results\n\n" + section
    path.write_text(new, encoding="utf-8")
