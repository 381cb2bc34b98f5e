"""LeRobot v3.0 datasets: an atomic, resumable writer and a reader returning `Episode`s.

Layout and field names follow `shared/specs/lerobot.md` (lerobot 0.6). Choices of ours, all
documented in docs/dataset-format.md:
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
import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from unilact.data.episode import Episode
from unilact.data.media import (
    VIDEO_CODEC,
    VIDEO_PIX_FMT,
    decode_png,
    decode_video,
    depth_to_mm,
    encode_png,
    encode_video,
    mm_to_depth,
)
from unilact.data.sources import EpisodeSource
from unilact.errors import DatasetError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
PARTIAL_MARKER = ".unilact-partial.json"
STAGING = ".staging"
STAT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


# ---------------------------------------------------------------- atomic files


@contextmanager
def atomic_path(path: Path):
    """Yield a temp path beside `path`; rename it onto `path` only if the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: Path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ---------------------------------------------------------------- statistics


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
    """Stats of the valid depth values in metres, shaped (1, 1, 1) like a 1-channel image."""
    values = mm_to_depth(depth_mm[depth_mm > 0][::7])
    stats = array_stats(values[:, None] if values.size else np.zeros((1, 1)))
    return {k: (np.asarray(v).reshape(1, 1, 1).tolist() if k != "count" else v) for k, v in stats.items()}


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


# ---------------------------------------------------------------- writer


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
        for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                            ("index", "int64"), ("task_index", "int64")):  # fmt: skip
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
        with atomic_path(self.root / "meta/tasks.parquet") as tmp:
            tasks = pa.table({"task_index": pa.array(range(len(instructions)), pa.int64()), "task": instructions})
            pq.write_table(tasks, tmp)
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


# ---------------------------------------------------------------- reader


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _read_parquet(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"{path}: unreadable parquet ({e})") from None


def check_not_partial(root: Path) -> None:
    marker = root / PARTIAL_MARKER
    if marker.exists():
        try:
            state = json.loads(marker.read_text())
        except (OSError, json.JSONDecodeError):
            state = {}
        done = len(list((root / STAGING).glob("episode_*.json")))
        total = state.get("total_slots", "?")
        raise DatasetError(
            f"{root}: incomplete collection ({done}/{total} episodes staged); "
            f"finish it with `unilact collect --out {root} --resume`"
        )


class LeRobotDataset(EpisodeSource):
    """Read access to a complete LeRobot v3.0 dataset: metadata eagerly, frames per episode.

    `rgb_key` / `depth_key` choose the camera features (default: the first non-depth camera and
    the first feature flagged `is_depth_map`).
    """

    def __init__(self, root: str | Path, rgb_key: str | None = None, depth_key: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset directory")
        check_not_partial(self.root)
        self.info = _read_json(self.root / "meta/info.json")
        version = self.info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise DatasetError(
                f"{self.root / 'meta/info.json'}: codebase_version {version!r} is not supported (want {CODEBASE_VERSION!r})"
            )
        for key in ("fps", "features", "total_episodes", "total_frames", "data_path"):
            if key not in self.info:
                raise DatasetError(f"{self.root / 'meta/info.json'}: field {key!r} missing")
        self.format = f"LeRobot {version}"
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        self.rgb_key, self.depth_key = self._camera_keys(rgb_key, depth_key)
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode metadata files")
        self.episodes = pa.concat_tables([_read_parquet(p) for p in files]).to_pylist()
        self.episodes.sort(key=lambda e: e["episode_index"])
        tasks = _read_parquet(self.root / "meta/tasks.parquet").to_pylist()
        self.tasks = {t["task_index"]: t["task"] for t in tasks}
        for e in self.episodes:
            e.setdefault("role", "demo")
            e.setdefault("instruction", (e.get("tasks") or [""])[0])
            e.setdefault("task_name", e["instruction"])
        extra = self.root / "meta/unilact.json"
        self.extra = _read_json(extra) if extra.exists() else {}
        self._data_cache: tuple[Path, pa.Table] | None = None

    def _camera_keys(self, rgb_key: str | None, depth_key: str | None) -> tuple[str, str | None]:
        where = self.root / "meta/info.json"
        cams = {k: v for k, v in self.features.items() if v.get("dtype") in ("video", "image")}
        depth = [k for k, v in cams.items() if (v.get("info") or {}).get("is_depth_map")]
        rgb = [k for k in cams if k not in depth]
        for key, name in ((rgb_key, "rgb_key"), (depth_key, "depth_key")):
            if key is not None and key not in cams:
                raise DatasetError(f"{where}: {name}={key!r} is not a camera feature (cameras: {', '.join(cams)})")
        if rgb_key is None and not rgb:
            raise DatasetError(f"{where}: no RGB camera feature")
        return rgb_key or rgb[0], depth_key or (depth[0] if depth else None)

    def modalities(self) -> dict[str, str | None]:
        rgb = self.features[self.rgb_key]
        h, w = rgb["shape"][:2]
        depth = self.features[self.depth_key]["info"].get("depth_unit") if self.depth_key else None
        return {
            "rgb": f"{self.rgb_key} ({rgb['dtype']}, {h}x{w})",
            "depth": f"{self.depth_key} ({depth})" if self.depth_key else None,
            "state": str(self.features["observation.state"]["shape"]) if "observation.state" in self.features else None,
            "action": str(self.features["action"]["shape"]) if "action" in self.features else None,
        }

    def check(self) -> list[str]:
        info, where = self.info, self.root / "meta/info.json"
        problems = []
        if info["total_episodes"] != len(self.episodes):
            problems.append(
                f"{where}: total_episodes={info['total_episodes']} but meta/episodes has {len(self.episodes)} rows"
            )
        missing = [c for c in _EPISODE_COLUMNS if self.episodes and c not in self.episodes[0]]
        if missing:
            problems.append(f"{self.root / 'meta/episodes'}: columns missing: {', '.join(missing)}")
            return problems
        if self.num_frames != info["total_frames"]:
            problems.append(
                f"{where}: total_frames={info['total_frames']} but episode lengths sum to {self.num_frames}"
            )
        if info.get("total_tasks") is not None and info["total_tasks"] != len(self.tasks):
            problems.append(f"{where}: total_tasks={info['total_tasks']} but meta/tasks.parquet has {len(self.tasks)}")
        indices = [e["episode_index"] for e in self.episodes]
        if indices != list(range(len(indices))):
            problems.append(f"{self.root / 'meta/episodes'}: episode_index is not 0..{len(indices) - 1}")
        for e in self.episodes:
            if e["dataset_to_index"] - e["dataset_from_index"] != e["length"]:
                problems.append(
                    f"{self.root}: episode {e['episode_index']}: dataset_from/to_index do not span length {e['length']}"
                )
        if not (self.root / "meta/stats.json").is_file():
            problems.append(f"{self.root / 'meta/stats.json'}: missing")
        return problems

    def _data_table(self, meta: dict) -> pa.Table:
        rel = self.info["data_path"].format(chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"])
        path = self.root / rel
        if self._data_cache is None or self._data_cache[0] != path:
            self._data_cache = (path, _read_parquet(path))
        return self._data_cache[1]

    def episode(self, i: int, load_rgb: bool = True) -> Episode:
        meta = self.episodes[i]
        table = self._data_table(meta)
        ep_col = table.column("episode_index").to_numpy()
        rows = np.flatnonzero(ep_col == meta["episode_index"])
        where = f"{self.root}: episode {meta['episode_index']}"
        if len(rows) != meta["length"]:
            raise DatasetError(f"{where}: {len(rows)} data rows, metadata says length {meta['length']}")
        part = table.take(pa.array(rows))
        order = np.argsort(part.column("frame_index").to_numpy(), kind="stable")
        part = part.take(pa.array(order))
        rgb = self._rgb(meta, part, where) if load_rgb else np.zeros((len(rows), 1, 1, 3), np.uint8)
        depth = None
        if self.depth_key is not None and self.depth_key in part.column_names:
            unit = self.features[self.depth_key].get("info", {}).get("depth_unit", "mm")
            pngs = part.column(self.depth_key).combine_chunks().field("bytes").to_pylist()
            raw = np.stack([decode_png(b, f"{where} {self.depth_key} frame {k}") for k, b in enumerate(pngs)])
            depth = mm_to_depth(raw) if unit == "mm" else raw.astype(np.float32)
            if not load_rgb:
                rgb = np.zeros(depth.shape + (3,), np.uint8)
        cols = part.column_names
        task_idx = int(part.column("task_index")[0].as_py())
        return Episode(
            rgb=rgb,
            depth=depth,
            actions=_vector(part, "action", where) if "action" in cols else None,
            states=_vector(part, "observation.state", where) if "observation.state" in cols else None,
            success=part.column("next.success").to_numpy(zero_copy_only=False) if "next.success" in cols else None,
            instruction=self.tasks.get(task_idx, (meta.get("tasks") or [""])[0]),
            task=meta["task_name"],
            fps=self.fps,
            role=meta["role"],
            index=int(meta["episode_index"]),
            meta={k: v for k, v in meta.items() if not k.startswith(("stats/", "videos/", "data/"))},
        )

    def _rgb(self, meta: dict, part: pa.Table, where: str) -> np.ndarray:
        feat = self.features[self.rgb_key]
        if feat["dtype"] == "image":
            pngs = part.column(self.rgb_key).combine_chunks().field("bytes").to_pylist()
            return np.stack([decode_png(b, f"{where} {self.rgb_key} frame {k}") for k, b in enumerate(pngs)])
        prefix = f"videos/{self.rgb_key}/"
        rel = self.info["video_path"].format(
            video_key=self.rgb_key, chunk_index=meta[prefix + "chunk_index"], file_index=meta[prefix + "file_index"]
        )
        frames = decode_video(self.root / rel, meta[prefix + "from_timestamp"], meta["length"])
        if len(frames) != meta["length"]:
            raise DatasetError(f"{self.root / rel}: {len(frames)} frames decoded, episode has {meta['length']}")
        return frames


def _vector(table: pa.Table, name: str, where: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    try:
        return np.stack(col.to_numpy(zero_copy_only=False)).astype(np.float32)
    except ValueError:
        raise DatasetError(f"{where}: column {name!r} has rows of different lengths") from None
