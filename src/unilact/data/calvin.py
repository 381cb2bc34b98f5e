"""CALVIN split folders (`training/`, `validation/`) read as `Episode`s; layout in docs/reference/calvin.md.

A split holds one `episode_%07d.npz` per frame, global non-contiguous frame ids, the play episodes in
`ep_start_end_ids.npy` and language windows in `lang_annotations/auto_lang_ann.npy` (all bounds inclusive).
Every language window becomes a `demo` episode; windows may overlap and each is its own episode. The play
frames no window covers become `video` episodes (maximal runs of consecutive ids, at least 2 frames): the
unlabelled bulk of CALVIN, action-free video for stages 1-2.

Only problems that make the whole folder unreadable raise in `__init__`; the others are collected for
`check()`, so `unilact validate` lists them all at once.
"""

from __future__ import annotations

import logging
import os
import re
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from unilact.data.episode import Episode, EpisodeSource
from unilact.errors import DatasetError

log = logging.getLogger(__name__)

FPS = 30.0  # calvin_env's control rate
ACTION_DIM = 7
EP_IDS_FILE = "ep_start_end_ids.npy"
LANG_FILE = "lang_annotations/auto_lang_ann.npy"
MIN_VIDEO_FRAMES = 2  # a single frame carries no motion for the latent-action model
_FRAME_NAME = re.compile(r"(.*?)(\d+)\.npz")
# What np.load / NpzFile.__getitem__ raise on truncated, corrupt or non-npz files.
_NPZ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, KeyError)


def load_pickled_dict(path: Path, what: str) -> dict:
    """CALVIN's annotation files: a dict pickled inside a .npy. Unpickling runs code: open only
    datasets you trust."""
    try:
        table = np.load(path, allow_pickle=True).item()
    except Exception as e:  # unpickling can raise almost anything
        raise DatasetError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(table, dict):
        raise DatasetError(f"{path}: expected {what}, got {type(table).__name__}")
    return table


class CalvinDataset(EpisodeSource):
    """Read access to one CALVIN split folder: the index eagerly, frames per episode.

    The `*_key` arguments choose the npz keys (e.g. rgb_key="rgb_gripper", depth_key="depth_gripper",
    action_key="actions"); depth_key / action_key / state_key may be None to leave that modality out.
    """

    def __init__(
        self,
        root: str | Path,
        rgb_key: str = "rgb_static",
        depth_key: str | None = "depth_static",
        action_key: str | None = "rel_actions",
        state_key: str | None = "robot_obs",
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset directory")
        self.format, self.fps = "CALVIN", FPS
        self.keys = {"rgb": rgb_key, "depth": depth_key, "action": action_key, "state": state_key}
        self._problems: list[str] = []
        self.prefix, self.digits, self.frame_ids = _scan_frames(self.root)  # frame_ids: (F,) int64, sorted
        play = self._read_play_episodes()  # (N, 2) int64
        windows = self._read_windows()
        self.episodes = self._demo_episodes(windows, play) + self._video_episodes(play, windows)
        log.debug(
            "%s: %d frame files, %d language windows, %d episodes",
            self.root,
            len(self.frame_ids),
            len(windows),
            len(self.episodes),
        )

    @property
    def rgb_key(self) -> str:
        return self.keys["rgb"]

    @property
    def depth_key(self) -> str | None:
        return self.keys["depth"]

    def frame_path(self, frame_id: int) -> Path:
        """The npz file of one frame id."""
        return self.root / f"{self.prefix}{frame_id:0{self.digits}d}.npz"

    # ------------------------------------------------------------ index

    def _on_disk(self, start: int, end: int) -> np.ndarray:
        """Frame ids in [start, end] that have an npz file, ascending."""
        lo, hi = np.searchsorted(self.frame_ids, [start, end + 1])
        return self.frame_ids[lo:hi]

    def _first_missing(self, ids: np.ndarray, start: int) -> str:
        """File name of the first id from `start` on that `ids` (ascending, with gaps) lacks."""
        differs = ids != start + np.arange(len(ids))
        k = int(np.argmax(differs)) if differs.any() else len(ids)
        return self.frame_path(start + k).name

    def _read_play_episodes(self) -> np.ndarray:
        """-> (N, 2) int64 inclusive [start, end] rows of ep_start_end_ids.npy; a malformed array goes to check()."""
        path = self.root / EP_IDS_FILE
        if not path.is_file():
            raise DatasetError(f"{path}: missing (every CALVIN split folder has one)")
        try:
            ids = np.load(path)
        except _NPZ_ERRORS as e:
            raise DatasetError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
        if not isinstance(ids, np.ndarray):
            ids.close()
            raise DatasetError(f"{path}: an npz archive, expected one .npy array")
        empty = np.zeros((0, 2), np.int64)
        if ids.ndim != 2 or ids.shape[1] != 2:
            self._problems.append(f"{path}: shape {ids.shape}, expected (N, 2) inclusive [start, end] frame ids")
            return empty
        if ids.dtype.kind not in "iu":
            self._problems.append(f"{path}: dtype {ids.dtype}, expected an integer type")
            whole = ids.dtype.kind == "f" and bool(np.all(np.isfinite(ids) & (ids == np.round(ids))))
            if not whole:  # whole-number floats still index frames; anything else does not
                return empty
        return ids.astype(np.int64)

    def _read_windows(self) -> list[tuple[int, int, int, str, str]]:
        """-> (annotation index, start, end, task, instruction) of every usable language window."""
        path = self.root / LANG_FILE
        if not path.exists():
            return []
        lang = load_pickled_dict(path, "a pickled dict")
        fields = {}
        for name in ("language.ann", "language.task", "info.indx"):
            group, key = name.split(".")
            value = lang.get(group)
            if not isinstance(value, dict) or key not in value:
                self._problems.append(f"{path}: field {name} missing")
            else:
                fields[name] = value[key]
        if len(fields) < 3:
            return []
        emb = lang["language"].get("emb")
        if emb is not None:
            fields["language.emb"] = emb
        counts = {name: len(v) if hasattr(v, "__len__") else 0 for name, v in fields.items()}
        if len(set(counts.values())) > 1:
            listed = ", ".join(f"{name} {n}" for name, n in counts.items())
            self._problems.append(f"{path}: fields differ in length ({listed} entries); they must match")
        windows = []
        for k in range(min(counts.values())):
            pair = fields["info.indx"][k]
            try:
                start, end = (int(v) for v in pair)
            except (TypeError, ValueError):
                self._problems.append(f"{path}: info.indx[{k}] = {pair!r} is not a (start, end) pair of frame ids")
                continue
            if end < start:
                self._problems.append(f"{path}: info.indx[{k}] = ({start}, {end}): end < start")
                continue
            windows.append((k, start, end, str(fields["language.task"][k]), str(fields["language.ann"][k])))
        return windows

    def _demo_episodes(self, windows: list[tuple], play: np.ndarray) -> list[dict]:
        """One `demo` episode per language window, from the window's frames that exist on disk."""
        where = self.root / LANG_FILE
        merged = _merge_intervals(play)
        out = []
        for k, start, end, task, ann in windows:
            span = f"{where}: info.indx[{k}] = ({start}, {end})"
            n = end - start + 1
            # Interval arithmetic, not np.arange: a corrupt window may span billions of ids.
            inside = np.clip(np.minimum(end, merged[:, 1]) - np.maximum(start, merged[:, 0]) + 1, 0, None).sum()
            if len(merged) and inside < n:  # without usable play episodes check() already says so
                self._problems.append(f"{span}: {n - inside} of {n} frame ids lie outside every play episode")
            ids = self._on_disk(start, end)
            if len(ids) < n:
                missing = f"{n - len(ids)} of {n} frames have no npz file (first: {self._first_missing(ids, start)})"
                self._problems.append(f"{span}: {missing}")
            if len(ids):
                out.append(_entry("demo", ids, task, ann, ann_index=k))
        return out

    def _video_episodes(self, play: np.ndarray, windows: list[tuple]) -> list[dict]:
        """The runs of each play episode's frames that no language window covers, as `video` episodes."""
        where = self.root / EP_IDS_FILE
        w_starts = np.sort(np.array([w[1] for w in windows], np.int64))
        w_ends = np.sort(np.array([w[2] for w in windows], np.int64))
        valid = np.flatnonzero(play[:, 1] >= play[:, 0])
        order = valid[np.argsort(play[valid, 0], kind="stable")]
        for a, b in zip(order[:-1], order[1:], strict=True):
            if play[a, 1] >= play[b, 0]:  # overlapping play episodes would yield the same video frames twice
                self._problems.append(f"{where}: rows {a} {play[a].tolist()} and {b} {play[b].tolist()} overlap")
        out = []
        for row, (start, end) in enumerate(play.tolist()):
            span = f"{where}: row {row} = [{start}, {end}]"
            n = end - start + 1
            if n < 1:
                self._problems.append(f"{span}: end < start (empty episode)")
                continue
            ids = self._on_disk(start, end)
            if not len(ids):
                self._problems.append(f"{span}: none of its {n} frames has an npz file (empty episode)")
                continue
            if len(ids) < n:
                first = self._first_missing(ids, start)
                self._problems.append(f"{span}: frame-id gaps, {n - len(ids)} of {n} frames missing (first: {first})")
            free = ids[~_covered(ids, w_starts, w_ends)]
            for run in np.split(free, np.flatnonzero(np.diff(free) != 1) + 1):
                if len(run) >= MIN_VIDEO_FRAMES:
                    out.append(_entry("video", run, "play", "", play_episode=row))
        return out

    @property
    def unique_frames(self) -> int:
        ids = [e["frame_ids"] for e in self.episodes]
        return len(np.unique(np.concatenate(ids))) if ids else 0

    def language_windows(self) -> dict:
        """Language windows read as `demo` episodes: how many, their frames summed, and the distinct frames
        they cover (smaller where windows overlap)."""
        ids = [e["frame_ids"] for e in self.episodes if e["role"] == "demo"]
        covered = len(np.unique(np.concatenate(ids))) if ids else 0
        return {"windows": len(ids), "window_frames": int(sum(len(i) for i in ids)), "covered_frames": covered}

    def check(self) -> list[str]:
        """Problems of the index files (ep_start_end_ids.npy, auto_lang_ann.npy) against the frames on disk."""
        return list(self._problems)

    # ------------------------------------------------------------ frames

    def episode(self, i: int, load_rgb: bool = True) -> Episode:
        meta = self.episodes[i]
        roles = [r for r, key in self.keys.items() if key is not None and (r != "rgb" or load_rgb)]
        frames = [(fid, self._read_frame(int(fid), roles)) for fid in meta["frame_ids"]]
        data = {r: self._stack(frames, r) for r in roles}
        depth = data.get("depth")
        if load_rgb:
            rgb = data["rgb"]
        else:  # Episode requires rgb to match depth's (T, H, W); zeros cost nothing until touched
            rgb = np.zeros((meta["length"],) + (depth.shape[1:] if depth is not None else (1, 1)) + (3,), np.uint8)
        extra = {k: meta[k] for k in ("ann_index", "play_episode") if k in meta}
        return Episode(
            rgb=rgb,
            depth=depth,
            actions=data.get("action"),
            states=data.get("state"),
            success=None,
            instruction=meta["instruction"],
            task=meta["task_name"],
            fps=self.fps,
            role=meta["role"],
            index=i,
            meta={"source": "calvin", "frame_start": meta["frame_start"], "frame_end": meta["frame_end"], **extra},
        )

    def _read_frame(self, frame_id: int, roles: list[str]) -> dict[str, np.ndarray | None]:
        """The arrays of one frame by role, each checked for shape and dtype; depth is None if its key is absent."""
        path = self.frame_path(frame_id)
        out: dict[str, np.ndarray | None] = {}
        with _open_npz(path) as npz:
            for role in roles:
                key = self.keys[role]
                if role == "depth" and key not in npz.files:
                    out[role] = None
                    continue
                out[role] = _checked(_get(npz, key, path), role, f"{path}: key {key!r}")
        rgb, depth = out.get("rgb"), out.get("depth")
        if rgb is not None and depth is not None and depth.shape != rgb.shape[:2]:
            raise DatasetError(
                f"{path}: key {self.keys['depth']!r} is {depth.shape}, key {self.keys['rgb']!r} {rgb.shape[:2]}"
            )
        return out

    def _stack(self, frames: list[tuple[int, dict]], role: str) -> np.ndarray | None:
        """(T, ...) array of one role; every frame must agree with the first in presence and shape."""
        key = self.keys[role]
        first_id, first = frames[0]
        for fid, arrays in frames[1:]:
            a, b = first[role], arrays[role]
            if (a is None) != (b is None):
                has, lacks = (first_id, fid) if b is None else (fid, first_id)
                raise DatasetError(
                    f"{self.frame_path(lacks)}: key {key!r} missing, but {self.frame_path(has).name} has it"
                )
            if a is not None and a.shape != b.shape:
                raise DatasetError(
                    f"{self.frame_path(fid)}: key {key!r} is {b.shape}, but {self.frame_path(first_id).name} "
                    f"of the same episode is {a.shape}"
                )
        if first[role] is None:
            return None
        return np.stack([arrays[role] for _, arrays in frames])

    def modalities(self) -> dict[str, str | None]:
        first = self.episodes[0]["frame_start"] if self.episodes else int(self.frame_ids[0])
        path = self.frame_path(first)
        with _open_npz(path) as npz:
            shape = {r: _get(npz, k, path).shape for r, k in self.keys.items() if k is not None and k in npz.files}
        k = self.keys
        return {
            "rgb": f"{k['rgb']} (npz, {shape['rgb'][0]}x{shape['rgb'][1]})" if "rgb" in shape else None,
            "depth": f"{k['depth']} (m)" if "depth" in shape else None,
            "state": f"{k['state']} {list(shape['state'])}" if "state" in shape else None,
            "action": f"{k['action']} {list(shape['action'])}" if "action" in shape else None,
        }


# ---------------------------------------------------------------- helpers


def _scan_frames(root: Path) -> tuple[str, int, np.ndarray]:
    """-> (file-name prefix, digit count, sorted frame ids) of the per-frame npz files in `root`."""
    with os.scandir(root) as entries:
        names = [e.name for e in entries if e.name.endswith(".npz")]
    first = min((n for n in names if _FRAME_NAME.fullmatch(n)), default=None)
    if first is None:
        raise DatasetError(f"{root}: no per-frame episode_*.npz files (not a CALVIN split folder?)")
    prefix, digits = _FRAME_NAME.fullmatch(first).groups()
    ids = []
    for name in names:
        d = name[len(prefix) : -4]
        # %07d pads to at least 7 digits: longer names are ids >= 10**7, shorter ones are not ours.
        if name.startswith(prefix) and d.isdigit() and len(d) >= len(digits) and (len(d) == len(digits) or d[0] != "0"):
            ids.append(int(d))
    return prefix, len(digits), np.unique(np.array(ids, np.int64))


def _merge_intervals(rows: np.ndarray) -> np.ndarray:
    """(N, 2) inclusive intervals -> their disjoint union, sorted; rows with end < start dropped."""
    rows = rows[rows[:, 1] >= rows[:, 0]]
    merged: list[list[int]] = []
    for start, end in sorted(rows.tolist()):
        if merged and start <= merged[-1][1] + 1:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return np.array(merged, np.int64).reshape(-1, 2)


def _covered(ids: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(F,) bool: ids inside any inclusive interval; `starts` and `ends` sorted independently."""
    # Intervals begun at or before x, minus those already ended before x (valid since start <= end).
    return np.searchsorted(starts, ids, side="right") - np.searchsorted(ends, ids, side="left") > 0


def _entry(role: str, ids: np.ndarray, task: str, instruction: str, **extra) -> dict:
    return {
        "length": len(ids),
        "role": role,
        "task_name": task,
        "instruction": instruction,
        "frame_start": int(ids[0]),
        "frame_end": int(ids[-1]),
        "frame_ids": ids,  # (T,) int64; a view into CalvinDataset.frame_ids, not a copy
        **extra,
    }


@contextmanager
def _open_npz(path: Path) -> Iterator[np.lib.npyio.NpzFile]:
    """The frame archive at `path`, opened lazily (members decompress on access); DatasetError if unreadable."""
    try:
        f = open(path, "rb")  # our own handle: np.load(path) leaks it when the zip directory is unreadable
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except OSError as e:
        raise DatasetError(f"{path}: unreadable ({e})") from None
    with f:
        try:
            npz = np.load(f)
        except _NPZ_ERRORS as e:
            raise DatasetError(f"{path}: unreadable npz ({type(e).__name__}: {e})") from None
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise DatasetError(f"{path}: a single .npy array, expected an npz archive of one frame")
        with npz:
            yield npz


def _get(npz: np.lib.npyio.NpzFile, key: str, path: Path) -> np.ndarray:
    if key not in npz.files:
        raise DatasetError(f"{path}: key {key!r} missing (has {', '.join(npz.files)})")
    try:
        return npz[key]  # decompresses this member only
    except _NPZ_ERRORS as e:
        raise DatasetError(f"{path}: key {key!r} unreadable ({type(e).__name__}: {e})") from None


def _checked(arr: np.ndarray, role: str, where: str) -> np.ndarray:
    """One frame's array, shape and dtype checked for its role; float arrays come back float32."""
    if role == "rgb":
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise DatasetError(f"{where}: expected (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        return arr
    want = {"depth": "(H, W)", "action": f"({ACTION_DIM},)", "state": "(D,)"}[role]
    ok = {"depth": arr.ndim == 2, "action": arr.shape == (ACTION_DIM,), "state": arr.ndim == 1}[role]
    if not ok or arr.dtype.kind != "f":
        raise DatasetError(f"{where}: expected {want} float32 or float64, got {arr.shape} {arr.dtype}")
    return arr.astype(np.float32, copy=False)
