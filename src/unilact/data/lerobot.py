"""LeRobot datasets read as `Episode`s: the v3.0 layout and its reader.

The reader takes v3.0 as LeRobot writes it (episodes concatenated per data and video file, several
cameras, image or video features, depth maps) and v2.1 / v2.0 (`lerobot_v21.py`). The layout and
field names are LeRobot's (docs/dataset-format.md); `lerobot_writer.py` writes this layout and
`lerobot_stats.py` computes its statistics.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from unilact.data.episode import Episode, EpisodeSource
from unilact.data.lerobot_v21 import (
    EPISODES_JSONL,
    TASKS_JSONL,
    V21_VERSIONS,
    brief_list,
    check_v21,
    read_v21_metadata,
)
from unilact.data.media import decode_png, decode_video, mm_to_depth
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
TASKS_PATH = "meta/tasks.parquet"
_EPISODE_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)


def read_tasks(path: Path) -> dict[int, str]:
    """{task_index: task} of a v3.0 tasks.parquet, in either layout found in the wild: the task strings
    as the pandas index (the hub's; stored as a column named `task` or `__index_level_0__`) or as a
    plain `task` column (our files before the hub layout)."""
    table = _read_parquet(path)
    names = table.column_names
    try:
        index_columns = (table.schema.pandas_metadata or {}).get("index_columns", [])
    except ValueError:  # pandas metadata that is not JSON: only plain columns are usable
        index_columns = []
    candidates = ["task"] + [c for c in index_columns if isinstance(c, str)]  # a RangeIndex is a dict here
    column = next((c for c in candidates if c in names), None)
    if "task_index" not in names or column is None:
        raise DatasetError(
            f"{path}: want column task_index and the task strings as the pandas index or a column 'task', "
            f"got columns {names}"
        )
    kind = table.schema.field(column).type
    if not (pa.types.is_string(kind) or pa.types.is_large_string(kind)):
        raise DatasetError(f"{path}: column {column!r} holds {kind}, not task strings")
    indices = table.column("task_index").to_pylist()
    return dict(zip(indices, table.column(column).to_pylist(), strict=True))


SUPPORTED_VERSIONS = (CODEBASE_VERSION, *V21_VERSIONS)
NO_DEPTH = "none"  # depth_key=NO_DEPTH reads a dataset without its depth feature
DEPTH_QMAX = 4095  # LeRobot 0.6 depth video holds 12-bit codes
# LeRobot 0.6's quantiser settings, used where a depth feature's `info` leaves one out
DEPTH_VIDEO_DEFAULTS = {"video.depth_min": 0.01, "video.depth_max": 10.0, "video.shift": 3.5, "video.use_log": True}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """The table at `path`, only those of `columns` it has when given."""
    try:
        if columns is not None:
            present = set(pq.read_schema(path).names)
            columns = [c for c in columns if c in present]
        return pq.read_table(path, columns=columns)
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


def is_depth_feature(feature: dict) -> bool:
    info = feature.get("info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


class LeRobotDataset(EpisodeSource):
    """Read access to a complete LeRobot v3.0 or v2.1 / v2.0 dataset: metadata eagerly, frames per episode.

    `rgb_key` / `depth_key` choose the camera features (default: the first non-depth camera and the
    first feature flagged `is_depth_map` of the same size; `depth_key="none"` reads no depth).
    """

    def __init__(self, root: str | Path, rgb_key: str | None = None, depth_key: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset directory")
        check_not_partial(self.root)
        where = self.root / "meta/info.json"
        self.info = _read_json(where)
        self.version = self.info.get("codebase_version")
        if self.version not in SUPPORTED_VERSIONS:
            raise DatasetError(
                f"{where}: codebase_version {self.version!r} is not supported (want one of {', '.join(SUPPORTED_VERSIONS)})"
            )
        for key in ("fps", "features", "total_episodes", "total_frames", "data_path"):
            if key not in self.info:
                raise DatasetError(f"{where}: field {key!r} missing")
        self.format = f"LeRobot {self.version}"
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        self.cameras = [k for k, v in self.features.items() if v.get("dtype") in ("video", "image")]
        self.rgb_key, self.depth_key = self._camera_keys(rgb_key, depth_key)
        if self.version == CODEBASE_VERSION:
            self.episodes_where, self.tasks_where = self.root / "meta/episodes", self.root / TASKS_PATH
            self.episodes, self.tasks = self._read_v30_metadata()
        else:
            self.episodes_where, self.tasks_where = self.root / EPISODES_JSONL, self.root / TASKS_JSONL
            self.episodes, self.tasks = read_v21_metadata(self.root, self.info)
        for e in self.episodes:
            e["role"] = e.get("role") or "demo"
            e["instruction"] = e.get("instruction") or (e.get("tasks") or [""])[0]
            e["task_name"] = e.get("task_name") or e["instruction"]
        extra = self.root / "meta/unilact.json"
        self.extra = _read_json(extra) if extra.exists() else {}
        self._data_cache: tuple[Path, pa.Table] | None = None

    def _read_v30_metadata(self) -> tuple[list[dict], dict[int, str]]:
        files = sorted(self.episodes_where.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.episodes_where}: no episode metadata files")
        try:  # files written at different times may differ in columns or integer widths
            table = pa.concat_tables([_read_parquet(p) for p in files], promote_options="permissive")
        except pa.ArrowException as e:
            raise DatasetError(f"{self.episodes_where}: files disagree on their columns ({e})") from None
        for col in ("episode_index", "length"):
            if col not in table.column_names:
                raise DatasetError(f"{self.episodes_where}: column {col!r} missing")
        episodes = sorted(table.to_pylist(), key=lambda e: e["episode_index"])
        return episodes, read_tasks(self.tasks_where)

    def _camera_keys(self, rgb_key: str | None, depth_key: str | None) -> tuple[str, str | None]:
        where = self.root / "meta/info.json"
        depth = [k for k in self.cameras if is_depth_feature(self.features[k])]
        rgb = [k for k in self.cameras if k not in depth]
        for key, name in ((rgb_key, "rgb_key"), (None if depth_key == NO_DEPTH else depth_key, "depth_key")):
            if key is not None and key not in self.cameras:
                raise DatasetError(
                    f"{where}: {name}={key!r} is not a camera feature (cameras: {', '.join(self.cameras) or 'none'})"
                )
        if rgb_key in depth:
            raise DatasetError(f"{where}: rgb_key={rgb_key!r} is a depth map (RGB cameras: {', '.join(rgb) or 'none'})")
        if depth_key not in (None, NO_DEPTH) and depth_key not in depth:
            raise DatasetError(
                f"{where}: depth_key={depth_key!r} is not flagged is_depth_map (depth features: {', '.join(depth) or 'none'})"
            )
        # the main camera: a wrist camera only when there is no other (LIBERO: image, wrist_image)
        rgb_key = rgb_key or next((k for k in rgb if not _is_wrist_camera(k)), rgb[0] if rgb else None)
        if rgb_key is None:
            raise DatasetError(f"{where}: no RGB camera feature")
        size = self._size(rgb_key)
        if depth_key is None:  # a depth map must line up with the RGB frames pixel for pixel
            depth_key = next((k for k in depth if self._size(k) == size), None)
        elif depth_key == NO_DEPTH:
            depth_key = None
        elif self._size(depth_key) != size:
            raise DatasetError(
                f"{where}: depth_key={depth_key!r} is {self._size(depth_key)} but rgb_key={rgb_key!r} is {size}"
            )
        return rgb_key, depth_key

    def _size(self, key: str) -> tuple[int, int]:
        return tuple(self.features[key]["shape"][:2])

    @property
    def depth_is_metric(self) -> bool:
        """Datasets written by `unilact depth` from a relative model say `is_metric: false`."""
        info = self.features.get(self.depth_key, {}).get("info") or {} if self.depth_key else {}
        return bool(info.get("is_metric", True))

    def modalities(self) -> dict[str, str | None]:
        rgb = self.features[self.rgb_key]
        h, w = rgb["shape"][:2]
        depth = None
        if self.depth_key:
            feat = self.features[self.depth_key]
            unit = (feat.get("info") or {}).get("depth_unit", "?")
            depth = f"{self.depth_key} ({unit}{', video' if feat['dtype'] == 'video' else ''})"
        return {
            "rgb": f"{self.rgb_key} ({rgb['dtype']}, {h}x{w})",
            "depth": depth,
            "state": str(self.features["observation.state"]["shape"]) if "observation.state" in self.features else None,
            "action": str(self.features["action"]["shape"]) if "action" in self.features else None,
        }

    # ------------------------------------------------------------ metadata checks

    def check(self) -> list[str]:
        """Every metadata inconsistency and every data or video file the episodes name but the folder lacks."""
        info, where = self.info, self.root / "meta/info.json"
        problems = []
        if info["total_episodes"] != len(self.episodes):
            problems.append(
                f"{where}: total_episodes={info['total_episodes']} but {self.episodes_where.relative_to(self.root)} "
                f"has {len(self.episodes)} rows"
            )
        missing = [c for c in _EPISODE_COLUMNS if any(e.get(c) is None for e in self.episodes)]
        if missing:
            problems.append(f"{self.episodes_where}: columns missing: {', '.join(missing)}")
            return problems
        if self.num_frames != info["total_frames"]:
            problems.append(
                f"{where}: total_frames={info['total_frames']} but episode lengths sum to {self.num_frames}"
            )
        if info.get("total_tasks") is not None and info["total_tasks"] != len(self.tasks):
            name = self.tasks_where.relative_to(self.root)
            problems.append(f"{where}: total_tasks={info['total_tasks']} but {name} has {len(self.tasks)}")
        problems += self._check_indices() + self._check_tasks() + self._check_files()
        if self.version == CODEBASE_VERSION:
            problems += self._check_spans() + self._check_video_times()
            if not (self.root / "meta/stats.json").is_file():
                problems.append(f"{self.root / 'meta/stats.json'}: missing")
        else:
            problems += check_v21(self.root, info, self.episodes)
        return problems

    def _check_indices(self) -> list[str]:
        indices = [e["episode_index"] for e in self.episodes]
        if indices == list(range(len(indices))):
            return []
        counts = Counter(indices)
        gaps = [i for i in range(max(indices) + 1) if i not in counts]
        repeated = sorted(i for i, c in counts.items() if c > 1)
        detail = [f"missing {brief_list(gaps)}"] if gaps else []
        detail += [f"repeated {brief_list(repeated)}"] if repeated else []
        detail += [] if min(indices) >= 0 else ["negative values"]
        return [f"{self.episodes_where}: episode_index is not 0..{len(indices) - 1} ({'; '.join(detail)})"]

    def _check_tasks(self) -> list[str]:
        known = set(self.tasks.values())
        return [
            f"{self.episodes_where}: episode {e['episode_index']}: task {t!r} is not in {self.tasks_where.name}"
            for e in self.episodes
            for t in (e.get("tasks") or [])
            if t not in known
        ]

    def _check_spans(self) -> list[str]:
        problems, end = [], 0
        for e in self.episodes:
            name = f"{self.root}: episode {e['episode_index']}"
            if e["dataset_to_index"] - e["dataset_from_index"] != e["length"]:
                problems.append(f"{name}: dataset_from/to_index do not span length {e['length']}")
            if e["dataset_from_index"] != end:
                problems.append(f"{name}: dataset_from_index={e['dataset_from_index']}, previous episode ends at {end}")
            end = e["dataset_to_index"]
        return problems

    def _check_video_times(self) -> list[str]:
        problems = []
        for key in self._video_keys():
            cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
            lacking = [c for c in cols if any(e.get(c) is None for e in self.episodes)]
            if lacking:
                problems.append(f"{self.episodes_where}: columns missing: {', '.join(lacking)}")
                continue
            for e in self.episodes:
                frames = (e[cols[3]] - e[cols[2]]) * self.fps
                if abs(frames - e["length"]) > 1:  # LeRobot measures durations from the encoded file
                    problems.append(
                        f"{self.root}: episode {e['episode_index']}: {key} from/to_timestamp span {frames:.1f} frames, "
                        f"length is {e['length']}"
                    )
        return problems

    def _check_files(self) -> list[str]:
        # Worded as `episode()` words them, so `validate` can merge the two reports of one file.
        try:
            files = {self._path(self.info["data_path"], e, "data/"): "missing" for e in self.episodes}
        except DatasetError as e:  # an unusable path template
            return [str(e)]
        for key in self._video_keys():
            for e in self.episodes:
                try:
                    files[self._video_location(e, key, "")[0]] = "video file missing"
                except DatasetError:
                    continue  # a missing column, reported by _check_video_times
        return [f"{path}: {what}" for path, what in files.items() if not path.is_file()]

    def _video_keys(self) -> list[str]:
        return [k for k in self.cameras if self.features[k]["dtype"] == "video"]

    # ------------------------------------------------------------ frames

    def _path(self, template: str, meta: dict, prefix: str, **names) -> Path:
        chunk, file = meta[prefix + "chunk_index"], meta[prefix + "file_index"]
        try:  # v3.0 templates name chunk and file, v2.1 ones the episode; format() ignores unused names
            rel = template.format(
                chunk_index=chunk, file_index=file, episode_chunk=chunk, episode_index=meta["episode_index"], **names
            )
        except (KeyError, IndexError, ValueError, TypeError) as e:
            raise DatasetError(f"{self.root / 'meta/info.json'}: path template {template!r} unusable ({e!r})") from None
        return self.root / rel

    def _video_location(self, meta: dict, key: str, where: str) -> tuple[Path, float]:
        """-> (video file, from_timestamp) of `key` for the episode `meta`."""
        prefix = f"videos/{key}/"
        if meta.get(prefix + "chunk_index") is None or meta.get(prefix + "file_index") is None:
            raise DatasetError(f"{where}: {self.episodes_where} has no {prefix}chunk_index / file_index")
        if not self.info.get("video_path"):
            raise DatasetError(f"{self.root / 'meta/info.json'}: {key} is a video feature but video_path is not set")
        path = self._path(self.info["video_path"], meta, prefix, video_key=key)
        return path, float(meta.get(prefix + "from_timestamp") or 0.0)

    def _seek(self, from_timestamp: float) -> float:
        # Half a frame early: ffmpeg's accurate seek then starts at the episode's first frame even
        # when the stored timestamp is a rounding error past it.
        return max(0.0, from_timestamp - 0.5 / self.fps) if from_timestamp > 0 else 0.0

    def _data_table(self, meta: dict) -> pa.Table:
        path = self._path(self.info["data_path"], meta, "data/")
        if self._data_cache is None or self._data_cache[0] != path:
            wanted = ["episode_index", "frame_index", "task_index", "action", "observation.state", "next.success"]
            wanted += [k for k in (self.rgb_key, self.depth_key) if k and self.features[k]["dtype"] == "image"]
            self._data_cache = (path, _read_parquet(path, wanted))
        return self._data_cache[1]

    def _rows(self, meta: dict, where: str) -> pa.Table:
        """The episode's rows of its data file, in frame order."""
        table = self._data_table(meta)
        if "episode_index" not in table.column_names:
            raise DatasetError(f"{self._path(self.info['data_path'], meta, 'data/')}: column 'episode_index' missing")
        rows = np.flatnonzero(table.column("episode_index").to_numpy() == meta["episode_index"])
        if len(rows) != meta["length"]:
            raise DatasetError(f"{where}: {len(rows)} data rows, metadata says length {meta['length']}")
        part = table.take(pa.array(rows))
        if "frame_index" in part.column_names:
            part = part.take(pa.array(np.argsort(part.column("frame_index").to_numpy(), kind="stable")))
        return part

    def episode(self, i: int, load_rgb: bool = True) -> Episode:
        meta = self.episodes[i]
        where = f"{self.root}: episode {meta['episode_index']}"
        part = self._rows(meta, where)
        rgb = self._rgb(meta, part, where) if load_rgb else None
        depth = self._depth(meta, part, where) if self.depth_key else None
        if rgb is None:
            rgb = np.zeros((part.num_rows, *(depth.shape[1:] if depth is not None else (1, 1)), 3), np.uint8)
        cols = part.column_names
        tasks = meta.get("tasks") or [""]
        task_idx = int(part.column("task_index")[0].as_py()) if "task_index" in cols else None
        return Episode(
            rgb=rgb,
            depth=depth,
            actions=_vector(part, "action", where) if "action" in cols else None,
            states=_vector(part, "observation.state", where) if "observation.state" in cols else None,
            success=part.column("next.success").to_numpy(zero_copy_only=False) if "next.success" in cols else None,
            instruction=self.tasks.get(task_idx, tasks[0]),
            task=meta["task_name"],
            fps=self.fps,
            role=meta["role"],
            index=int(meta["episode_index"]),
            meta={k: v for k, v in meta.items() if not k.startswith(("stats/", "videos/", "data/", "meta/"))},
        )

    def _rgb(self, meta: dict, part: pa.Table, where: str) -> np.ndarray:
        if self.features[self.rgb_key]["dtype"] == "image":
            return _stack([_as_rgb(im) for im in self._images(self.rgb_key, part, where)], f"{where} {self.rgb_key}")
        path, start = self._video_location(meta, self.rgb_key, where)
        frames = decode_video(path, self._seek(start), meta["length"])
        if len(frames) != meta["length"]:
            raise DatasetError(f"{path}: {len(frames)} frames decoded from {start:.3f} s, episode has {meta['length']}")
        return frames

    def _depth(self, meta: dict, part: pa.Table, where: str) -> np.ndarray:
        """The episode's depth in metres, (T, H, W) float32, 0 = invalid."""
        feat = self.features[self.depth_key]
        info = feat.get("info") or {}
        if feat["dtype"] == "video":
            path, start = self._video_location(meta, self.depth_key, where)
            codes = decode_depth_codes(path, self._seek(start), meta["length"])
            if len(codes) != meta["length"]:
                raise DatasetError(f"{path}: {len(codes)} depth frames decoded, episode has {meta['length']}")
            return dequantize_depth(codes, info)
        images = [im[..., 0] if im.ndim == 3 else im for im in self._images(self.depth_key, part, where)]
        raw = _stack(images, f"{where} {self.depth_key}")
        # LeRobot's rule where the unit is not stated: float frames are metres, integer ones millimetres
        unit = info.get("depth_unit") or ("m" if raw.dtype.kind == "f" else "mm")
        return mm_to_depth(raw) if unit == "mm" else raw.astype(np.float32)

    def _images(self, key: str, part: pa.Table, where: str) -> list[np.ndarray]:
        """Decode an image column: `{bytes, path}` structs, a null `bytes` meaning a file at `path`."""
        if key not in part.column_names:
            raise DatasetError(f"{where}: no column {key!r} in the data file")
        col = part.column(key).combine_chunks()
        if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
            raise DatasetError(f"{where}: column {key!r} is {col.type}, not a {{bytes, path}} image struct")
        blobs = col.field("bytes").to_pylist()
        has_path = col.type.get_field_index("path") >= 0
        paths = col.field("path").to_pylist() if has_path else [None] * len(blobs)
        out = []
        for k, (blob, rel) in enumerate(zip(blobs, paths, strict=True)):
            label = f"{where} {key} frame {k}"
            out.append(decode_png(blob if blob is not None else self._image_file(rel, label), label))
        return out

    def _image_file(self, rel: str | None, label: str) -> bytes:
        if not rel:
            raise DatasetError(f"{label}: image has neither bytes nor a path")
        path = self.root / rel
        if not path.is_file():
            raise DatasetError(f"{path}: image file missing ({label})")
        return path.read_bytes()


def _is_wrist_camera(key: str) -> bool:
    name = key.rsplit(".", 1)[-1].lower()
    return "wrist" in name or "eye_in_hand" in name


def decode_depth_codes(path: Path, start_s: float, num_frames: int) -> np.ndarray:
    """-> (T, H, W) uint16 12-bit codes of a LeRobot depth video from `start_s`, `num_frames` of them."""
    if not path.is_file():
        raise DatasetError(f"{path}: video file missing")
    import imageio_ffmpeg  # only for video datasets (see unilact.data.media)

    params = ["-ss", f"{start_s:.6f}"] if start_s > 0 else []
    frames = []
    try:
        reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="gray12le", bits_per_pixel=16, input_params=params)
        w, h = next(reader)["size"]
        for raw in reader:
            frames.append(np.frombuffer(raw, "<u2").reshape(h, w))
            if len(frames) == num_frames:
                break
        reader.close()
    except (RuntimeError, OSError, StopIteration, KeyError, ValueError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DatasetError(
            f"{path}: cannot decode depth video (LeRobot's 12-bit log-quantised HEVC; this ffmpeg says: {reason}); "
            f"open the dataset with depth_key={NO_DEPTH!r} to read it without depth"
        ) from None
    if not frames:
        raise DatasetError(f"{path}: depth video has no frames after {start_s:.3f} s")
    codes = np.stack(frames)
    if codes.max() > DEPTH_QMAX:
        raise DatasetError(f"{path}: depth video values exceed 12 bits ({codes.max()}); not a LeRobot depth video")
    return codes


def dequantize_depth(codes: np.ndarray, info: dict) -> np.ndarray:
    """12-bit codes -> metres, inverting LeRobot's (log) quantiser with the feature's `video.*` settings."""
    p = {**DEPTH_VIDEO_DEFAULTS, **info}
    lo, hi, shift = float(p["video.depth_min"]), float(p["video.depth_max"]), float(p["video.shift"])
    x = codes.astype(np.float64) / DEPTH_QMAX
    if p["video.use_log"]:
        a, b = np.log(lo + shift), np.log(hi + shift)
        depth = np.exp(a + x * (b - a)) - shift
    else:
        depth = lo + x * (hi - lo)
    # The quantiser clips invalid (0) depth to code 0; keep it 0 = invalid rather than depth_min.
    return np.where(codes == 0, 0.0, np.clip(depth, lo, hi)).astype(np.float32)


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """Grey or RGBA images as (H, W, 3) uint8."""
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.dtype != np.uint8:
        image = (image >> 8).astype(np.uint8) if image.dtype == np.uint16 else image.astype(np.uint8)
    return image[..., :3]


def _stack(frames: list[np.ndarray], where: str) -> np.ndarray:
    shapes = sorted({f.shape for f in frames})
    if len(shapes) > 1:
        raise DatasetError(f"{where}: frames differ in size ({', '.join(map(str, shapes))})")
    return np.stack(frames)


def _vector(table: pa.Table, name: str, where: str) -> np.ndarray:
    """A per-frame vector column (list, fixed-size list or scalar) as (T, D) float32."""
    col = table.column(name).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)):
        return col.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), 1)
    if col.null_count:
        raise DatasetError(f"{where}: column {name!r} has {col.null_count} null rows")
    lengths = set(pc.list_value_length(col).to_pylist())
    if len(lengths) > 1:
        raise DatasetError(f"{where}: column {name!r} has rows of different lengths")
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), -1)
