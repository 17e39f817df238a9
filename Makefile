# The two commands of the README: `make setup` then `make test` (and `make reproduce-quick`).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup setup-openpi-client setup-lerobot test test-lerobot reproduce-quick bench

setup:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU build of torch first, so the project's range never pulls a CUDA wheel.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"

# The stock OpenPI client in its own venv (it pins numpy < 2; it imports typing_extensions without
# declaring it), for the interop test tests/test_serve_openpi_client.py. CI runs this; it skips without.
OPENPI_CLIENT_VENV ?= .venv-openpi-client
setup-openpi-client:
	$(PY) -m venv $(OPENPI_CLIENT_VENV)
	$(OPENPI_CLIENT_VENV)/bin/pip install -q openpi-client==0.1.2 typing_extensions

# The LeRobot backends in their own venv: LeRobot 0.6 needs Python >= 3.12 (and pulls its CUDA
# torch wheel, ~5 GB). PY312 finds a python3.12 on PATH or under pyenv.
LEROBOT_VENV ?= .venv-lerobot
PY312 ?= $(shell for p in python3.12 $$(pyenv root 2>/dev/null)/versions/3.12*/bin/python3.12; do \
	"$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo "$$p"; break; }; done)
setup-lerobot:
	@test -n "$(PY312)" || { echo "setup-lerobot: no Python 3.12 found (set PY312=...)"; exit 1; }
	$(PY312) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/pip install -q --upgrade pip
	$(LEROBOT_VENV)/bin/pip install -q -e ".[lerobot,dev]"
	# delock_pi05 as a native LeRobot policy type (LeRobot imports lerobot_policy_* packages)
	$(LEROBOT_VENV)/bin/pip install -q --no-deps -e plugins/lerobot_policy_delock

# The LIBERO suite in its own venv (1.6 GB of simulator + assets). Offscreen rendering needs Mesa EGL.
LIBERO_VENV ?= .venv-libero
setup-libero:
	dpkg -s libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null 2>&1 || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri)
	$(PY) -m venv $(LIBERO_VENV)
	$(LIBERO_VENV)/bin/pip install -q --upgrade pip
	$(LIBERO_VENV)/bin/pip install -q torch==2.13.0
	$(LIBERO_VENV)/bin/pip install -q -e ".[dev,libero]"

test-libero:
	MUJOCO_GL=egl $(LIBERO_VENV)/bin/python -m pytest -q tests/test_libero_scenes.py tests/test_libero_sim.py tests/test_libero_pipeline.py

test:
	$(BIN)/python -m pytest -q -n 2

test-lerobot:
	HF_HUB_OFFLINE=1 $(LEROBOT_VENV)/bin/python -m pytest -q -rs tests/lerobot_backend

OUT ?=
reproduce-quick:
	$(BIN)/delock reproduce --quick $(if $(OUT),--out $(OUT))

bench:
	$(BIN)/python bench/anchor_overhead.py
	$(BIN)/python bench/suite_speed.py
	$(BIN)/python bench/inference.py
