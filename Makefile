# The README's two commands. Both run the same idempotent set-up first.
.PHONY: setup demo test lint

setup:
	@scripts/setup.sh

# The main job on the embedded default: a small MT10 RGB-D dataset (5 episodes per task).
demo: setup
	.venv/bin/unilact collect --out runs/mt10-demo --tasks mt10 --episodes-per-task 5 --workers 2
	.venv/bin/unilact validate runs/mt10-demo

# The fast test set (slow tests are marked and excluded by default).
test: setup
	.venv/bin/python -m pytest -q

lint: setup
	.venv/bin/ruff check src tests benchmarks scripts examples
