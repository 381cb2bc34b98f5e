#!/usr/bin/env bash
# The paper presets end to end at their real shapes on this machine's CPU, nothing downloaded:
# random MAE ViT-L/16 and T5-base checkpoints built from their configurations, a few 224 px
# episodes, then every stage of `paper`, `paper_calvin` and `paper_oxe` through the `unilact` CLI
# for 3 steps at batch 2, and the figures a GPU run is compared with (docs/gpu.md).
#
#   scripts/check_paper_preset.sh                  # in a temporary folder, removed afterwards
#   scripts/check_paper_preset.sh runs/paper-check # kept: logs/, runs, paper_preset_check.json
#   THREADS=1 scripts/check_paper_preset.sh        # OMP_NUM_THREADS of every stage (default 2)
#
# 64.5 min with one thread on a busy 2-core CPU (docs/gpu.md has its figures); peak RSS 5.6 GB
# (a stage-1 step), about 33 GB of disk at the peak (the training checkpoints hold AdamW's state).
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-}"
if [ -z "$python" ]; then
  if [ -x .venv/bin/python ]; then python=.venv/bin/python; else python="$(command -v python3)"; fi
fi
exec "$python" scripts/paper_preset_check.py --threads "${THREADS:-2}" "$@"
