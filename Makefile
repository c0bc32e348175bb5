# wayvla: the two commands are `make demo` and `make test`; both run `make setup` first.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
ENV := . bringup_scripts/env.sh

.PHONY: setup test lint demo lock clean policy bench

setup:
	@bash bringup_scripts/setup.sh

lint: setup
	@$(ENV) && ruff check .

# The suite on pytest-xdist workers, one a core up to 4 (each in a ROS domain of its own), a test module to a worker
# (module fixtures start once). PYTEST_ARGS: more pytest flags, e.g. PYTEST_ARGS="-n 0 -k planner".
test: setup
	@$(ENV) && ruff check . && python -m pytest tests -n auto --maxprocesses 4 --dist loadscope $(PYTEST_ARGS)

# TASK=pepper_banana | pepper_swap | shelf_placement (default pepper_banana), SEED=N (default: the task's first
# evaluation seed), ARGS: demo.sh's other flags.
demo: setup
	@bash bringup_scripts/demo.sh $(if $(TASK),--task $(TASK)) $(if $(SEED),--seed $(SEED)) $(ARGS)

# The recipe registry (wayvla_core/wayvla_core/training/recipes.py): demonstrations -> the bundle's stages -> the
# bundled default checkpoint (~1 h on 2 cores). ARGS: bringup_scripts/make_policy.py's flags, e.g. ARGS="--all".
policy: setup
	@$(ENV) && python bringup_scripts/make_policy.py $(ARGS)

# Every benchmark script, one after another (each prints `name: value unit` lines).
bench: setup
	@$(ENV) && for b in bench/[!_]*.py; do echo "== $$b"; python $$b; done

# Regenerate the lock file from the current .venv.
lock:
	@.venv/bin/python -m pip freeze --exclude-editable | grep -v '^-e' | sed 's/^torch==.*/torch==2.13.0/' \
	  | { echo "# Lock file: every package of .venv at an exact version (pip freeze of a working setup)."; echo "# Regenerate with: make lock"; cat; } > constraints.txt

clean:
	rm -rf build install log
