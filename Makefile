# datafarm: every target sets itself up first (scripts/setup.sh, into .venv).
VENV ?= .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: setup demo test test-fast lint format bench clean

setup: $(VENV)/.datafarm-installed

$(VENV)/.datafarm-installed: pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

## The main job on the built-in default data (for now: the three task scenes, three cameras each).
demo: setup
	for task in plate tray sort; do \
		$(BIN)/datafarm scene --task $$task --seed 0 --out runs/demo/scene_$$task.png || exit 1; \
	done

## Lint, type check and the whole test suite (slow tests included); CI runs this.
test: setup lint
	$(BIN)/python -m pytest -q

## The fast tests only (a minute or two), for development.
test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

## Every benchmark under bench/, figures with same-run baseline ratios, also written to bench/results.json.
bench: setup
	$(BIN)/python -m bench --out bench/results.json

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
