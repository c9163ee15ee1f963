"""The package as a user installs and cites it: the licence and citation files, the ``fire-vla``
command, and the recipe run from inside a checkout of verl's repository."""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT.parent / "shared" / "paper" / "fire_vla.tex"   # shared/ lies beside the checkout (README)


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
    author, affiliation = (_latex_text(part) for part in re.search(r"\\author\{(.*?)\}\n", tex, re.S)
                           .group(1).split("\\\\"))
    assert paper["title"] == title
    assert [(a["given-names"], a["family-names"], a["affiliation"]) for a in paper["authors"]] == \
        [(*author.split(" ", 1), affiliation)]
