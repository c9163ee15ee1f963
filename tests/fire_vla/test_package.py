"""The package as a user installs and cites it: the licence and citation files, the ``fire-vla``
command, and the recipe run from inside a checkout of verl's repository."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT.parent / "shared" / "paper" / "fire_vla.tex"  # shared/ lies beside the checkout (README)


def test_licence_is_apache_2_in_the_file_and_the_installed_metadata():
    assert (ROOT / "LICENSE").read_text().split()[:4] == ["Apache", "License", "Version", "2.0,"]
    meta = importlib.metadata.metadata("fire-vla")
    assert meta["License-Expression"] == "Apache-2.0"
    assert "LICENSE" in meta.get_all("License-File")


def _latex_text(tex: str) -> str:
    return " ".join(re.sub(r"\\\\|\\xspace|[{}]", " ", tex).split())


def test_citation_names_the_paper_and_the_software():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["license"] == "Apache-2.0"
    assert cff["version"] == importlib.metadata.version("fire-vla")
    paper = cff["preferred-citation"]
    assert paper["type"] == "article"
    if not PAPER.exists():
        pytest.skip(f"the paper's source is not at {PAPER}")
    tex = PAPER.read_text()
    title = _latex_text(re.search(r"\\title\{(.*?)\}\n", tex, re.S).group(1))
    author, affiliation = (
        _latex_text(part) for part in re.search(r"\\author\{(.*?)\}\n", tex, re.S).group(1).split("\\\\")
    )
    assert paper["title"] == title
    assert [(a["given-names"], a["family-names"], a["affiliation"]) for a in paper["authors"]] == [
        (*author.split(" ", 1), affiliation)
    ]


def _command(*args, cwd: Path, tmp: Path, module: bool = False):
    """``fire-vla ARGS`` (the installed console script) or ``python -m recipe.fire_vla ARGS`` run as
    a user runs them: from ``cwd``, without PYTHONPATH, with a temp dir of the test's own."""
    tmp.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"TMPDIR": str(tmp)}
    head = [sys.executable, "-m", "recipe.fire_vla"] if module else [str(FIRE_VLA)]
    return subprocess.run([*head, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


FIRE_VLA = Path(sys.executable).parent / "fire-vla"  # where pip puts the console script of this venv
BAD = ["trainer.updates=-1"]
BAD_LINE = "config error: trainer.updates: expected an integer in [0, inf), got -1"


def test_the_fire_vla_command_is_the_module_entry(tmp_path):
    """``fire-vla`` is installed and reads the same configs from any directory: the same help and
    the same one-line error as ``python -m recipe.fire_vla``."""
    assert FIRE_VLA.exists(), f"no console script at {FIRE_VLA}: reinstall the package (make setup)"
    command, module = (_command(*BAD, cwd=tmp_path, tmp=tmp_path / "tmp", module=m) for m in (False, True))
    assert command.returncode == module.returncode == 1
    assert command.stderr.strip() == module.stderr.strip() == BAD_LINE
    shown = _command("--help", cwd=tmp_path, tmp=tmp_path / "tmp")
    assert shown.returncode == 0 and shown.stdout.startswith("fire-vla: FIRE-VLA's jobs")
    for group in ("algorithm=fire|grpo", "preset=demo|smoke|paper", "task=driving|reaching"):
        assert group in shown.stdout, group


def _verl_checkout(root: Path, package_init: bool = False) -> Path:
    """verl's repository layout: ``recipe/`` is a folder of its own (the verl-recipe submodule),
    without ``__init__.py`` at its top (verl b178a3c and its tags v0.3 to v0.7), holding recipes
    that are packages (``recipe/dapo/``, run as ``python -m recipe.dapo.main_dapo``).
    ``package_init``: the same with an ``__init__.py`` on top, which verl's layout never has."""
    (root / "recipe" / "dapo").mkdir(parents=True)
    (root / "recipe" / "README.md").write_text("verl recipes\n")
    (root / "recipe" / "dapo" / "__init__.py").write_text("")
    (root / "recipe" / "dapo" / "main_dapo.py").write_text("print('dapo from', __file__)\n")
    if package_init:
        (root / "recipe" / "__init__.py").write_text("")
    return root


def test_from_a_verl_checkout_both_recipes_import(tmp_path):
    checkout = _verl_checkout(tmp_path / "verl")
    for module in (False, True):  # ours, by either name, with its own configs
        bad = _command(*BAD, cwd=checkout, tmp=tmp_path / "tmp", module=module)
        assert (bad.returncode, bad.stderr.strip()) == (1, BAD_LINE), bad.stderr
    # verl's recipes and ours in one process: the checkout's folder and the installed package
    both = subprocess.run(
        [
            sys.executable,
            "-c",
            "import recipe.dapo, recipe.fire_vla.config as c; print(recipe.dapo.__file__); print(c.__file__)",
        ],
        cwd=checkout,
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )
    assert both.returncode == 0, both.stderr
    assert both.stdout.split() == [
        str(checkout / "recipe" / "dapo" / "__init__.py"),
        str(ROOT / "recipe" / "fire_vla" / "config.py"),
    ]
    dapo = subprocess.run([sys.executable, "-m", "recipe.dapo.main_dapo"], cwd=checkout, capture_output=True, text=True)
    assert dapo.stdout.strip() == f"dapo from {checkout / 'recipe' / 'dapo' / 'main_dapo.py'}"
    # the installed package names recipe.fire_vla itself, so a recipe/ that is a package of its own
    # (not verl's layout) hides ours from neither
    other = _verl_checkout(tmp_path / "other", package_init=True)
    bad = _command(*BAD, cwd=other, tmp=tmp_path / "tmp", module=True)  # (the command never reads cwd)
    assert (bad.returncode, bad.stderr.strip()) == (1, BAD_LINE), bad.stderr


def test_a_run_from_a_verl_checkout(tmp_path):
    """SFT and one GRPO update (its Ray workers import the recipe too), run from inside the
    checkout, write this recipe's models under run_dir."""
    checkout, run = _verl_checkout(tmp_path / "verl"), tmp_path / "run"
    smoke = ["preset=smoke", f"run_dir={run}"]
    sft = _command("stage=sft", *smoke, cwd=checkout, tmp=tmp_path / "tmp", module=True)
    assert sft.returncode == 0, sft.stderr[-3000:]
    grpo = _command("algorithm=grpo", "trainer.updates=1", *smoke, cwd=checkout, tmp=tmp_path / "tmp")
    assert grpo.returncode == 0, grpo.stderr[-3000:]
    assert json.loads((run / "grpo" / "done.json").read_text())["updates"] == 1
    for model, title in (
        (run / "sft" / "model", "# FIRE-VLA common SFT checkpoint"),
        (run / "grpo" / "model", "# GRPO baseline (`grpo`)"),
    ):
        assert (model / "model.safetensors").exists() and title in (model / "README.md").read_text()
    assert not list(checkout.rglob("*.json")), "the run wrote into the verl checkout"


def test_pre_commit_runs_what_make_lint_and_ci_run():
    """The hooks are the Makefile's lint commands (the venv's pinned ruff), and .ci/run calls make lint."""
    hooks = yaml.safe_load((ROOT / ".pre-commit-config.yaml").read_text())["repos"][0]["hooks"]
    entries = [h["entry"].replace(" --force-exclude", "") for h in hooks]
    make = (ROOT / "Makefile").read_text()
    lint = make[make.index("\nlint:") + 1 :].split("\n\n")[0]
    assert [e.replace(".venv/bin/", "$(VENV)/bin/") + " ." for e in entries] == [
        line.strip() for line in lint.splitlines()[1:]
    ]
    assert "make lint" in (ROOT / ".ci" / "run").read_text()
