# `make demo` and `make test` bootstrap .venv themselves on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench soak chaos venv lerobot-venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned: it is the CPU wheel on this machine's disk, never a CUDA download.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# lerobot in a venv of its own (robograft export/import lerobot run it as a subprocess): every
# lerobot release imports torchvision, PyPI's torchvision for x86_64 needs a CUDA torch (beside
# the CPU torch 2.13.0 of .venv: "operator torchvision::nms does not exist"), and lerobot pins
# rerun-sdk below ours. Debian's CPU torch 1.13 + torchvision 0.14 import, and lerobot 0.4.4's
# dataset code (the last release for Python 3.11) runs on them; installing them needs root.
LEROBOT_VENV := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
LEROBOT_ENV := robograft/lerobot_env

$(LEROBOT_STAMP): $(LEROBOT_ENV)/requirements.txt $(LEROBOT_ENV)/constraints.txt
	/usr/bin/python3 -c "import torchvision, ensurepip" 2>/dev/null || { apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-torchvision python3-venv >/dev/null; }
	test -x $(LEROBOT_VENV)/bin/python || /usr/bin/python3 -m venv --system-site-packages $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --no-deps lerobot==0.4.4 accelerate==0.21.0
	$(LEROBOT_VENV)/bin/python -m pip install --quiet -r $(LEROBOT_ENV)/requirements.txt
	$(LEROBOT_VENV)/bin/python -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset"
	touch $(LEROBOT_STAMP)

lerobot-venv: $(LEROBOT_STAMP)

demo: $(STAMP)
	$(BIN)/robograft demo

test: $(STAMP)
	# two workers (xdist), a shared setup kept on one (tests/conftest.py, _shared_setup)
	$(BIN)/python -m pytest -q -rs -n 2 --dist loadgroup -m "not chaos"

bench: $(STAMP)
	$(BIN)/python -m bench
	# then which test notices each rule broken on purpose: section 8 of docs/benchmarks.md
	$(BIN)/python -m bench.mutations
	# in-process ticks per body and the CLI's start-up: section 9
	$(BIN)/python -m bench.ticks --out docs/benchmarks.md
	# the geometric render, the bus tick against its hops, RSS per service, Ray vs local: section 10
	$(BIN)/python -m bench.scale --out docs/benchmarks.md

# The long run of issue 27 (not in the suite; root and network namespaces): two stacks across
# three namespaces for 30 minutes, a fault every 20-40 s; the report in recordings/soak.json.
SOAK_SEED ?= 1
soak: $(STAMP)
	$(BIN)/robograft chaos --minutes 30 --seed $(SOAK_SEED) --json recordings/soak.json

# the suite's short chaos run (tests/test_chaos.py, marker chaos): a few minutes, left out of `make test`
# while the Nao's realtime stall it finds is open (docs/chaos.md)
chaos: $(STAMP)
	$(BIN)/python -m pytest -q -rs -m chaos tests/test_chaos.py

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) build *.egg-info
