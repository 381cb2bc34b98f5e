"""What do a LAM's codes say about each axis? The stage-1 probe per dimension, of the commanded
actions and of the hand's displacement.

    .venv/bin/python experiments/latent-motion/probe_dims.py --lam RUN [--lam RUN ...]

For each trained LAM (`unilact train-lam` run, read with its own data, split and H): the ridge
probe of `unilact.eval.lam_quality` from the codes' embeddings (the codes stage 2 predicts:
`unified` for UniLARN, else the mode's own) to (a) the mean commanded action over a_t..a_t+H-1
and (b) the hand's displacement s_t+H - s_t (state dims 0-2: x, y, z) and the gripper opening's
change (dim 3), R² per dimension: fit on every task's training windows and scored on held-out
ones (`all`), and fit on the seen tasks' only, scored on the seen and on the video-only tasks.
Writes RUN/probe_dims.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from unilact.config import DataConfig
from unilact.data.cache import build_cache
from unilact.data.windows import seen_tasks
from unilact.eval import lam_quality as lq
from unilact.train.stage1 import load_lam, pair_sets

N_TRAIN, HELD_OUT_EVERY = 3000, 3  # training windows sampled; every 3rd held-out window scored


def displacement(windows, idx: np.ndarray, states: np.ndarray, h: int) -> np.ndarray:
    g = windows.index[idx]
    return np.asarray(states[g + h, :4] - states[g, :4])


def probe_run(run: Path) -> dict:
    model, meta = load_lam(run)
    data = DataConfig(**meta["data"])
    cache = build_cache(meta["dataset"], None, data, progress=False)
    h = meta["frame_offset"]
    train, val = pair_sets(cache, h, meta["train_episodes"], meta["val_episodes"], data, None, 0, augment=False)
    seen = seen_tasks(cache.episodes)
    tr_has, tr_seen = lq._window_flags(train, seen)
    va_has, va_seen = lq._window_flags(val, seen)
    rng = np.random.default_rng(0)
    ti = rng.choice(np.flatnonzero(tr_has), min(N_TRAIN, int(tr_has.sum())), replace=False)
    vi = np.flatnonzero(va_has)[::HELD_OUT_EVERY]
    a, b = lq._run(model, train, ti, recon=False), lq._run(model, val, vi, recon=False)
    code = "unified" if "unified" in a["feats"] else next(iter(a["feats"]))
    x, xv = a["feats"][code], b["feats"][code]
    states = np.load(cache.path / "states.npy", mmap_mode="r")
    targets = {
        "action": (a["actions"], b["actions"]),
        "displacement": (displacement(train, ti, states, h), displacement(val, vi, states, h)),
    }
    s, vs = tr_seen[ti], va_seen[vi]
    out = {"code": code, "train_windows": len(ti), "held_out_windows": len(vi)}
    for name, (y, yv) in targets.items():
        out[name] = {
            "all": lq.ridge_r2(x, y, xv, yv, per_dim=True),
            "seen": lq.ridge_r2(x[s], y[s], xv[vs], yv[vs], per_dim=True),
            "video_only": lq.ridge_r2(x[s], y[s], xv[~vs], yv[~vs], per_dim=True) if (~vs).sum() >= 2 else None,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lam", action="append", required=True, help="a trained LAM run (repeatable)")
    args = ap.parse_args()
    for run in map(Path, args.lam):
        result = probe_run(run)
        (run / "probe_dims.json").write_text(json.dumps(result, indent=1))
        print(run.name, json.dumps({k: v for k, v in result.items() if k in ("action", "displacement")}))


if __name__ == "__main__":
    main()
