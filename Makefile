# Two entry points: `make demo` (the main job on the shipped model) and `make test` (the whole suite).
# Both create or reuse the virtual environment in .venv and install what they need.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The CPU build of torch that this project is developed and tested with; users elsewhere may install
# any torch>=2.1 (pyproject.toml) and get their platform's normal build.
TORCH  ?= torch==2.13.0

# Blender as a Python module for the add-on's headless test: bpy 4.5 needs Python 3.11 and pins
# numpy < 2, so it has a virtual environment of its own (the test skips, saying why, without it).
BLENDER_VENV ?= .venv-blender
BLENDER_PY   ?= python3.11
BPY          ?= bpy==4.5.*

.PHONY: demo test chromium blender clean mutation

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --disable-pip-version-check $(TORCH)
	$(VENV)/bin/pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dcmm demo --out out/demo

# Browser tests need a Chromium; install Debian's when it is missing (they skip, saying why, only
# where none can be had).
chromium:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { (apt-get update -qq && apt-get install -y -qq chromium) >/dev/null 2>&1 || \
	    echo "chromium could not be installed: browser tests will skip"; }

blender:
	@test -x $(BLENDER_VENV)/bin/python && $(BLENDER_VENV)/bin/python -c "import bpy" 2>/dev/null || \
	  { command -v $(BLENDER_PY) >/dev/null 2>&1 && $(BLENDER_PY) -m venv $(BLENDER_VENV) && \
	    $(BLENDER_VENV)/bin/pip install -q --disable-pip-version-check '$(BPY)'; } || \
	  echo "$(BPY) could not be installed in $(BLENDER_VENV) (needs $(BLENDER_PY)): the Blender add-on test will skip"

test: $(STAMP) chromium blender
	$(PY) -m pytest -q

clean:
	rm -rf out .pytest_cache

# Mutation testing of the core modules (not part of `make test`): mutmut over each module's own
# tests, on one low-priority core; prints the score per module and the surviving mutants. About an
# hour of one core; `make mutation GROUPS="kinematics bvh"` runs some groups only.
GROUPS ?=
mutation: $(STAMP)
	OMP_NUM_THREADS=1 nice -n 19 $(PY) scripts/mutation.py $(GROUPS) --json build/mutation/scores.json
