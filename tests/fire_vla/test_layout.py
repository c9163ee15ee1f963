"""The architecture the folders promise: arrows point down (no import cycle among the project's
modules, counting imports inside functions), and the plugin outside ``integrations/`` loads no
framework."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("fire_plugin", "recipe")
FRAMEWORKS = ("ray", "hydra", "omegaconf", "transformers", "verl")


def _modules() -> dict[str, Path]:
    """Every project module name -> its file."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports anywhere in its file (top level or inside a function)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            targets.add(base)
            targets.update(f"{base}.{alias.name}" for alias in node.names)  # `from . import module`
    return {t for t in targets if t in modules and t != name}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a module path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_cycle_finder_reports_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle_among_project_modules():
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert "recipe.fire_vla.data.splits" in graph["recipe.fire_vla.tasks.driving"]  # the graph sees imports
    assert _cycle(graph) is None


def test_plugin_outside_integrations_imports_no_framework():
    plugin = [name for name in _modules() if name.startswith("fire_plugin") and ".integrations" not in name]
    assert "fire_plugin.router" in plugin and "fire_plugin.hooks" in plugin
    code = (
        "import importlib, json, sys\n"
        f"for name in {plugin!r}: importlib.import_module(name)\n"
        f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {FRAMEWORKS!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


#: Test folders that follow an environment, not a package: each has its own make target.
SUITES = {"vllm_cpu": "recipe/fire_vla/engine/sampling/rollout_vllm.py on the real vLLM engine (make test-vllm)"}


def _code_packages() -> dict[str, Path]:
    """Folder name -> folder, for every folder of ``fire_plugin`` and ``recipe/fire_vla`` that holds code,
    itself or in its subfolders (engine/: its role folders sampling/, training/, ...)."""
    found: dict[str, list[Path]] = {}
    for root in (ROOT / "fire_plugin", ROOT / "recipe" / "fire_vla"):
        for folder in [root, *sorted(p for p in root.rglob("*") if p.is_dir())]:
            if folder.name != "__pycache__" and any(folder.rglob("*.py")):
                found.setdefault(folder.name, []).append(folder)
    twice = {name: paths for name, paths in found.items() if len(paths) > 1}
    assert not twice, f"package names must be unique for tests/<name> to say which one: {twice}"
    return {name: paths[0] for name, paths in found.items()}


def test_test_folders_mirror_the_code():
    """tests/<name>/ tests the package folder of that name (tests/fire_plugin, tests/integrations =
    fire_plugin/integrations, tests/fire_vla = recipe/fire_vla's own modules, tests/engine, ...);
    every package has its folder, or shares its parent's (engine/workers: tests/engine)."""
    packages = _code_packages()
    folders = {p.name for p in (ROOT / "tests").iterdir() if p.is_dir() and p.name not in ("__pycache__",)}
    strays = sorted(folders - set(packages) - set(SUITES))
    assert not strays, f"tests/ folders that name no package ({sorted(packages)}): {strays}"
    uncovered = sorted(
        str(path.relative_to(ROOT))
        for name, path in packages.items()
        if name not in folders and path.parent.name not in folders
    )
    assert not uncovered, f"packages without a tests/ folder of their name or their parent's: {uncovered}"
    loose = sorted(p.name for p in (ROOT / "tests").glob("test_*.py"))
    assert not loose, f"test files outside a package folder: {loose}"
    for suite, what in SUITES.items():
        assert (ROOT / "tests" / suite).is_dir(), f"SUITES names a missing folder tests/{suite} ({what})"
