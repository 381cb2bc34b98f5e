"""LeRobot v2.1 (and v2.0) metadata: one parquet and one mp4 per episode, episodes and tasks in JSON lines.

`read_v21_metadata` turns `meta/episodes.jsonl` into rows shaped like v3.0's `meta/episodes` (data and
video chunk/file columns, dataset_from/to_index, from_timestamp 0), so `LeRobotDataset` reads both
versions with one code path; the v2.1 path templates name `episode_chunk` and `episode_index` instead.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from unilact.errors import DatasetError

V21_VERSIONS = ("v2.1", "v2.0")
EPISODES_JSONL = "meta/episodes.jsonl"
TASKS_JSONL = "meta/tasks.jsonl"
EPISODES_STATS_JSONL = "meta/episodes_stats.jsonl"


def read_jsonl(path: Path) -> list[dict]:
    """-> one dict per non-empty line; DatasetError naming the file and line otherwise."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: line {n}: not valid JSON ({e})") from None
        if not isinstance(row, dict):
            raise DatasetError(f"{path}: line {n}: not a JSON object")
        rows.append(row)
    return rows


def _require(rows: list[dict], fields: tuple[str, ...], path: Path) -> None:
    for n, row in enumerate(rows, 1):
        missing = [f for f in fields if f not in row]
        if missing:
            raise DatasetError(f"{path}: row {n}: field(s) {', '.join(missing)} missing")


def read_v21_metadata(root: Path, info: dict) -> tuple[list[dict], dict[int, str]]:
    """-> (episode rows in v3.0 shape, {task_index: task}) of a v2.1 / v2.0 dataset."""
    episodes = read_jsonl(root / EPISODES_JSONL)
    _require(episodes, ("episode_index", "length"), root / EPISODES_JSONL)
    task_rows = read_jsonl(root / TASKS_JSONL)
    _require(task_rows, ("task_index", "task"), root / TASKS_JSONL)
    chunks_size = int(info.get("chunks_size") or 1000)
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    episodes.sort(key=lambda e: e["episode_index"])
    start = 0
    for e in episodes:
        chunk = e["episode_index"] // chunks_size
        e |= {
            "data/chunk_index": chunk,
            "data/file_index": e["episode_index"],
            "dataset_from_index": start,
            "dataset_to_index": start + e["length"],
        }
        for key in video_keys:  # one video per episode, so every episode starts at 0 s
            e |= {
                f"videos/{key}/chunk_index": chunk,
                f"videos/{key}/file_index": e["episode_index"],
                f"videos/{key}/from_timestamp": 0.0,
                f"videos/{key}/to_timestamp": e["length"] / float(info["fps"]),
            }
        start += e["length"]
    return episodes, {t["task_index"]: t["task"] for t in task_rows}


def check_v21(root: Path, info: dict, episodes: list[dict]) -> list[str]:
    """Problems of the v2.1-only metadata: total_videos, total_chunks and the per-episode stats."""
    where, problems = root / "meta/info.json", []
    n = len(episodes)
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    if info.get("total_videos") is not None and info["total_videos"] != n * len(video_keys):
        problems.append(
            f"{where}: total_videos={info['total_videos']} but {n} episodes x {len(video_keys)} video features "
            f"= {n * len(video_keys)}"
        )
    chunks = math.ceil(n / int(info.get("chunks_size") or 1000))
    if info.get("total_chunks") is not None and n and info["total_chunks"] != chunks:
        problems.append(f"{where}: total_chunks={info['total_chunks']} but {n} episodes fill {chunks} chunk(s)")
    stats_path = root / EPISODES_STATS_JSONL
    if stats_path.is_file():
        try:
            rows = read_jsonl(stats_path)
        except DatasetError as e:
            return problems + [str(e)]
        have = {r.get("episode_index") for r in rows}
        lacking = [e["episode_index"] for e in episodes if e["episode_index"] not in have]
        if lacking:
            problems.append(f"{stats_path}: no stats for episode(s) {brief_list(lacking)}")
    elif info.get("codebase_version") != "v2.0" or not (root / "meta/stats.json").is_file():
        problems.append(f"{stats_path}: missing")  # v2.0 kept one meta/stats.json instead
    return problems


def brief_list(values: list, limit: int = 8) -> str:
    """Shorten a list of indices for a message: "0, 1, 2 and 5 more"."""
    shown = ", ".join(str(v) for v in values[:limit])
    return shown + (f" and {len(values) - limit} more" if len(values) > limit else "")
