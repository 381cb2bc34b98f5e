# The README's two commands. Both run the same idempotent set-up first.
.PHONY: setup demo smoke test lint libero

setup:
	@scripts/setup.sh

# The main job on the embedded default (cpu preset): the whole pipeline on Meta-World MT10 —
# collect, UniLARN, latent pretraining, fine-tuning, closed-loop evaluation, and the RGB-only and
# no-latent baselines — into runs/pipeline/report.md. Resumes where it stopped when run again.
demo: setup
	.venv/bin/unilact pipeline --out runs/pipeline

# Every stage of the pipeline for real at tiny size.
smoke: setup
	.venv/bin/unilact pipeline --preset smoke --out runs/pipeline-smoke

# The fast test set (slow tests are marked and excluded by default).
test: setup
	.venv/bin/python -m pytest -q

# The optional LIBERO benchmark (`unilact eval-libero`, docs/libero.md): robosuite, hf-libero, its
# scene assets and config file, into .venv. Also: UNILACT_EXTRAS=libero scripts/setup.sh
libero: setup
	@scripts/setup_libero.sh

lint: setup
	.venv/bin/ruff check src tests benchmarks scripts examples experiments plugins
	.venv/bin/ruff format --check src tests benchmarks scripts examples experiments plugins
