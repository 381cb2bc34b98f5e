"""LeRobot's per-feature statistics (meta/stats.json and the episodes' `stats/*` columns).

Min, max, mean, std, count and the quantiles LeRobot 0.6 stores, per episode at write time, then
aggregated exactly (min / max / mean / std) or count-weighted (quantiles) over episodes.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

STAT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# Per-frame scalars with stats of their own; bools (next.success) count as 0 / 1.
SCALAR_FEATURES = ("next.success", "timestamp", "frame_index", "episode_index", "index", "task_index")


def array_stats(x: np.ndarray) -> dict:
    """LeRobot's per-feature stats of (N, D) samples (float64 maths, lists out)."""
    x = np.asarray(x, np.float64)
    q = np.quantile(x, STAT_QUANTILES, axis=0)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]]),
    }
    for level, v in zip(STAT_QUANTILES, q, strict=True):
        out[f"q{round(level * 100):02d}"] = v
    return {k: np.asarray(v).tolist() for k, v in out.items()}


def image_stats(frames: np.ndarray) -> dict:
    """(T, H, W, C) in [0, 1] -> per-channel stats shaped (C, 1, 1) as LeRobot stores them."""
    sub = frames[:: max(1, len(frames) // 16)]  # a few frames suffice for normalisation stats
    flat = sub.reshape(-1, sub.shape[-1]).astype(np.float64)
    stats = array_stats(flat)
    return {k: (np.asarray(v)[:, None, None].tolist() if k != "count" else [len(sub)]) for k, v in stats.items()}


def depth_stats(depth_mm: np.ndarray) -> dict:
    """Stats of the valid depth values in millimetres, shaped (1, 1, 1) like a 1-channel image.

    In the stored unit (the feature's `depth_unit: "mm"`): LeRobot normalises the frames as stored
    with these numbers. Invalid (0) pixels are left out, so they do not pull the mean towards 0.
    """
    values = depth_mm[depth_mm > 0][::7]
    stats = array_stats(values[:, None] if values.size else np.zeros((1, 1)))
    return {k: (np.asarray(v).reshape(1, 1, 1).tolist() if k != "count" else v) for k, v in stats.items()}


def scalar_stats(table: pa.Table) -> dict:
    """Stats of an episode's per-frame scalar columns (LeRobot keeps them for every non-camera feature)."""
    return {
        name: array_stats(table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)[:, None])
        for name in SCALAR_FEATURES
        if name in table.column_names
    }


def aggregate_stats(per_episode: list[dict]) -> dict:
    """Combine per-episode stats: exact min/max/mean/std, count-weighted mean of quantiles."""
    out = {}
    for key in per_episode[0]:
        s = [{k: np.asarray(v, np.float64) for k, v in ep[key].items()} for ep in per_episode]
        n = np.array([float(np.asarray(e["count"]).reshape(-1)[0]) for e in s])
        w = (n / n.sum()).reshape((-1,) + (1,) * s[0]["mean"].ndim)
        means = np.stack([e["mean"] for e in s])
        mean = (w * means).sum(0)
        var = (w * (np.stack([e["std"] for e in s]) ** 2 + (means - mean) ** 2)).sum(0)
        agg = {
            "min": np.stack([e["min"] for e in s]).min(0),
            "max": np.stack([e["max"] for e in s]).max(0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([n.sum()]).astype(np.int64),
        }
        for qk in (k for k in s[0] if k.startswith("q")):
            agg[qk] = (w * np.stack([e[qk] for e in s])).sum(0)
        out[key] = {k: v.tolist() for k, v in agg.items()}
    return out
