"""An atomic, resumable LeRobot v3.0 writer (what `unilact collect` and `unilact depth` write).

Choices of ours, all documented in docs/dataset-format.md:
- RGB is an H.264 4:4:4 mp4 per episode (`file_index` = the episode's slot), or PNG bytes in the
  data parquet with `rgb_format="image"`; depth is a 16-bit millimetre PNG in the data parquet,
  feature `<camera>_depth` flagged `is_depth_map`, `depth_unit: "mm"`, 0 = invalid.
- Writing is two-phase. Episodes are *staged* (each written to a temp name, then renamed; a small
  JSON written last commits it) while `.unilact-partial.json` marks the folder incomplete. Then
  `finalize` writes the data/meta files and `meta/info.json` last, and removes the marker. A
  folder with the marker, or without info.json, never reads as a dataset.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from unilact.atomic import atomic_path, write_json_atomic
from unilact.data.episode import Episode
from unilact.data.lerobot import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_MB,
    DATA_PATH,
    EPISODES_PATH,
    PARTIAL_MARKER,
    STAGING,
    TASKS_PATH,
    VIDEO_FILES_SIZE_MB,
    VIDEO_PATH,
)
from unilact.data.lerobot_stats import aggregate_stats, array_stats, depth_stats, image_stats, scalar_stats
from unilact.data.media import VIDEO_CODEC, VIDEO_PIX_FMT, depth_to_mm, encode_png, encode_video
from unilact.errors import DatasetError


def write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as the hub writes it: column `task_index`, the task strings as the pandas index.

    LeRobot reads an item's `task` as `tasks.iloc[task_index].name`, i.e. from the pandas index: a
    file with a plain `task` column and no pandas metadata hands every item an integer instead.
    """
    import pandas as pd  # imported here only: it adds ~0.3 s to every `unilact` start

    # dtype=object: an arrow `string` index with numpy_type "object", as pandas 2 (the hub's writer)
    # stores it; pandas 3's default `str` dtype would write `large_string` with numpy_type "str".
    index = pd.Index(tasks, name="task", dtype=object)
    frame = pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=index)
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, engine="pyarrow")


@dataclass
class Features:
    """The camera and vector features of a dataset we write; 0 / False leaves a feature out."""

    camera: str
    height: int
    width: int
    state_dim: int  # 0: no observation.state
    action_dim: int  # 0: no action
    fps: float
    rgb_format: str = "video"  # "video" | "image"
    depth: bool = True
    success: bool = True
    depth_info: dict | None = None  # extra `info` of the depth feature (e.g. a non-metric source)

    @property
    def rgb_key(self) -> str:
        return f"observation.images.{self.camera}"

    @property
    def depth_key(self) -> str:
        return f"observation.images.{self.camera}_depth"

    def info_features(self, crf: int) -> dict:
        hw = {"names": ["height", "width", "channels"]}
        rgb = {"dtype": self.rgb_format, "shape": [self.height, self.width, 3], **hw}
        if self.rgb_format == "video":
            rgb["info"] = {
                "video.height": self.height,
                "video.width": self.width,
                "video.codec": VIDEO_CODEC,
                "video.pix_fmt": VIDEO_PIX_FMT,
                "video.crf": crf,
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": 3,
                "has_audio": False,
            }
        scalar = {"shape": [1], "names": None}
        out = {self.rgb_key: rgb}
        if self.depth:
            depth_info = {"is_depth_map": True, "depth_unit": "mm", "invalid_value": 0, **(self.depth_info or {})}
            out[self.depth_key] = {"dtype": "image", "shape": [self.height, self.width, 1], **hw, "info": depth_info}
        if self.state_dim:
            out["observation.state"] = {"dtype": "float32", "shape": [self.state_dim], "names": None}
        if self.action_dim:
            out["action"] = {"dtype": "float32", "shape": [self.action_dim], "names": None}
        if self.success:
            out["next.success"] = {"dtype": "bool", **scalar}
        for name, dtype in (
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ):
            out[name] = {"dtype": dtype, **scalar}
        return out


_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _image_column(pngs: list[bytes]) -> pa.Array:
    return pa.array([{"bytes": b, "path": None} for b in pngs], type=_IMAGE_STRUCT)


def video_relpath(key: str, slot: int) -> str:
    return VIDEO_PATH.format(video_key=key, chunk_index=slot // CHUNKS_SIZE, file_index=slot % CHUNKS_SIZE)


class LeRobotWriter:
    """Stages episodes into `root` (any order, any process), then `finalize`s a v3.0 dataset."""

    def __init__(self, root: Path, features: Features, crf: int = 0, depth_max_m: float = 10.0):
        self.root, self.features, self.crf, self.depth_max_m = Path(root), features, crf, depth_max_m
        self.staging = self.root / STAGING

    def staged_slots(self) -> list[int]:
        return sorted(int(p.stem.split("_")[1]) for p in self.staging.glob("episode_*.json"))

    def clean_temporaries(self) -> int:
        """Remove what an interrupted writer left half-written; -> number of files removed."""
        stray = list(self.root.rglob("*.tmp-*"))
        for p in stray:
            p.unlink(missing_ok=True)
        return len(stray)

    def write_episode(self, slot: int, ep: Episode, meta: dict) -> None:
        """Stage one episode atomically: media first, then its JSON, which commits it."""
        f = self.features
        if ep.rgb.shape[1:] != (f.height, f.width, 3):
            raise DatasetError(f"episode slot {slot}: rgb {ep.rgb.shape[1:]} != {(f.height, f.width, 3)}")
        t = len(ep)
        columns = {
            "frame_index": pa.array(np.arange(t), type=pa.int64()),
            "timestamp": pa.array(np.arange(t, dtype=np.float32) / np.float32(f.fps), type=pa.float32()),
        }
        stats = {f.rgb_key: image_stats(ep.rgb.astype(np.float32) / 255.0)}
        for key, arr, dim in (("observation.state", ep.states, f.state_dim), ("action", ep.actions, f.action_dim)):
            if not dim:
                continue
            if arr is None or arr.shape[1] != dim:
                got = None if arr is None else arr.shape[1]
                raise DatasetError(f"episode slot {slot}: {key} has {got} values per frame, dataset expects {dim}")
            columns[key] = pa.array(list(arr), type=pa.list_(pa.float32()))
            stats[key] = array_stats(arr)
        if f.success:
            success = ep.success if ep.success is not None else np.zeros(t, bool)
            columns["next.success"] = pa.array(success, type=pa.bool_())
        if f.depth:
            if ep.depth is None:
                raise DatasetError(f"episode slot {slot}: no depth, but the dataset has {f.depth_key}")
            depth_mm = depth_to_mm(ep.depth, self.depth_max_m)
            columns[f.depth_key] = _image_column([encode_png(d) for d in depth_mm])
            stats[f.depth_key] = depth_stats(depth_mm)
        if f.rgb_format == "image":
            columns[f.rgb_key] = _image_column([encode_png(im) for im in ep.rgb])
        else:
            video = self.root / video_relpath(f.rgb_key, slot)
            with atomic_path(video) as tmp:
                encode_video(ep.rgb, tmp, f.fps, self.crf)
        with atomic_path(self.staging / f"episode_{slot:06d}.parquet") as tmp:
            pq.write_table(pa.table(columns), tmp)
        record = {"slot": slot, "length": t, "instruction": ep.instruction, "task_name": ep.task, "role": ep.role}
        write_json_atomic(self.staging / f"episode_{slot:06d}.json", {**record, **meta, "stats": stats})

    def finalize(self, robot_type: str, extra_meta: dict) -> dict:
        """Write data, episodes, tasks, stats and (last) info.json; drop staging. -> info."""
        records = [json.loads((self.staging / f"episode_{s:06d}.json").read_text()) for s in self.staged_slots()]
        if not records:
            raise DatasetError(f"{self.root}: no episodes to finalize")
        f = self.features
        instructions = list(dict.fromkeys(r["instruction"] for r in records))
        task_index = {s: i for i, s in enumerate(instructions)}

        episodes, tables, file_index, file_bytes, index0 = [], [], 0, 0, 0
        for ep_index, r in enumerate(records):
            table = pq.read_table(self.staging / f"episode_{r['slot']:06d}.parquet")
            n = table.num_rows
            table = (
                table.append_column("episode_index", pa.array(np.full(n, ep_index), pa.int64()))
                .append_column("index", pa.array(np.arange(index0, index0 + n), pa.int64()))
                .append_column("task_index", pa.array(np.full(n, task_index[r["instruction"]]), pa.int64()))
            )
            r["stats"] |= scalar_stats(table)
            size = table.nbytes
            if tables and file_bytes + size > DATA_FILES_SIZE_MB * 2**20:
                self._write_data_file(tables, file_index)
                tables, file_index, file_bytes = [], file_index + 1, 0
            tables.append(table)
            file_bytes += size
            row = {
                "episode_index": ep_index,
                "tasks": [r["instruction"]],
                "length": n,
                "data/chunk_index": file_index // CHUNKS_SIZE,
                "data/file_index": file_index % CHUNKS_SIZE,
                "dataset_from_index": index0,
                "dataset_to_index": index0 + n,
            }
            if f.rgb_format == "video":
                row |= {
                    f"videos/{f.rgb_key}/chunk_index": r["slot"] // CHUNKS_SIZE,
                    f"videos/{f.rgb_key}/file_index": r["slot"] % CHUNKS_SIZE,
                    f"videos/{f.rgb_key}/from_timestamp": 0.0,
                    f"videos/{f.rgb_key}/to_timestamp": n / f.fps,
                }
            row |= {k: v for k, v in r.items() if k not in ("slot", "length", "instruction", "stats")}
            for feat, st in r["stats"].items():
                row |= {f"stats/{feat}/{k}": np.asarray(v, np.float64).reshape(-1).tolist() for k, v in st.items()}
            episodes.append(row)
            index0 += n
        self._write_data_file(tables, file_index)

        with atomic_path(self.root / EPISODES_PATH) as tmp:
            pq.write_table(pa.Table.from_pylist(episodes), tmp)
        write_tasks(self.root / TASKS_PATH, instructions)
        write_json_atomic(self.root / "meta/stats.json", aggregate_stats([r["stats"] for r in records]))
        write_json_atomic(self.root / "meta/unilact.json", extra_meta)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(records),
            "total_frames": index0,
            "total_tasks": len(instructions),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
            "fps": f.fps,
            "splits": {"train": f"0:{len(records)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if f.rgb_format == "video" else None,
            "features": f.info_features(self.crf),
        }
        write_json_atomic(self.root / "meta/info.json", info)  # from here on the dataset is complete
        (self.root / PARTIAL_MARKER).unlink(missing_ok=True)
        shutil.rmtree(self.staging, ignore_errors=True)
        return info

    def _write_data_file(self, tables: list[pa.Table], file_index: int) -> None:
        rel = DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE, file_index=file_index % CHUNKS_SIZE)
        with atomic_path(self.root / rel) as tmp:
            pq.write_table(pa.concat_tables(tables), tmp)
