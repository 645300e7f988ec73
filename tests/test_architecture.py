"""The layers of the house (README, "Architecture"), checked on the source tree.

* The import-linter contract in ``pyproject.toml`` holds: apps > baselines > hardware > recipe >
  env (``leader_follower_v0`` above its parts) > worlds > model > geometry, each importing only
  what lies below it.
* Every module of the library is named in that contract, so a new one cannot slip past it.
* No function-local import of our own modules dodges a cycle: a local import of ours is allowed
  only where the imported module needs an optional dependency (an extra) when it is imported.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("formation_env", "baselines")
#: what ``pip install formation-env`` brings: importing these is never a reason to defer
CORE = {"numpy", "gymnasium", "pettingzoo", "pymunk"}

tomllib = pytest.importorskip("tomllib", reason="Python 3.11+")
importlinter = pytest.importorskip("importlinter", reason="import-linter is in the 'test' extra")


def _contract() -> dict:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (contract,) = config["contracts"]
    return contract


def _lint(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the tree at ``root`` with its ``pyproject.toml``."""
    script = Path(sys.executable).with_name("lint-imports")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "importlinter.cli"]
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([*command, "--no-cache", "pyproject.toml"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_layer_contract_is_kept():
    result = _lint(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 kept, 0 broken" in result.stdout


def test_the_contract_fails_on_a_breach(tmp_path):
    """The same contract, on a copy of the tree where the geometry layer imports an application."""
    for package in OURS:
        for path in (ROOT / package).rglob("*.py"):
            target = tmp_path / path.relative_to(ROOT)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(path.read_text())
    geometry = tmp_path / "formation_env" / "geometry.py"
    geometry.write_text(geometry.read_text() + "\nimport formation_env.apps.cli  # a breach\n")
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    result = _lint(tmp_path)
    assert result.returncode != 0
    assert "formation_env.geometry -> formation_env.apps.cli" in result.stdout


def test_every_library_module_is_in_a_layer():
    named = set()
    for layer in _contract()["layers"]:
        for part in layer.replace(":", "|").split("|"):
            named.add(part.strip().strip("()"))
    modules = {
        f"formation_env.{p.stem if p.is_file() else p.name}"
        for p in (ROOT / "formation_env").iterdir()
        if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())
    }
    assert modules - named == set(), "add these modules to a layer of the contract in pyproject.toml"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources() -> dict[str, ast.Module]:
    return {_module_name(p): ast.parse(p.read_text()) for pkg in OURS for p in (ROOT / pkg).rglob("*.py")}


def _imported(node: ast.AST, module: str) -> list[str]:
    """Absolute names that an import statement imports (``from a import b`` gives ``a.b`` and ``a``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
        return [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    return []


def _top_level_imports(tree: ast.Module) -> list[ast.stmt]:
    out = []
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue  # never executed: annotations only
        elif isinstance(node, (ast.If, ast.Try)):  # guarded imports at module level
            out.extend(n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return out


def _type_checking_imports(tree: ast.Module) -> list[ast.stmt]:
    """Imports under ``if TYPE_CHECKING:`` at module level (annotations only, never executed)."""
    return [n for node in tree.body if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]


def _needs_an_extra(sources: dict[str, ast.Module]) -> set[str]:
    """Our modules whose import needs a package beyond the core ones (directly or through ours)."""
    optional: set[str] = set()
    changed = True
    while changed:
        changed = False
        for module, tree in sources.items():
            if module in optional:
                continue
            for node in _top_level_imports(tree):
                if isinstance(node, ast.ImportFrom) and node.module == "__future__":
                    continue
                for name in _imported(node, module):
                    root = name.split(".")[0]
                    if root in OURS:
                        hit = name in optional
                    else:
                        hit = root not in CORE and root not in sys.stdlib_module_names
                    if hit:
                        optional.add(module)
                        changed = True
                        break
                if module in optional:
                    break
    return optional


def test_no_function_local_import_of_our_modules_but_to_defer_an_extra():
    sources = _sources()
    optional = _needs_an_extra(sources)
    offenders = []
    for module, tree in sources.items():
        top = {id(n) for n in _top_level_imports(tree)}
        top |= {id(n) for n in _type_checking_imports(tree)}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or id(node) in top:
                continue
            names = [n for n in _imported(node, module) if n.split(".")[0] in OURS]
            targets = [n for n in names if n in sources]
            if targets and not any(t in optional for t in targets):
                offenders.append(f"{module}:{node.lineno} imports {', '.join(targets)}")
    assert offenders == [], "hoist these imports (or break the cycle they dodge):\n" + "\n".join(offenders)
