"""Stage-1 pair samples/s: from the frame cache vs straight from the source files, in one run.

"From source" is what a loader without a cache does per sample (LeRobot's own dataset works this
way): for o_t and o_{t+H}, seek and decode the RGB frame from the episode's mp4 (or load the
CALVIN frame's npz), decode the depth PNG (already in memory: the parquet is read once), resize to
the training resolution and normalise depth. "Cache" is `PairWindows` over `unilact cache`,
random-shift augmentation included. One process, one thread, no DataLoader workers.

    .venv/bin/python benchmarks/bench_data.py [--dataset DIR] [--samples 400] [--resolution 128]

Without --dataset it collects a small MT10 dataset (2 episodes per task) into a temp dir. A
CALVIN-layout fixture (200 px frames, real keys) is always built and measured too.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from unilact.config import CollectConfig, DataConfig
from unilact.data import depth as depth_norm
from unilact.data.cache import build_cache, resize_nearest, resize_rgb
from unilact.data.media import decode_png, decode_video, mm_to_depth
from unilact.data.sources import open_dataset
from unilact.data.windows import PairWindows

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def pairs_to_sample(ds, h: int, n: int, seed: int = 0) -> list[tuple[int, int]]:
    """n random (episode, t) with t + h inside the episode."""
    rng = np.random.default_rng(seed)
    eligible = [i for i, e in enumerate(ds.episodes) if e["length"] > h]
    out = []
    for _ in range(n):
        i = int(rng.choice(eligible))
        out.append((i, int(rng.integers(ds.episodes[i]["length"] - h))))
    return out


class LeRobotFrames:
    """Per-frame access to a LeRobot v3.0 dataset the way an uncached loader does it."""

    def __init__(self, ds):
        self.ds = ds
        self.tables = {}

    def frame(self, i: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        ds, meta = self.ds, self.ds.episodes[i]
        key = f"videos/{ds.rgb_key}/"
        rel = ds.info["video_path"].format(
            video_key=ds.rgb_key, chunk_index=meta[key + "chunk_index"], file_index=meta[key + "file_index"]
        )
        rgb = decode_video(ds.root / rel, meta[key + "from_timestamp"] + t / ds.fps, 1)[0]
        table = self.tables.get(i)
        if table is None:  # generous to the baseline: the episode's depth PNG bytes stay in memory
            table = self.tables[i] = ds._data_table(meta).column(ds.depth_key).combine_chunks().field("bytes")
        row = meta["dataset_from_index"] - self._file_start(meta) + t
        depth = mm_to_depth(decode_png(table[row].as_py(), "bench"))
        return rgb, depth

    def _file_start(self, meta: dict) -> int:
        return min(e["dataset_from_index"] for e in self.ds.episodes if e["data/file_index"] == meta["data/file_index"])


class CalvinFrames:
    """Per-frame access to a CALVIN split: one npz per frame."""

    def __init__(self, ds):
        self.ds = ds

    def frame(self, i: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        path = self.ds.frame_path(self.ds.episodes[i]["frame_ids"][t])
        with np.load(path) as npz:
            return npz[self.ds.rgb_key], npz[self.ds.depth_key].astype(np.float32)


def bench_source(frames, pairs, h: int, cfg: DataConfig) -> float:
    t0 = time.perf_counter()
    for i, t in pairs:
        rgb, depth = zip(frames.frame(i, t), frames.frame(i, t + h), strict=True)
        rgb = resize_rgb(np.stack(rgb), cfg.resolution)
        codes = resize_nearest(
            depth_norm.encode(np.stack(depth), "clip", cfg.depth_near, cfg.depth_far), cfg.resolution
        )
        torch.from_numpy(rgb.transpose(0, 3, 1, 2).copy()), torch.from_numpy(depth_norm.decode(codes))
    return len(pairs) / (time.perf_counter() - t0)


def bench_cache(cache, h: int, n: int, shift: int) -> float:
    windows = PairWindows(cache, offset=h, shift=shift)
    order = np.random.default_rng(0).integers(len(windows), size=n)
    windows[int(order[0])]  # touch the memory map once
    t0 = time.perf_counter()
    for i in order:
        windows[int(i)]
    return n / (time.perf_counter() - t0)


def run(name: str, dataset: Path, frames_cls, cfg: DataConfig, h: int, samples: int, work: Path) -> None:
    ds = open_dataset(dataset)
    t0 = time.perf_counter()
    cache = build_cache(dataset, work / f"{name}.cache", cfg, progress=False)
    build_s = time.perf_counter() - t0
    src = bench_source(frames_cls(ds), pairs_to_sample(ds, h, max(40, samples // 10)), h, cfg)
    cached = bench_cache(cache, h, samples * 10, cfg.augment_shift)
    print(f"{name}: {len(ds)} episodes, {ds.num_frames} frames, {ds.format}; cache built in {build_s:.1f} s")
    print(f"  from source files  {src:9.1f} pairs/s   1.0x")
    print(
        f"  from cache         {cached:9.1f} pairs/s   {cached / src:.1f}x   ({cfg.resolution} px, shift {cfg.augment_shift})"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, help="a dataset `unilact collect` wrote (default: collect a small one)")
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--offset", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = DataConfig(resolution=args.resolution)
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        dataset = args.dataset
        if dataset is None:
            from unilact.sim.collect import collect

            dataset = work / "mt10"
            collect(CollectConfig(episodes_per_task=2, workers=2), dataset, progress=False)
        run("collected (LeRobot v3.0)", dataset, LeRobotFrames, cfg, args.offset, args.samples, work)

        from fixtures.calvin_layout import write_calvin_split

        calvin = write_calvin_split(work / "calvin" / "training", size=200)
        run("CALVIN-layout fixture", calvin, CalvinFrames, cfg, args.offset, args.samples, work)


if __name__ == "__main__":
    main()
