# Every target that runs code depends on the virtual environment, so a fresh
# clone needs nothing but `make demo` or `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test demo bench bench-readme paper soak clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# a real ground station for the tests, headless: its GUI dependencies (vtk, opencv) not installed
	$(PY) -m pip install --quiet --no-deps MAVProxy==1.8.75
	# the project's bytecode now, as pip does for a non-editable install: else the suite's
	# first processes each compile every module they import (~0.1 s of CPU a process)
	$(PY) -m compileall -q autopilot plant_emulator drivers shipbase shiphil tests benchmarks
	touch $(STAMP)

# four workers on two cores: the live tests wait more than they compute (realtime
# runs, a vessel's stale limit, Ray's start), so the extra workers fill the gaps
# (measured here: -n 3 2:41, -n 4 1:53-2:03, -n 5 2:20; on 2026-12-21, a slower host and
# more live tests: -n 2 3:29, -n 3 2:51-3:40, -n 4 2:36-3:55); a file (and its module
# fixtures) stays on one worker, and the files go out longest first
# (tests/conftest.py FILE_SECONDS; --no-loadscope-reorder keeps that order)
test: $(STAMP)
	$(PY) -m pytest -q -n 4 --dist loadfile --no-loadscope-reorder

demo: $(STAMP)
	$(VENV)/bin/shiphil demo

# every number also goes to benchmarks/results/latest.json, and the README's
# benchmark tables are rendered from it
bench: $(STAMP)
	$(PY) benchmarks/run.py
	$(PY) benchmarks/readme_table.py

bench-readme: $(STAMP)
	$(PY) benchmarks/readme_table.py

# long runs watching memory, fds and file sizes (benchmarks/soak.py); not part of `make test`
SOAK_ARGS ?=
soak: $(STAMP)
	$(PY) benchmarks/soak.py $(SOAK_ARGS)

paper: $(STAMP)
	$(VENV)/bin/shiphil paper --out docs/paper --runs runs/paper

clean:
	rm -rf $(VENV) runs .pytest_cache
