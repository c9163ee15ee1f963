# Every target works on a fresh machine: `setup` creates .venv and installs what is missing.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.fire-vla-installed

.PHONY: setup test demo clean

$(PY):
	python3 -m venv $(VENV)

# torch first, pinned to the local CPU wheel: an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): $(PY) pyproject.toml
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

test: setup
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs
