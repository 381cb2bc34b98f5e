"""What LeRobot's own reader returns for a dataset `unilact collect` wrote (run by check_lerobot_interop.sh).

    .venv/bin/python          scripts/lerobot_interop_check.py reference DATASET REF.npz   # unilact's decode
    .interop-venv/bin/python  scripts/lerobot_interop_check.py check DATASET REF.npz       # LeRobot's, compared
    .interop-venv/bin/python  scripts/lerobot_interop_check.py doctor DATASET DOCTOR.json  # lerobot-doctor --json

`reference` runs beside unilact and stores what our reader decodes (RGB uint8, depth in mm,
each frame's instruction). `check` runs in the reader's venv (lerobot-dataset 0.4.4, module
`ledataset`; no unilact there), reads every frame through `LeRobotDataset.__getitem__` and asserts
that RGB and depth decode to the reference, that `task` is the instruction string, that
meta/stats.json holds every feature and depth in the unit info.json declares, and, as a control,
that the same reader returns an integer `task` for the plain-column tasks.parquet we used to write.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def reference(root: Path, out: Path) -> None:
    from unilact.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(root)
    rgb, depth_mm, instructions = [], [], []
    for ep in ds:
        rgb.append(ep.rgb)
        depth_mm.append(np.round(ep.depth * 1000.0).astype(np.uint16))
        instructions += [ep.instruction] * len(ep)
    np.savez(
        out,
        rgb=np.concatenate(rgb),
        depth_mm=np.concatenate(depth_mm),
        instructions=np.array(instructions),
        rgb_key=ds.rgb_key,
        depth_key=ds.depth_key,
    )
    print(f"reference: unilact read {len(ds)} episodes, {ds.num_frames} frames of {root}")


def open_lerobot(root: Path):
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("unilact/interop-check", root=root)


def check(root: Path, ref_path: Path) -> None:
    import importlib.metadata as md

    ref = np.load(ref_path)
    rgb_key, depth_key = str(ref["rgb_key"]), str(ref["depth_key"])
    info = json.loads((root / "meta/info.json").read_text())
    unit = info["features"][depth_key]["info"]["depth_unit"]
    t0 = time.perf_counter()
    ds = open_lerobot(root)
    print(
        f"check: lerobot-dataset {md.version('lerobot-dataset')}, torch {md.version('torch')}, "
        f"torchcodec {md.version('torchcodec')}; video backend {ds.video_backend}"
    )
    assert len(ds) == len(ref["rgb"]) == info["total_frames"], (len(ds), len(ref["rgb"]), info["total_frames"])

    rgb_err, depth_err, depth_values, tasks = 0, 0, [], set()
    dtypes = {}
    for i in range(len(ds)):
        item = ds[i]
        rgb = item[rgb_key]  # (3, H, W) float in [0, 1]
        depth = item[depth_key]  # (1, H, W), integers as stored
        dtypes = {"rgb": (str(rgb.dtype), tuple(rgb.shape)), "depth": (str(depth.dtype), tuple(depth.shape))}
        got_rgb = (rgb.permute(1, 2, 0).numpy() * 255.0).round().astype(np.int16)
        rgb_err = max(rgb_err, int(np.abs(got_rgb - ref["rgb"][i].astype(np.int16)).max()))
        got_depth = depth[0].numpy().astype(np.int64)
        depth_err = max(depth_err, int(np.abs(got_depth - ref["depth_mm"][i].astype(np.int64)).max()))
        depth_values.append(got_depth[got_depth > 0][::7])
        task = item["task"]
        assert isinstance(task, str), f"frame {i}: task is {type(task).__name__} {task!r}, not the instruction string"
        assert task == ref["instructions"][i], f"frame {i}: task {task!r} != instruction {ref['instructions'][i]!r}"
        tasks.add(task)
    wall = time.perf_counter() - t0
    print(
        f"check: {len(ds)} frames through LeRobotDataset.__getitem__ in {wall:.1f} s; "
        f"{rgb_key} {dtypes['rgb']}, {depth_key} {dtypes['depth']}"
    )
    print(f"check: RGB max |LeRobot - unilact| = {rgb_err}/255; depth max |LeRobot - unilact| = {depth_err} mm")
    assert rgb_err <= 1, f"RGB differs by up to {rgb_err}/255"
    assert depth_err == 0, f"depth differs by up to {depth_err} mm"
    print(f"check: task is the instruction string on every frame ({len(tasks)} distinct), e.g. {sorted(tasks)[0]!r}")

    values = np.concatenate(depth_values).astype(np.float64)
    st = {k: float(np.asarray(v).reshape(-1)[0]) for k, v in ds.meta.stats[depth_key].items()}
    print(
        f"check: info.json depth_unit {unit!r}; stats.json {depth_key}: min {st['min']:.0f} max {st['max']:.0f} "
        f"mean {st['mean']:.1f} std {st['std']:.1f}; valid depth LeRobot returned: min {values.min():.0f} "
        f"max {values.max():.0f} mean {values.mean():.1f} std {values.std():.1f}"
    )
    normalised = (values - st["mean"]) / st["std"]
    print(
        f"check: depth normalised with stats.json (LeRobot's MEAN_STD): mean {normalised.mean():+.3f}, "
        f"std {normalised.std():.3f}"
    )
    assert unit == "mm", f"info.json declares depth_unit {unit!r}; this check knows mm"
    assert st["min"] >= values.min() - 1 and st["max"] <= values.max() + 1, "depth stats outside the stored values"
    assert abs(normalised.mean()) < 0.1 and 0.8 < normalised.std() < 1.2, "depth stats are not in the stored unit"
    missing = sorted(set(ds.meta.features) - set(ds.meta.stats))
    assert not missing, f"stats.json lacks {missing}"
    print(
        f"check: stats.json has all {len(ds.meta.features)} features (next.success mean "
        f"{float(ds.meta.stats['next.success']['mean'][0]):.4f})"
    )
    control_old_tasks_layout(root)
    print("check: all assertions passed")


def doctor(root: Path, report_path: Path) -> None:
    """lerobot-doctor's JSON report: nothing may be wrong with the metadata, stats.json or the tasks.

    Its other warnings are about the data itself (Meta-World's zero-padded state dimensions, episodes
    shorter than ACT's chunk, a gripper action held at 1), listed but not failed on."""
    report = json.loads(report_path.read_text())
    flagged = [(c["name"], m) for c in report["checks"] for m in c["messages"] if m["severity"] in ("WARN", "FAIL")]
    ours = [
        (n, m["message"]) for n, m in flagged if any(w in m["message"].lower() for w in ("stats", "task", "info.json"))
    ]
    by_check = {c["name"]: c["severity"] for c in report["checks"]}
    print(
        f"doctor: lerobot-doctor {report['version']} on {root}: " + ", ".join(f"{k} {v}" for k, v in by_check.items())
    )
    print(f"doctor: {len(flagged)} warnings, none about metadata or statistics" if not ours else f"doctor: {ours}")
    assert by_check.get("Metadata & Format Compliance") == "PASS", by_check
    assert not ours, f"lerobot-doctor flags the metadata: {ours}"


def control_old_tasks_layout(root: Path) -> None:
    """The same reader on a copy whose tasks.parquet has our old plain columns: `task` is no string there."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(shutil.copytree(root, Path(tmp) / "old"))
        tasks = pq.read_table(root / "meta/tasks.parquet")
        plain = pa.table({"task_index": tasks.column("task_index"), "task": tasks.column("task")})
        pq.write_table(plain, copy / "meta/tasks.parquet")
        task = open_lerobot(copy)[0]["task"]
    print(
        f"check: control, old plain-column tasks.parquet: the same reader returns task={task!r} ({type(task).__name__})"
    )
    assert not isinstance(task, str), "the control should reproduce the integer task of the old layout"


if __name__ == "__main__":
    mode, dataset, ref_file = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
    {"reference": reference, "check": check, "doctor": doctor}[mode](dataset, ref_file)
