# graph_slam_backend developer entry points. Needs only Python >= 3.11, make and PyPI.
#   make demo    run the end-to-end demo
#   make test    ruff + the whole pytest suite (ROS tests on the caller's ROS_DOMAIN_ID if
#                set, e.g. make test ROS_DOMAIN_ID=42, else on a domain of their own)
#   make test-fast  ruff + the suite without the colcon build and install tests (the edit
#                loop; `make test` is what CI runs)
#   make lint    ruff only
#   make config  regenerate config/backend.yaml from the parameter table
#   make bench   comparison benchmark against g2o / GTSAM (installs bench/requirements.txt;
#                arguments in BENCH_ARGS, e.g. make bench BENCH_ARGS='intel --repeat 3')
#   make clean   remove build output, the compiled solver loops too (keeps .venv, re-installs
#                the package at the next make; `make distclean` removes .venv)

PYTHON ?= python3
VENV ?= .venv
VPY := $(VENV)/bin/python
PIP := $(VPY) -m pip --disable-pip-version-check
REQUIREMENTS := requirements/ros.txt requirements/runtime.txt requirements/dev.txt
STAMP := $(VENV)/.graph_slam_backend-installed
BENCH_ARGS ?=

# rcl needs HOME or ROS_LOG_DIR; keep ROS logs in the repo unless the caller chose a place.
export ROS_LOG_DIR ?= $(CURDIR)/log/ros

.PHONY: all venv demo test test-fast lint config bench clean distclean

all: test

$(VPY):
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
		{ echo "error: $(PYTHON) is older than Python 3.11 (set PYTHON=python3.11 or newer)" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(VPY) $(REQUIREMENTS) setup.py setup.cfg pyproject.toml $(wildcard graph_slam_backend/solver/*.pyx graph_slam_backend/solver/*.pxi)
	$(PIP) install $(addprefix -r ,$(REQUIREMENTS))
	$(PIP) install --no-deps --no-build-isolation -e .
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(VPY) -m graph_slam_backend.demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

config: $(STAMP)
	$(VPY) -c 'from graph_slam_backend.params.parameters_file import parameters_yaml; \
		open("config/backend.yaml", "w").write(parameters_yaml())'

test: lint
	$(VPY) -m pytest test

test-fast: lint
	$(VPY) -m pytest test -m "not colcon and not install"

bench: $(STAMP)
	$(PIP) install -r bench/requirements.txt
	$(VPY) bench/bench_datasets.py $(BENCH_ARGS)

clean:
	rm -rf build install log dist .pytest_cache .ruff_cache .hypothesis *.egg-info $(STAMP)
	rm -f graph_slam_backend/solver/*.c graph_slam_backend/solver/*.so
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
