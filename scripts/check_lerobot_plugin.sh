#!/usr/bin/env bash
# UniLACT as a LeRobot policy, end to end in LeRobot's own commands (docs/lerobot.md).
#
#   scripts/check_lerobot_plugin.sh            # venv in .lerobot-venv/, work files in a temp dir
#
#   UNILACT_LEROBOT_VENV   where LeRobot's venv lives (default .lerobot-venv; reused when its
#                          packages match, so only the first run installs the 8.7 GB venv)
#   UNILACT_LEROBOT_OUT    where the dataset, runs and logs go (default: a temp dir, removed)
#
# The venv holds lerobot==0.4.4 (the newest release for Python 3.11) with torch 2.9.1 and
# torchvision 0.24.1, then unilact and plugins/lerobot_policy_unilact installed editable against
# a constraints file of what LeRobot installed (so pip changes none of it; transformers < 5 keeps
# huggingface-hub inside LeRobot's pin). Our side (.venv, from `make setup`) collects the data
# and trains the run to start from. The checks, each fatal:
#   1. a 6-episode collection in LeRobot's view (camera corner2_lerobot) and a short
#      `unilact finetune`; `unilact export-lerobot` of it acts exactly as Policy.from_pretrained;
#   2. `lerobot-train --policy.type=unilact` for a few hundred steps: its loss falls, and the
#      saved policy acts in LeRobot exactly as Policy.from_pretrained(OUT/unilact) does;
#   3. the same from a run with latents (a short LAM, `unilact finetune --lam`): the LAM labels
#      LeRobot's (o_t, o_{t+H}) batches exactly as the cache holds them, the latent loss trains,
#      the loss falls, the saved policy acts as Policy.from_pretrained does, and training goes on
#      from it with --policy.path;
#   4. the same command naming a camera the dataset lacks fails, and the error names that key;
#   5. `lerobot-eval` runs the trained policy in LeRobot's Meta-World env, 2 episodes of 2 tasks.
# Exit 0 only if every check holds. Its time and figures: docs/lerobot.md.
set -euo pipefail
cd "$(dirname "$0")/.."

# shellcheck source=scripts/side_venv.sh
source scripts/side_venv.sh  # (the working directory is the repository root)
venv="${UNILACT_LEROBOT_VENV:-.lerobot-venv}"
lerobot_packages=(lerobot==0.4.4 torch==2.9.1 torchvision==0.24.1)
want="${lerobot_packages[*]}"
start=$(date +%s)
if venv_stale lerobot "$venv" "$want"; then
  if [ ! -x "$venv/bin/lerobot-train" ] || ! "$venv/bin/python" -c "import lerobot, torch" 2> /dev/null; then
    venv_new lerobot "$venv" "${lerobot_packages[@]}"
  fi
  "$venv/bin/pip" freeze | grep -v -e '^-e' -e '^unilact' -e '^lerobot_policy_unilact' > "$venv/constraints.txt"
  echo "transformers<5" >> "$venv/constraints.txt"
  venv_pip lerobot "$venv" "installing unilact and the plugin" \
    -c "$venv/constraints.txt" -e . -e plugins/lerobot_policy_unilact
  venv_stamp lerobot "$venv" "$want"
fi
"$venv/bin/python" -c "import importlib.metadata as m; print('lerobot:', *(f'{p}=={m.version(p)}' for p in ('lerobot', 'torch', 'metaworld', 'unilact', 'lerobot_policy_unilact')))"

[ -x .venv/bin/unilact ] || scripts/setup.sh
work_folder lerobot "${UNILACT_LEROBOT_OUT:-}"
rm -rf "$work/ds" "$work/ds.cache" "$work/run" "$work/export" "$work/train" "$work/bad" "$work/eval" \
  "$work/lam" "$work/run-latent" "$work/train-latent" "$work/train-path"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MUJOCO_GL="${MUJOCO_GL:-egl}"
# offline and with its own cache: everything comes from the folders, never from the hub
export HF_HUB_OFFLINE=1 HF_HOME="$work/hf"
check="$venv/bin/python scripts/lerobot_plugin_check.py"
cam=observation.images.corner2_lerobot

# 1. our collection in LeRobot's view, a short fine-tuning run, its export
.venv/bin/unilact collect --out "$work/ds" --tasks push,drawer-open --episodes-per-task 3 --workers 1 --seed 0 \
  --camera corner2_lerobot --quiet 'collect.seen_tasks=[push,drawer-open]' collect.demo_fraction=1.0 \
  collect.rgb_format=image  # PNG frames: no video decoder needed (torchcodec wants FFmpeg's libraries)
run_logged lerobot "$work/finetune.log" "unilact finetune" .venv/bin/unilact finetune --dataset "$work/ds" \
  --out "$work/run" --steps 20 --quiet finetune.eval_every=20 finetune.ckpt_every=20
"$venv/bin/unilact" export-lerobot "$work/run" "$work/export"
$check same "$work/export" "$work/ds"

# 2. lerobot-train from that run
train_args=(--policy.type=unilact --policy.device=cpu
  --dataset.repo_id=local/unilact-check --dataset.root="$work/ds" --dataset.video_backend=pyav
  --batch_size=8 --num_workers=0 --eval_freq=0 --wandb.enable=false)
run_logged lerobot "$work/train.log" lerobot-train "$venv/bin/lerobot-train" "${train_args[@]}" \
  --policy.run="$work/run" --steps=300 --log_freq=50 --save_freq=300 --output_dir="$work/train"
$check loss "$work/train.log"
trained="$work/train/checkpoints/last/pretrained_model"
$check same "$trained" "$work/ds"

# 3. lerobot-train from a run with latents: the latent loss on the LAM's labels of (o_t, o_{t+H})
run_logged lerobot "$work/lam.log" "unilact train-lam" .venv/bin/unilact train-lam --dataset "$work/ds" \
  --out "$work/lam" --steps 20 --quiet lam_train.eval_every=20 lam_train.ckpt_every=20 lam_train.eval_samples=32
run_logged lerobot "$work/finetune-latent.log" "unilact finetune --lam" .venv/bin/unilact finetune \
  --dataset "$work/ds" --out "$work/run-latent" --lam "$work/lam" --steps 20 --quiet \
  finetune.eval_every=20 finetune.ckpt_every=20
$check labels "$work/run-latent" "$work/ds"
run_logged lerobot "$work/train-latent.log" "lerobot-train with the latent loss" "$venv/bin/lerobot-train" \
  "${train_args[@]}" --policy.run="$work/run-latent" --steps=200 --log_freq=50 --save_freq=200 \
  --output_dir="$work/train-latent"
$check loss "$work/train-latent.log"
$check same "$work/train-latent/checkpoints/last/pretrained_model" "$work/ds"
# ... and on from the saved policy (--policy.path: LeRobot sets its processors' normaliser steps)
run_logged lerobot "$work/train-path.log" "lerobot-train --policy.path" "$venv/bin/lerobot-train" \
  "${train_args[@]/--policy.type=unilact/--policy.path=$work/train-latent/checkpoints/last/pretrained_model}" \
  --steps=4 --log_freq=2 --save_freq=4 --output_dir="$work/train-path"
$check same "$work/train-path/checkpoints/last/pretrained_model" "$work/ds"

# 4. a camera the dataset lacks: refused, naming the key
if "$venv/bin/lerobot-train" "${train_args[@]}" --policy.run="$work/run" --policy.image_key=observation.images.top --steps=1 \
  --output_dir="$work/bad" > "$work/bad.log" 2>&1; then
  echo "lerobot: lerobot-train accepted a dataset without observation.images.top" >&2
  exit 1
fi
$check names-key "$work/bad.log" observation.images.top

# 5. lerobot-eval in LeRobot's Meta-World env (its frame is observation.image)
run_logged lerobot "$work/eval.log" lerobot-eval "$venv/bin/lerobot-eval" --policy.path="$trained" \
  --policy.device=cpu --env.type=metaworld --env.task=push-v3,drawer-open-v3 --eval.n_episodes=2 \
  --eval.batch_size=1 --rename_map="{\"observation.image\": \"$cam\"}" --output_dir="$work/eval"
$check eval "$work/eval"
echo "lerobot: all checks passed in $(( $(date +%s) - start )) s; venv $(du -sh "$venv" | cut -f1)"
