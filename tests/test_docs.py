"""The documentation speaks of the repository only, its links resolve, and what
``docs/navigation-function.md`` states about the code holds."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

import baselines.barriers as barriers
import baselines.desai as desai
import baselines.navigation as navigation
import baselines.nf_policy as nf_policy
import formation_env.apps.paper as paper
import formation_env.geometry as geometry
from baselines import NavigationFunctionPolicy
from baselines.nf_policy import FollowerController
from formation_env import FormationSpec

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "navigation-function.md"
SKIP_DIRS = {"node_modules", "build", "dist", "compare_results", "runs", "__pycache__"}


def repository_files(*suffixes: str) -> list[Path]:
    """The repository's files ending in ``suffixes``, without hidden, build or output folders."""
    out = []
    for path in sorted(ROOT.rglob("*")):
        rel = path.relative_to(ROOT)
        if any(part.startswith(".") or part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        if path.is_file() and path.suffix in suffixes:
            out.append(path)
    return out


MARKDOWN = repository_files(".md")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)|!\[[^\]]*\]\(([^)\s]+)\)")


def relative_links(text: str) -> list[str]:
    """Targets of the markdown links and images of ``text`` that point into the repository."""
    targets = [a or b for a, b in LINK.findall(text)]
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:|^#", t)]


def test_docs_exist_and_are_found():
    names = {p.relative_to(ROOT).as_posix() for p in MARKDOWN}
    assert {"README.md", "docs/navigation-function.md", "baselines/trained/README.md"} <= names


@pytest.mark.parametrize("md", MARKDOWN, ids=[p.relative_to(ROOT).as_posix() for p in MARKDOWN])
def test_relative_links_resolve_inside_the_repository(md):
    for target in relative_links(md.read_text(encoding="utf-8")):
        path = (md.parent / target.split("#", 1)[0]).resolve()
        assert path.is_relative_to(ROOT), f"{md.relative_to(ROOT)}: link {target!r} leaves the repository"
        assert path.exists(), f"{md.relative_to(ROOT)}: link {target!r} points to nothing"


def test_link_finder_sees_what_it_must():
    text = "[a](docs/x.md) ![i](fig.png) [w](https://example.org) [s](#sec) [b](../out.md#top)"
    assert relative_links(text) == ["docs/x.md", "fig.png", "../out.md#top"]


# the repository's prose and source, but this file (it spells the patterns out); recorded run
# data (.json, .csv) is provenance, not prose, and is not read here
TEXT_FILES = [p for p in repository_files(".md", ".py", ".toml", ".txt", ".cfg") if p != Path(__file__)]
OUTSIDE = [
    (re.compile(r"/work/"), "an absolute path of a development machine"),
    (re.compile(r"shared/(spec|notes|paper)"), "a document outside the repository"),
    (re.compile(r"(?<![\w/])\.\./(?:\.\./)*[\w-]+/"), "a path above the repository"),
    (re.compile(r"(?<!docs/)navigation-function\.md"), "the controller's document without its folder"),
    (re.compile(r"\bthe specification\b|\bspec §|\bthe spec's\b", re.I), "a specification the repository lacks"),
]


@pytest.mark.parametrize("path", TEXT_FILES, ids=[p.relative_to(ROOT).as_posix() for p in TEXT_FILES])
def test_text_refers_only_to_the_repository(path):
    text = path.read_text(encoding="utf-8", errors="replace")
    for pattern, what in OUTSIDE:
        m = pattern.search(text)
        assert m is None, f"{path.relative_to(ROOT)}: {what}: {m.group(0)!r}"


def test_outside_patterns_catch_what_they_must():
    bad = ["see /work/shared/spec/x.md", "follows ``navigation-function.md`` §3", "(spec §5)",
           "where the specification says", "../paper/p.txt"]
    good = ["follows ``docs/navigation-function.md`` §3", "env.unwrapped.spec", "FormationSpec"]
    assert all(any(p.search(t) for p, _ in OUTSIDE) for t in bad)
    assert not any(p.search(t) for p, _ in OUTSIDE for t in good)


# --- docs/navigation-function.md against the code ---------------------------------------------

DOC_TEXT = DOC.read_text(encoding="utf-8")
NAMESPACE = {
    "geometry": geometry, "barriers": barriers, "navigation": navigation, "nf_policy": nf_policy,
    "paper": paper, "desai": desai, "FollowerController": FollowerController,
    "NavigationFunctionPolicy": NavigationFunctionPolicy, "FormationSpec": FormationSpec,
}


def test_every_code_name_in_the_doc_exists():
    dotted = set(re.findall(r"`([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)`", DOC_TEXT))
    named = [n for n in dotted if n.split(".")[0] in NAMESPACE]
    assert len(named) >= 20  # the doc names the function behind each formula
    for name in named:
        obj = NAMESPACE[name.split(".")[0]]
        for attr in name.split(".")[1:]:
            assert hasattr(obj, attr), f"docs/navigation-function.md names `{name}`, which does not exist"
            obj = getattr(obj, attr)
    modules = (geometry, barriers, navigation, nf_policy, paper)
    for name in set(re.findall(r"`([A-Z][A-Z_]{2,}[A-Z0-9_]*|[A-Z][a-z]+(?:[A-Z][a-z]+)+|Gains)`", DOC_TEXT)):
        assert any(hasattr(m, name) for m in modules) or name in NAMESPACE, f"`{name}` does not exist"
    for path in set(re.findall(r"`((?:formation_env|baselines|tests|benchmarks|docs)/[\w/.-]+)`", DOC_TEXT)):
        assert (ROOT / path).exists(), f"docs/navigation-function.md names {path}, which does not exist"


def equilateral(L: float, h: float, d: float, clearance: str = "paper", a_in: str = "paper"):
    p1 = (-L * math.cos(math.pi / 6), L / 2)
    p2 = (-L * math.cos(math.pi / 6), -L / 2)
    return barriers.two_parent_geometry(p2, (p2[0] - p1[0], p2[1] - p1[1]), h, d, True, clearance, a_in)


def test_doc_inside_feasibility_is_h_below_a_fifth_of_the_side():
    for L in (0.3, 0.5, 1.0):
        equilateral(L, 0.199 * L, 0.04)
        with pytest.raises(ValueError, match="l_indes"):
            equilateral(L, 0.201 * L, 0.04)


def test_doc_safe_clearance_needs_a_larger_triangle():
    equilateral(0.70, 0.0475, 0.04, "safe")
    with pytest.raises(ValueError, match="inside function infeasible"):
        equilateral(0.65, 0.0475, 0.04, "safe")


def test_doc_far_side_gaps_of_the_inside_barrier():
    g = equilateral(0.5, 0.0475, 0.04)
    assert (g.a_in - g.rc) / 2 == pytest.approx(0.014, abs=0.0005)  # "about 1.4 cm"
    u = equilateral(0.5, 0.0475, 0.04, a_in="uniform")
    assert (u.a_in - u.rc) / 2 == pytest.approx(0.0475)  # uniform: h from r_b
    assert g.l_indes == pytest.approx(g.l21des + g.l10des / 2) and g.a_out == pytest.approx(g.l10des + 2 * 0.0475)


def test_doc_barrier_rates_are_the_derivative_or_share_its_sign():
    a, b, l_des, ka, kb, eps = 0.28, 0.84, 0.75, 0.05, 0.02, 1e-7
    for l in (0.3, 0.5, 0.7, 0.76, 0.8, 0.83):
        fd = (navigation.ring_barrier(l + eps, a, b, l_des, ka, kb)
              - navigation.ring_barrier(l - eps, a, b, l_des, ka, kb)) / (2 * eps)
        exact = navigation.ring_barrier_rate(l, a, b, l_des, ka, kb, "gradient")
        assert exact == pytest.approx(fd, rel=1e-5)  # f_in' = l̃ (1 + ka/(l − a) + kb/(b − l))
        assert navigation.ring_barrier_rate(l, a, b, l_des, ka, kb, "product") * exact > 0
        fd1 = (navigation.lower_barrier(l + eps, a, l_des, ka) - navigation.lower_barrier(l - eps, a, l_des, ka)) / (
            2 * eps)
        assert navigation.lower_barrier_rate(l, a, l_des, ka) == pytest.approx(fd1, rel=1e-5)


def test_doc_default_barrier_and_lfs_equilibrium_of_the_paper_scenario():
    one = barriers.one_parent_geometry((-0.25 * math.sqrt(3), 0.25), 0.05, 0.04)
    assert one.a == pytest.approx(0.14)  # 2h + d
    assert barriers.one_parent_geometry((0.0, -0.5), 0.05, 0.04, parent_is_leader=False).a == pytest.approx(0.18)
    eq = paper.lfs_equilibrium(one.l_des, one.psi_des, one.a, 0.1, 0.1)
    assert round(eq.error, 4) == 0.0255
    assert "0.0255 m" in DOC_TEXT and "h < L / 5" in DOC_TEXT and "1.4 cm" in DOC_TEXT


def test_doc_saturation_keeps_the_direction():
    v, w, factor = navigation.saturate(2.0, 30.0, 0.5, 6.0, "scale")
    assert factor == pytest.approx(0.2) and (v, w) == pytest.approx((0.4, 6.0))
