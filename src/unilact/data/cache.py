"""`unilact cache`: decode a dataset once into memory-mapped arrays at the training resolution.

Layout of a cache directory (all `.npy`, opened with `mmap_mode="r"`):

    manifest.json      written last: source path + fingerprint, format, settings, counts
    episodes.json      per episode: start (global frame), length, role, task_name, instruction
    rgb.npy            (N, S, S, 3) uint8
    depth.npy          (N, S, S) uint16: 0 = invalid, 1..65535 = normalised depth in [0, 1]
    actions.npy        (N, A) float32 (zeros where an episode has none; see episodes.json)
    states.npy         (N, D) float32, when the source has states
    labels/<set>/z_*.npy (N, tokens) int16 per-frame latent labels of one LAM (z_rgb, z_depth, z_unified)
                       + set.json, written last: which LAM, its fingerprint, the codes
                       written by `unilact label`; -1 where no label exists (t + H past the end)

A cache is reused when its manifest matches the source fingerprint and the settings, and rebuilt
otherwise. It is built in a temporary sibling directory and renamed into place, so a reader never
sees a half-written cache. The fingerprint hashes metadata files by content and frame files by
path, size and modification time (reading every frame of a large dataset would defeat the cache).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from unilact.atomic import atomic_path, remove_stale_temporaries, write_json_atomic
from unilact.config import DataConfig
from unilact.data import depth as depth_norm
from unilact.data.episode import EpisodeSource
from unilact.data.sources import open_dataset
from unilact.errors import DatasetError

log = logging.getLogger(__name__)

CACHE_VERSION = 1
_METADATA_SUFFIXES = {".json", ".jsonl", ".yaml", ".yml", ".npy", ".parquet", ".txt"}
_METADATA_MAX_BYTES = 4 << 20
_SKIP_DIRS = {".staging", "__pycache__"}


def default_cache_dir(dataset: str | Path) -> Path:
    """`data/mt10` -> `data/mt10.cache` (beside the dataset, never inside it)."""
    root = Path(dataset).resolve()
    return root.with_name(root.name + ".cache")


def source_fingerprint(root: Path, mtimes: bool = True) -> str:
    """Hash of the dataset's files: metadata by content, bulk frame files by path, size and mtime
    (`mtimes=False`: path and size only, `content_fingerprint`)."""
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and not (_SKIP_DIRS & set(p.parts))):
        st = path.stat()
        rel = path.relative_to(root).as_posix()
        h.update(f"{rel}\0{st.st_size}\0".encode())
        if path.suffix in _METADATA_SUFFIXES and st.st_size <= _METADATA_MAX_BYTES:
            h.update(path.read_bytes())
        elif mtimes:
            h.update(str(st.st_mtime_ns).encode())
    return h.hexdigest()[:20]


def content_fingerprint(dataset: str | Path) -> str:
    """Which dataset this is, wherever it lies: `source_fingerprint` without modification times, so a
    copy or a move of the same files (episodes, actions, metadata by content) is the same dataset.
    A dataset's identity for the held-out checks between runs (`stage2.same_dataset`)."""
    return source_fingerprint(Path(dataset).resolve(), mtimes=False)


def _settings(cfg: DataConfig, src: EpisodeSource) -> dict:
    mode = depth_norm.resolve_mode(cfg.depth_norm, src.depth_is_metric)
    return {
        "version": CACHE_VERSION,
        "resolution": cfg.resolution,
        "rgb_key": src.rgb_key,
        "depth_key": src.depth_key,
        "depth_norm": mode,
        "depth_near": cfg.depth_near,
        "depth_far": cfg.depth_far,
    }


def build_cache(dataset: str | Path, out: str | Path | None, cfg: DataConfig, progress: bool = True) -> FrameCache:
    """Open `dataset`, reuse the cache at `out` when fresh, else (re)build it atomically."""
    src = open_dataset(
        dataset,
        **({"rgb_key": cfg.rgb_key} if cfg.rgb_key else {}),
        **({"depth_key": cfg.depth_key} if cfg.depth_key else {}),
    )
    out = Path(out) if out is not None else default_cache_dir(dataset)
    recover_cache(out)
    settings = _settings(cfg, src)
    fingerprint = source_fingerprint(src.root)
    manifest = out / "manifest.json"
    if manifest.is_file():
        old = json.loads(manifest.read_text())
        if old.get("source_fingerprint") == fingerprint and old.get("settings") == settings:
            log.info("cache %s is fresh; reusing it", out)
            return FrameCache(out)
        if old.get("source_fingerprint") == fingerprint:
            _refuse_to_drop_labels(out, old.get("settings", {}), settings)
        log.info("cache %s is stale (source or settings changed); rebuilding", out)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write(src, tmp, settings, fingerprint, progress)
        _swap_into_place(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return FrameCache(out)


def _refuse_to_drop_labels(out: Path, old: dict, new: dict) -> None:
    """Rebuilding a cache for other settings of an unchanged dataset would delete the LAM labels it
    holds (still valid for those LAMs), e.g. when a no-latent run asks for another resolution."""
    sets = sorted(p.parent.name for p in (out / "labels").glob("*/set.json"))
    changed = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v and k != "version"}
    if sets and changed:
        diff = ", ".join(f"data.{k}={now!r} (the cache's: {was!r})" for k, (was, now) in changed.items())
        raise DatasetError(
            f"{out}: holds the latent labels of {', '.join(sets)}, made at other data settings; "
            f"rebuilding it for {diff} would delete them. Use the cache's settings, or a copy of "
            "the dataset for these"
        )


def _write(src: EpisodeSource, tmp: Path, settings: dict, fingerprint: str, progress: bool) -> None:
    tmp.mkdir(parents=True)
    n, s = src.num_frames, settings["resolution"]
    first = src.episode(0)
    has_depth = first.depth is not None
    action_dim = first.actions.shape[1] if first.actions is not None else 0
    state_dim = first.states.shape[1] if first.states is not None else 0
    rgb = np.lib.format.open_memmap(tmp / "rgb.npy", mode="w+", dtype=np.uint8, shape=(n, s, s, 3))
    depth = (
        np.lib.format.open_memmap(tmp / "depth.npy", mode="w+", dtype=np.uint16, shape=(n, s, s)) if has_depth else None
    )
    actions = np.lib.format.open_memmap(tmp / "actions.npy", mode="w+", dtype=np.float32, shape=(n, max(action_dim, 1)))
    states = (
        np.lib.format.open_memmap(tmp / "states.npy", mode="w+", dtype=np.float32, shape=(n, state_dim))
        if state_dim
        else None
    )
    episodes, start, t0 = [], 0, time.perf_counter()
    bar = tqdm(total=n, desc="cache", unit="frame", disable=not progress, dynamic_ncols=True)
    for i in range(len(src)):
        ep = first if i == 0 else src.episode(i)
        t = len(ep)
        if start + t > n:
            raise DatasetError(f"{src.root}: episode {i} has more frames than the metadata declares ({n} in all)")
        rgb[start : start + t] = resize_rgb(ep.rgb, s)
        if depth is not None:
            if ep.depth is None:
                raise DatasetError(f"{src.root}: episode {i} has no depth while episode 0 has")
            codes = depth_norm.encode(ep.depth, settings["depth_norm"], settings["depth_near"], settings["depth_far"])
            depth[start : start + t] = resize_nearest(codes, s)
        if ep.actions is not None:
            if ep.actions.shape[1] != action_dim:
                raise DatasetError(
                    f"{src.root}: episode {i} has {ep.actions.shape[1]}-dim actions, episode 0 {action_dim}"
                )
            actions[start : start + t] = ep.actions
        else:
            actions[start : start + t] = 0
        if states is not None and ep.states is not None:
            states[start : start + t] = ep.states
        episodes.append(
            {
                "start": start,
                "length": t,
                "role": ep.role,
                "task_name": ep.task,
                "instruction": ep.instruction,
                "has_actions": ep.actions is not None,
            }
        )
        start += t
        bar.update(t)
    bar.close()
    if start != n:
        raise DatasetError(f"{src.root}: episodes hold {start} frames, the metadata declares {n}")
    for arr in (rgb, depth, actions, states):
        if arr is not None:
            arr.flush()
    write_json_atomic(tmp / "episodes.json", episodes)
    write_json_atomic(
        tmp / "manifest.json",
        {
            "source": str(src.root),
            "source_format": src.format,
            "source_fingerprint": fingerprint,
            "settings": settings,
            "fps": src.fps,
            "frames": n,
            "source_unique_frames": src.unique_frames,  # < frames where episodes share frames (CALVIN windows)
            "episodes": len(episodes),
            "has_depth": has_depth,
            "action_dim": action_dim,
            "state_dim": state_dim,
            "build_seconds": round(time.perf_counter() - t0, 2),
        },
    )


def recover_cache(out: Path) -> None:
    """What a killed build or labelling left of the cache `out`: its swap cut off between the two
    renames (`_swap_into_place`: no cache, the previous one as `<out>.old-<pid>`) is undone, and the
    `<out>.tmp-<pid>/` build folders and the partial files inside the cache (labels) are deleted."""
    remove_stale_temporaries(out.parent, recursive=False, prefix=f"{out.name}.")
    remove_stale_temporaries(out)


def _swap_into_place(tmp: Path, out: Path) -> None:
    """`tmp` renamed to `out`, the cache there before moved aside and deleted; a kill between the two
    renames leaves it as `<out>.old-<pid>`, which `recover_cache` puts back."""
    old = out.with_name(f"{out.name}.old-{os.getpid()}")
    if out.exists():
        if not (out / "manifest.json").is_file():
            raise DatasetError(f"{out}: exists and is not a unilact cache; nothing was overwritten")
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def resize_rgb(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3), antialiased bilinear (PIL)."""
    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])


def resize_nearest(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W) -> (T, size, size) by nearest neighbour (depth: never blend across an edge)."""
    h, w = frames.shape[1:3]
    if (h, w) == (size, size):
        return frames
    rows = ((np.arange(size) + 0.5) * h / size).astype(int)
    cols = ((np.arange(size) + 0.5) * w / size).astype(int)
    return frames[:, rows][:, :, cols]


class FrameCache:
    """A built cache: memory-mapped frames plus the episode table and latent labels."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        manifest = self.path / "manifest.json"
        if not manifest.is_file():
            raise DatasetError(f"{self.path}: not a cache (manifest.json missing); build it with `unilact cache`")
        self.manifest = json.loads(manifest.read_text())
        self.settings = self.manifest["settings"]
        self.fps = float(self.manifest["fps"])
        self.episodes = json.loads((self.path / "episodes.json").read_text())
        self.rgb = np.load(self.path / "rgb.npy", mmap_mode="r")  # (N, S, S, 3) uint8
        self.depth = np.load(self.path / "depth.npy", mmap_mode="r") if self.manifest["has_depth"] else None
        self.actions = np.load(self.path / "actions.npy", mmap_mode="r")  # (N, A) float32
        states = self.path / "states.npy"
        self.states = np.load(states, mmap_mode="r") if states.is_file() else None

    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def resolution(self) -> int:
        return int(self.settings["resolution"])

    def episode_of_frame(self) -> np.ndarray:
        """(N,) episode index of every frame."""
        out = np.empty(len(self), np.int64)
        for i, e in enumerate(self.episodes):
            out[e["start"] : e["start"] + e["length"]] = i
        return out

    # ---- latent labels (filled by stage 1's `unilact label`)

    def write_labels(self, name: str, labels: np.ndarray, meta: dict) -> None:
        """Store (N, tokens) integer labels atomically under labels/<name>.npy (-1 = no label)."""
        if labels.shape[0] != len(self):
            raise DatasetError(
                f"{self.path}: labels {name!r} have {labels.shape[0]} rows, cache has {len(self)} frames"
            )
        with atomic_path(self.path / "labels" / f"{name}.npy") as tmp:
            with open(tmp, "wb") as f:
                np.save(f, labels.astype(np.int16))
        write_json_atomic(
            self.path / "labels" / f"{name}.json", {**meta, "fingerprint": self.manifest["source_fingerprint"]}
        )

    def labels(self, name: str) -> np.ndarray | None:
        path = self.path / "labels" / f"{name}.npy"
        return np.load(path, mmap_mode="r") if path.is_file() else None

    def label_names(self) -> list[str]:
        """Stored label arrays, e.g. `lam-unilarn/z_unified` (a label set per LAM, see `label_set`)."""
        root = self.path / "labels"
        return sorted(p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.npy"))

    def label_set(self, name: str) -> dict | None:
        """The info of a complete label set (written last by `unilact label`), else None."""
        path = self.path / "labels" / name / "set.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def describe(self) -> str:
        m = self.manifest
        roles = {r: sum(e["role"] == r for e in self.episodes) for r in ("demo", "video")}
        unique = m.get("source_unique_frames", m["frames"])
        shared = f" ({unique} distinct: episodes share frames)" if unique != m["frames"] else ""
        return (
            f"{self.path}: {m['frames']} frames{shared}, {m['episodes']} episodes ({roles['demo']} demo, {roles['video']} video) "
            f"of {m['source']} ({m['source_format']}) at {self.resolution} px; depth "
            f"{self.settings['depth_norm'] if m['has_depth'] else 'none'}; actions {m['action_dim']}-dim; "
            f"labels: {', '.join(self.label_names()) or 'none'}"
        )
