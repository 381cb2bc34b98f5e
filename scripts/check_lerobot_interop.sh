#!/usr/bin/env bash
# Read a fresh `unilact collect` dataset with LeRobot's own reader and check what it returns.
#
#   scripts/check_lerobot_interop.sh            # venv in .interop-venv/, dataset in a temp dir
#
#   UNILACT_INTEROP_VENV   where the reader's venv lives (default .interop-venv; reused when its
#                          packages match, so only the first run installs ~5.5 GB of CUDA torch)
#   UNILACT_INTEROP_OUT    where the dataset and the two reports go (default: a temp dir, removed)
#
# The reader is `lerobot-dataset==0.4.4` (the LeRobot dataset code for Python 3.11) with
# torch 2.14.1, torchvision 0.29.1 and torchcodec 0.17.0, which needs Debian's FFmpeg 5 libraries;
# `lerobot-doctor==0.2.0` beside it lints the folder. Our side (.venv, from `make setup`) collects
# the dataset and decodes it with unilact's reader as the reference; scripts/lerobot_interop_check.py
# then asserts, inside the reader's venv, that RGB and depth decode to those frames, that `task` is
# the instruction string, that meta/stats.json is in the unit info.json declares and has every
# feature, and that lerobot-doctor finds nothing wrong with stats.json or the metadata.
# Exit 0 only if every assertion holds. Results: docs/dataset-format.md.
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${UNILACT_INTEROP_VENV:-.interop-venv}"
reader_packages=(lerobot-dataset==0.4.4 torch==2.14.1 torchvision==0.29.1 torchcodec==0.17.0 lerobot-doctor==0.2.0)
ffmpeg_packages=(libavcodec59 libavformat59 libavutil57 libswscale6 libavdevice59 libavfilter8)

# shellcheck source=scripts/apt_install.sh
source scripts/apt_install.sh
# shellcheck source=scripts/side_venv.sh
source scripts/side_venv.sh
apt_install interop "${ffmpeg_packages[@]}"

want="${reader_packages[*]}"
if venv_stale interop "$venv" "$want"; then
  venv_new interop "$venv" "${reader_packages[@]}"
  venv_stamp interop "$venv" "$want"
fi
"$venv/bin/python" -c "import importlib.metadata as m; print('interop: reader', *(f'{p}=={m.version(p)}' for p in ('lerobot-dataset', 'torch', 'torchvision', 'torchcodec', 'lerobot-doctor')))"

[ -x .venv/bin/unilact ] || scripts/setup.sh
work_folder interop "${UNILACT_INTEROP_OUT:-}"
rm -rf "$work/ds"
OMP_NUM_THREADS=1 .venv/bin/unilact collect --out "$work/ds" --tasks reach,door-open,drawer-close \
  --episodes-per-task 2 --workers 1 --seed 0 --quiet
OMP_NUM_THREADS=1 .venv/bin/python scripts/lerobot_interop_check.py reference "$work/ds" "$work/reference.npz"
# offline and with its own cache: the reader must find everything in the folder, never on the hub
export HF_HUB_OFFLINE=1 HF_HOME="$work/hf"
OMP_NUM_THREADS=1 "$venv/bin/python" scripts/lerobot_interop_check.py check "$work/ds" "$work/reference.npz"
"$venv/bin/lerobot-doctor" check --json "$work/ds" > "$work/doctor.json"
"$venv/bin/python" scripts/lerobot_interop_check.py doctor "$work/ds" "$work/doctor.json"
echo "interop: all checks passed"
