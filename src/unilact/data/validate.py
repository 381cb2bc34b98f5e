"""`unilact validate`: check a dataset end to end, listing every problem found, or summarise it."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from unilact.data.lerobot import LeRobotDataset
from unilact.errors import DatasetError

_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


def validate_dataset(path: str | Path) -> tuple[dict | None, list[str]]:
    """-> (summary, problems). Decodes every frame of every episode; the summary is None on failure."""
    try:
        ds = LeRobotDataset(path)
    except DatasetError as e:
        return None, [str(e)]
    problems = _check_metadata(ds)
    roles: Counter = Counter()
    tasks: Counter = Counter()
    for i, meta in enumerate(ds.episodes):
        try:
            ep = ds.episode(i)
        except DatasetError as e:
            problems.append(str(e))
            continue
        except (KeyError, IndexError, ValueError) as e:
            problems.append(
                f"{ds.root}: episode {meta.get('episode_index', i)}: malformed metadata ({type(e).__name__}: {e})"
            )
            continue
        problems += _check_episode(ds, ep, meta)
        roles[ep.role] += 1
        tasks[ep.task] += 1
    if problems:
        return None, problems
    h, w = ds.features[ds.rgb_key]["shape"][:2]
    summary = {
        "path": str(ds.root),
        "format": f"LeRobot {ds.info['codebase_version']}",
        "episodes": len(ds),
        "frames": ds.num_frames,
        "fps": ds.fps,
        "duration_s": round(ds.num_frames / ds.fps, 1),
        "tasks": dict(tasks),
        "instructions": len(ds.tasks),
        "roles": dict(roles),
        "modalities": {
            "rgb": f"{ds.rgb_key} ({ds.features[ds.rgb_key]['dtype']}, {h}x{w})",
            "depth": f"{ds.depth_key} ({ds.features[ds.depth_key]['info'].get('depth_unit')})"
            if ds.depth_key
            else None,
            "state": ds.features.get("observation.state", {}).get("shape"),
            "action": ds.features.get("action", {}).get("shape"),
        },
    }
    return summary, []


def _check_metadata(ds: LeRobotDataset) -> list[str]:
    info, where = ds.info, ds.root / "meta/info.json"
    problems = []
    if info["total_episodes"] != len(ds.episodes):
        problems.append(
            f"{where}: total_episodes={info['total_episodes']} but meta/episodes has {len(ds.episodes)} rows"
        )
    missing = [c for c in _EPISODE_COLUMNS if ds.episodes and c not in ds.episodes[0]]
    if missing:
        problems.append(f"{ds.root / 'meta/episodes'}: columns missing: {', '.join(missing)}")
        return problems
    if ds.num_frames != info["total_frames"]:
        problems.append(f"{where}: total_frames={info['total_frames']} but episode lengths sum to {ds.num_frames}")
    if info.get("total_tasks") is not None and info["total_tasks"] != len(ds.tasks):
        problems.append(f"{where}: total_tasks={info['total_tasks']} but meta/tasks.parquet has {len(ds.tasks)}")
    indices = [e["episode_index"] for e in ds.episodes]
    if indices != list(range(len(indices))):
        problems.append(f"{ds.root / 'meta/episodes'}: episode_index is not 0..{len(indices) - 1}")
    if not (ds.root / "meta/stats.json").is_file():
        problems.append(f"{ds.root / 'meta/stats.json'}: missing")
    return problems


def _check_episode(ds: LeRobotDataset, ep, meta: dict) -> list[str]:
    where = f"{ds.root}: episode {ep.index}"
    problems = []
    rgb_shape = tuple(ds.features[ds.rgb_key]["shape"])
    if ep.rgb.shape[1:] != rgb_shape:
        problems.append(f"{where}: {ds.rgb_key} frames are {ep.rgb.shape[1:]}, info.json says {rgb_shape}")
    if ds.depth_key and ep.depth is not None:
        if ep.depth.shape[1:] != rgb_shape[:2]:
            problems.append(f"{where}: {ds.depth_key} frames are {ep.depth.shape[1:]}, expected {rgb_shape[:2]}")
    for name, arr in (("action", ep.actions), ("observation.state", ep.states)):
        if arr is None:
            continue
        want = tuple(ds.features.get(name, {}).get("shape", arr.shape[1:]))
        if arr.shape[1:] != want:
            problems.append(f"{where}: {name} rows have {arr.shape[1:]} values, info.json says {want}")
        if not np.isfinite(arr).all():
            problems.append(f"{where}: {name} holds NaN or inf values")
    if meta["dataset_to_index"] - meta["dataset_from_index"] != meta["length"]:
        problems.append(f"{where}: dataset_from_index..dataset_to_index does not span length {meta['length']}")
    return problems


def format_summary(s: dict) -> str:
    lines = [
        f"{s['path']}: {s['format']}, {s['episodes']} episodes, {s['frames']} frames "
        f"({s['duration_s']} s at {s['fps']:g} fps), {len(s['tasks'])} tasks, {s['instructions']} instructions",
        "  roles: " + ", ".join(f"{k} {v}" for k, v in sorted(s["roles"].items())),
        "  modalities: " + "; ".join(f"{k} {v}" for k, v in s["modalities"].items() if v is not None),
        "  episodes per task: " + ", ".join(f"{k} {v}" for k, v in s["tasks"].items()),
    ]
    return "\n".join(lines)
