# Two commands do all set-up on a fresh machine (see README):
#   make quickstart   set up, then run the main job on the embedded default config
#   make test         set up, then lint (ruff) and run the test suite
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: setup quickstart test bench clean setup-lerobot

setup:
	bash scripts/setup.sh

quickstart: setup
	$(VENV)/bin/topovla pipeline --config configs/quickstart.yaml

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) *.egg-info

# Optional: .venv-lerobot/ (Python 3.12, LeRobot 0.6 with torch 2.11) for the pi0/pi0.5 adapter.
setup-lerobot:
	bash scripts/setup_lerobot.sh
