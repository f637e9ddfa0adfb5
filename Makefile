# Every target that runs code depends on the virtual environment, so a fresh
# clone needs nothing but `make demo` or `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test demo bench paper clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/shiphil demo

bench: $(STAMP)
	$(PY) benchmarks/run.py

paper: $(STAMP)
	$(VENV)/bin/shiphil paper --out docs/paper --runs runs/paper

clean:
	rm -rf $(VENV) runs .pytest_cache
