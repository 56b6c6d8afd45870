"""The README is a front door whose links resolve; the pages it points to say where runs go, how to get
the checkpoints their commands use, and what a run costs."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
RUNS = (REPO / "docs" / "runs.md").read_text()
EVALUATION = (REPO / "docs" / "evaluation.md").read_text()


def test_runs_page_names_the_multirun_folders_and_their_hash():
    assert "runs/multirun/<env>-<reward>/<algo>/seed<seed>-<hash>/" in RUNS
    from code_torchrl.config import BUDGET_KEYS, HASH_NEUTRAL

    assert all(f"`{key}`" in RUNS for key in BUDGET_KEYS)  # the keys the hash leaves out
    assert all(f"`{key}=" in RUNS for key in HASH_NEUTRAL)  # the keys that stay out of it at their old value


def test_every_checkpoint_the_evaluation_page_evaluates_is_made_by_a_command_before_it():
    lines = EVALUATION.splitlines()
    evaluated = [i for i, line in enumerate(lines)
                 if "code-eval" in line and "runs/3u2o-ave/code/seed0/checkpoint.pt" in line]
    assert evaluated
    for i in evaluated:
        assert any("code-train +preset=3u2o" in earlier for earlier in lines[:i]), lines[i]
    assert "bench/reaction_time.py" in EVALUATION
    assert "3U2O one that the Table 2 comparison and `bench/reaction_time.py` use" in EVALUATION


def test_runs_page_states_the_disk_cost_of_a_run():
    assert "Disk per run" in RUNS and "KB per episode" in RUNS


def test_the_vmas_example_has_its_own_extra():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert [dep for dep in extras["vmas"] if dep.startswith("vmas")]
    assert '".[vmas]"' in (REPO / "examples" / "vmas_navigation.py").read_text()
    assert "vmas" in (REPO / "Makefile").read_text().split("EXTRAS  ?=")[1].splitlines()[0]


def test_the_readme_is_a_front_door():
    lines = README.splitlines()
    assert len(lines) <= 150
    assert "make train" in "\n".join(lines[:10]) and "make test" in "\n".join(lines[:10])
    results = README.split("## Results", 1)[1].split("\n## ", 1)[0].splitlines()
    start = next(i for i, line in enumerate(results) if line.startswith("| scenario | controller | shield | success |"))
    rows = [line for line in results[start + 2:] if line.startswith("|")]
    assert 1 <= len(rows) <= 8 and all(line.startswith("|") for line in results[start:start + 2 + len(rows)])
    for page in sorted((REPO / "docs").glob("*.md")):
        assert f"](docs/{page.name})" in README, page.name
    assert "](docs/results/index.md)" in README


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: link targets dropped, lower case, punctuation removed, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    found, seen, fence = set(), {}, False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fence = not fence
            continue
        heading = None if fence else re.match(r"^#{1,6}\s+(.*)$", line)
        if heading:
            slug = _slug(heading.group(1))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            found.add(slug if count == 0 else f"{slug}-{count}")
    return found


def test_every_relative_link_of_the_readme_and_the_docs_resolves():
    broken = []
    for page in [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]:
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"^[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists() or (anchor and dest.suffix == ".md" and anchor not in _anchors(dest)):
                broken.append(f"{page.relative_to(REPO)}: {target}")
    assert not broken, broken
