# `pre-commit install` once; each commit then runs what `make lint` and .ci/run run: the pinned ruff
# of the project's venv (make setup; constraints.txt) with pyproject.toml's settings, no download.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
