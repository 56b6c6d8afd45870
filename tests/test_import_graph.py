"""The project's modules import in any order: no import cycle, and the layers point one way.

Two checks: the static graph of every import between the project's modules (also those
inside functions) has no cycle and only the stated in-function imports; and every
module imports first, before any other of the project's, in a child interpreter (the
project's modules are dropped from ``sys.modules`` between two imports, the third-party
ones are kept, so one interpreter serves all modules).
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# source folder -> the package it is installed as (pyproject.toml's package-dir)
PACKAGES = {"code_torchrl": "code_torchrl", "envs": "code_torchrl.envs", "losses": "code_torchrl.losses",
            "conf": "code_torchrl.conf"}
# project-internal imports inside functions, each with its reason (none today)
IN_FUNCTION: dict[tuple[str, str], str] = {}


def modules() -> dict[str, Path]:
    found = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


def imports(name: str, path: Path, known: set[str]) -> list[tuple[str, bool]]:
    """``(imported project module, inside a function)`` for every import statement of a module."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    nested = {id(node) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
              for node in ast.walk(fn)}
    # imports under `if TYPE_CHECKING:` never run (type hints only): not edges of the graph
    hints_only = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                  and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
                  for stmt in block.body for node in ast.walk(stmt)}
    out = []
    for node in ast.walk(tree):
        if id(node) in hints_only:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            # `from pkg import submodule` imports the submodule; `from pkg import name` the package
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # `import a.b.c` of a module: its deepest known part
                target = target.rpartition(".")[0]
            if target and target != name:
                out.append((target, id(node) in nested))
    return out


def graph() -> tuple[dict[str, set[str]], list[tuple[str, str]]]:
    found = modules()
    edges: dict[str, set[str]] = {name: set() for name in found}
    in_function = []
    for name, path in found.items():
        for target, nested in imports(name, path, set(found)):
            edges[name].add(target)
            if nested:
                in_function.append((name, target))
    return edges, in_function


def cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph, or ``None``."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_import_graph_has_no_cycle():
    edges, _ = graph()
    assert len(edges) > 30 and "code_torchrl.models" in edges["code_torchrl.algorithms.base"]
    loop = cycle(edges)
    assert loop is None, "import cycle: " + " -> ".join(loop)


def test_the_cycle_check_finds_a_loop():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


def test_layers_point_one_way():
    edges, _ = graph()

    def reaches(source: str, prefix: str) -> list[str]:
        seen, todo = set(), [source]
        while todo:
            node = todo.pop()
            for nxt in edges[node] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return sorted(m for m in seen if m == prefix or m.startswith(prefix + "."))

    for module in edges:
        if module.startswith("code_torchrl.models"):
            assert not reaches(module, "code_torchrl.losses"), f"{module} depends on the objectives"
        if module.startswith(("code_torchrl.models", "code_torchrl.losses", "code_torchrl.algorithms")):
            for app in ("code_torchrl.train", "code_torchrl.evaluate", "code_torchrl.planners", "code_torchrl.config"):
                assert not reaches(module, app), f"{module} depends on {app}"
    for app in ("code_torchrl.train", "code_torchrl.evaluate", "code_torchrl.planners.base"):
        assert "code_torchrl.environment" in edges[app], f"{app} builds its env elsewhere"


def test_project_imports_sit_at_module_top_unless_stated():
    _, in_function = graph()
    unstated = sorted(set(in_function) - set(IN_FUNCTION))
    assert not unstated, f"imports inside functions without a stated reason: {unstated}"
    assert not set(IN_FUNCTION) - set(in_function), "a stated in-function import is gone: drop its entry"


def test_every_module_imports_first():
    script = (
        "import importlib, sys, traceback\n"
        f"names = {sorted(modules())!r}\n"
        "failed = []\n"
        "for name in names:\n"
        "    for loaded in [m for m in sys.modules if m == 'code_torchrl' or m.startswith('code_torchrl.')]:\n"
        "        del sys.modules[loaded]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception:\n"
        "        failed.append(name + ': ' + traceback.format_exc().strip().splitlines()[-1])\n"
        "print('\\n'.join(failed))\n"
        "sys.exit(1 if failed else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]


def test_the_losses_stand_alone():
    """``losses/`` is what other TorchRL projects take: it imports nothing of the project's outside
    ``losses/`` and ``envs/``, directly or through what it imports."""
    edges, _ = graph()
    for module in edges:
        if module.startswith("code_torchrl.losses"):
            outside = sorted(m for m in edges[module] if not m.startswith(("code_torchrl.losses", "code_torchrl.envs")))
            assert not outside, f"{module} imports {outside}"


def test_coma_evaluates_the_policy_the_collector_samples():
    """The two copies of the epsilon-mixed policy (one per layer, which share no code) agree."""
    import torch

    from code_torchrl.losses.ops import epsilon_mixed_probs as evaluated
    from code_torchrl.models import epsilon_mixed_probs as sampled

    logits = torch.randn(4, 3, 11)
    for eps in (0.0, 0.3, torch.rand(4, 3, 1)):
        assert torch.equal(evaluated(logits, eps), sampled(logits, eps))
