"""Train / held-out arm L1 of push-only policies (experiments/push-failure/README.md).

    .venv/bin/python experiments/push-failure/arm_error.py DIR...

DIR is an experiments/plain-bc-reference/plain_bc.py output (bc.json + model.pt; its `--dataset`'s one split, push demos)
or a `unilact finetune` run (its own train / held-out episodes). The error is the mean |predicted -
true| arm action in dataset units over every second window (shift 0) of the push demos, with the
gripper's agreement beside it; core_in_bc_loop.py (beside this script) prints the same measure.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from unilact.config import DataConfig
from unilact.data.cache import FrameCache, default_cache_dir
from unilact.data.windows import PolicyWindows, split_episodes
from unilact.train.loop import collate
from unilact.train.stage2 import load_policy
from unilact.train.stage3 import arm_stats

# plain_bc.py lives with the experiment it defines; this script runs from its own folder.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plain-bc-reference"))
from plain_bc import PlainBC  # noqa: E402

TASK = "push-v3"


def error(act, cache: FrameCache, episodes: list[int], chunk: int = 5) -> tuple[float, float]:
    """(arm L1, gripper agreement) of act(batch) -> (B, k, A) actions over `episodes`' windows."""
    windows = PolicyWindows(cache, chunk, ("demo",), episodes, shift=0)
    arm = grip = 0.0
    n = 0
    for start in range(0, len(windows), 256):
        b = collate([windows[i] for i in range(start, min(start + 256, len(windows)), 2)])
        a, m = act(b), b["action_mask"]
        arm += (a - b["actions"]).abs()[..., :-1].mean(-1)[m].sum().item()
        grip += ((a[..., -1] > 0) == (b["actions"][..., -1] > 0))[m].sum().item()
        n += int(m.sum())
    return arm / n, grip / n


def bc_actor(run: Path):
    args = json.loads((run / "bc.json").read_text())["args"]
    base = default_cache_dir(args["dataset"])
    cache = FrameCache(base.with_name(f"{base.name}-bc{args['resolution']}"))
    train, val = split_episodes(cache, DataConfig().holdout, seed=DataConfig().split_seed, roles=("demo",))
    train, val = ([i for i in eps if cache.episodes[i]["task_name"] == TASK] for eps in (train, val))
    model = PlainBC(
        [TASK],
        5,
        cache.actions.shape[1],
        keypoints=args["keypoints"],
        hidden=args["hidden"],
        channels=tuple(int(c) for c in args["channels"].split(",")),
    )
    model.load_state_dict(torch.load(run / "model.pt"))
    mean, std = (torch.from_numpy(x) for x in arm_stats(cache, train, gripper_dim=-1))

    def act(b):
        a = model.eval()(b["rgb"], torch.zeros(len(b["rgb"]), dtype=torch.long)).clone()
        if args["loss"] == "gpt":  # normalised arm deltas and a gripper logit
            a[..., :-1] = a[..., :-1] * std + mean
        else:
            a[..., -1] = a[..., -1] - args["gripper_threshold"]
        return a

    return act, cache, train, val


def core_actor(run: Path):
    model, meta = load_policy(run, "cpu")
    cache = FrameCache(default_cache_dir(meta["dataset"]))
    train, val = (
        [i for i in meta[k] if cache.episodes[i]["task_name"] == TASK] for k in ("train_episodes", "val_episodes")
    )
    return (
        (lambda b: model.eval().actions(model.generate(b["rgb"], b["instruction"], decode=False)).float()),
        cache,
        train,
        val,
    )


def main() -> None:
    torch.set_num_threads(1)
    for d in map(Path, sys.argv[1:]):
        with torch.no_grad():
            act, cache, train, val = (bc_actor if (d / "bc.json").exists() else core_actor)(d)
            (tr, tg), (va, vg) = error(act, cache, train), error(act, cache, val)
        print(
            f"{d.name}: train arm L1 {tr:.4f} gripper {tg:.3f} | held-out arm L1 {va:.4f} gripper {vg:.3f}", flush=True
        )


if __name__ == "__main__":
    main()
