# Every target bootstraps .venv on first use, so a fresh clone needs only Python 3.11, 3.12 or
# 3.13 with pip. PYTHON is the first of python3.11, python3.12, python3.13 and python3 on PATH
# that is one of those versions; override it with make PYTHON=/path/to/python3.12.
SUPPORTED_PYTHON := import sys; sys.exit(not (3, 11) <= sys.version_info[:2] <= (3, 13))
PYTHON ?= $(firstword $(foreach p,python3.11 python3.12 python3.13 python3,$(shell \
	command -v $(p) >/dev/null 2>&1 && $(p) -c '$(SUPPORTED_PYTHON)' 2>/dev/null && command -v $(p))))
VENV := .venv
PY := $(VENV)/bin/python
# DEVICE=cpu (tensorflow-cpu) or gpu (the same TensorFlow release with CUDA, setup.py). The venv
# remembers it in $(VENV)/.device, so later targets keep the build it was installed with.
DEVICE ?= $(or $(strip $(file < $(VENV)/.device)),cpu)
OTHER_TENSORFLOW = $(if $(filter gpu,$(DEVICE)),tensorflow-cpu,tensorflow)
STAMP := $(VENV)/.installed-$(DEVICE)
# pip compiles the installed modules to bytecode one file at a time; compileall compiles the same
# files on every core (-j 0). A file that does not compile is left as source, as pip leaves it.
COMPILE_DIR = $$($(PY) -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
PROFILE ?= quick
DATA_ROOT ?=
TABLE_FLAGS = --profile=$(PROFILE) $(if $(DATA_ROOT),--data_root=$(DATA_ROOT))
SWEEP_FLAGS = $(if $(filter main,$(SWEEP_SCALE)),--nosweep_scale)

.PHONY: install test test-fast bench table1 tables figures clean-venv

install: $(STAMP)

$(STAMP): setup.py
	@case "$(DEVICE)" in cpu|gpu) ;; *) echo "error: DEVICE=$(DEVICE); expected cpu or gpu" \
	  "(README.md, 'GPU install')" >&2; exit 1;; esac
	@test -x $(PY) || test -n "$(PYTHON)" || { echo "error: no Python 3.11, 3.12 or 3.13 on PATH;" \
	  "install one, or name it: make PYTHON=/path/to/python3.12 (README.md)" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -c '$(SUPPORTED_PYTHON)' || { echo "error: PYTHON=$(PYTHON) is" \
	  "not Python 3.11, 3.12 or 3.13 (README.md)" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	@if $(PY) -m pip show --quiet $(OTHER_TENSORFLOW) >/dev/null 2>&1; then \
	  echo "removing $(OTHER_TENSORFLOW): the venv gets the $(DEVICE) build"; \
	  $(PY) -m pip uninstall --quiet --yes $(OTHER_TENSORFLOW); fi
	SSL_POSE_DEVICE=$(DEVICE) $(PY) -m pip install --quiet --no-compile -e '.[test]'
	$(PY) -m compileall -q -j 0 $(COMPILE_DIR) || true
	@rm -f $(VENV)/.installed-*
	@echo $(DEVICE) > $(VENV)/.device
	@touch $(STAMP)

# The tests run in TEST_WORKERS processes (pytest-xdist; the tests of one module in one of them,
# so a module's fixtures are built once). 2 is the CI machine's core count; TEST_WORKERS=0 runs
# them all in this process.
TEST_WORKERS ?= 2
PYTEST = $(PY) -m pytest tests --strict-markers -n $(TEST_WORKERS) --dist loadscope

test: $(STAMP)
	$(PYTEST) --durations=15

# The tests not marked slow (tests/conftest.py says what slow means).
test-fast: $(STAMP)
	$(PYTEST) -m "not slow" --durations=10

bench: $(STAMP)
	$(PY) -m experiments.benchmark

table1: $(STAMP)
	$(PY) -m experiments.table1

clean-venv:
	rm -rf $(VENV)

# --- paper tables 2-12 (experiments/tables.py; README.md, "Paper tables") ---
# make table5 [PROFILE=quick|smoke|paper] [DATA_ROOT=DIR holding endovis/ and rmit/]
# make table7 SWEEP_SCALE=main: Tables 4, 7, 8 at the main scale, not the quick sweep scale
PAPER_TABLES := table2 table3 table4 table5 table6 table7 table8 table9 table10 table11 table12
.PHONY: $(PAPER_TABLES)

$(PAPER_TABLES): table%: $(STAMP)
	$(PY) -m experiments.tables --table=$* $(TABLE_FLAGS) $(SWEEP_FLAGS)

tables: $(STAMP)
	$(PY) -m experiments.tables --table=all $(TABLE_FLAGS) $(SWEEP_FLAGS)
# --- end of paper tables ---

# --- paper figures (experiments/figures.py; README.md, "Figures") ---
figures: $(STAMP)
	$(PY) -m experiments.figures $(TABLE_FLAGS)
