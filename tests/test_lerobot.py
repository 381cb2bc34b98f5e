"""Write -> read round trips of the LeRobot v3.0 writer, on synthetic episodes."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from unilact.data.episode import Episode
from unilact.data.lerobot import PARTIAL_MARKER, LeRobotDataset
from unilact.data.lerobot_writer import Features, LeRobotWriter
from unilact.errors import DatasetError


def make_episode(rng, t=30, size=32, index=0, role="demo", action_dim=4):
    # Smooth images (a moving gradient + a small coloured square), like rendered frames.
    yy, xx = np.mgrid[0:size, 0:size]
    rgb = np.zeros((t, size, size, 3), np.uint8)
    for k in range(t):
        rgb[k, ..., 0] = (xx * 4 + k * 3) % 256
        rgb[k, ..., 1] = (yy * 4) % 256
        rgb[k, ..., 2] = 90
        rgb[k, 5 + k % 10 : 8 + k % 10, 10:13] = (0, 255, 0)
    depth = rng.uniform(0.5, 3.0, (t, size, size)).astype(np.float32)
    depth[:, 0, 0] = 80.0  # background beyond the working range
    depth[:, 0, 1] = np.nan
    return Episode(
        rgb=rgb,
        depth=depth,
        actions=rng.uniform(-1, 1, (t, action_dim)).astype(np.float32),
        states=rng.normal(size=(t, 39)).astype(np.float32),
        success=np.arange(t) >= t - 3,
        instruction=f"do thing {index % 2}",
        task=f"task-{index % 2}",
        fps=80,
        role=role,
        index=index,
    )


def write_dataset(root, episodes, rgb_format="video", slots=None):
    features = Features("cam", 32, 32, 39, episodes[0].actions.shape[1], 80, rgb_format)
    writer = LeRobotWriter(root, features, crf=0, depth_max_m=10.0)
    root.mkdir(parents=True, exist_ok=True)
    (root / PARTIAL_MARKER).write_text("{}")
    for slot, ep in zip(slots or range(len(episodes)), episodes, strict=True):
        writer.write_episode(slot, ep, {"layout_seed": 100 + slot})
    writer.finalize("test", {"note": "synthetic"})
    return root


@pytest.mark.parametrize("rgb_format", ["video", "image"])
def test_round_trip(tmp_path, rgb_format):
    rng = np.random.default_rng(0)
    eps = [make_episode(rng, t=20 + 5 * i, index=i, role=("demo", "video")[i % 2]) for i in range(3)]
    ds = LeRobotDataset(write_dataset(tmp_path / "ds", eps, rgb_format))
    assert len(ds) == 3 and ds.num_frames == 20 + 25 + 30
    for src, got in zip(eps, ds, strict=True):
        np.testing.assert_array_equal(got.actions, src.actions)
        np.testing.assert_array_equal(got.states, src.states)
        np.testing.assert_array_equal(got.success, src.success)
        assert got.instruction == src.instruction and got.task == src.task and got.role == src.role
        assert got.meta["layout_seed"] == 100 + src.index
        # depth: millimetre PNG, so within 0.5 mm; out-of-range and NaN come back as 0 = invalid
        valid = np.isfinite(src.depth) & (src.depth <= 10)
        assert np.abs(got.depth[valid] - src.depth[valid]).max() <= 0.0005 + 1e-6
        assert (got.depth[~valid] == 0).all()
        err = np.abs(got.rgb.astype(int) - src.rgb.astype(int))
        if rgb_format == "image":
            assert err.max() == 0
        else:  # H.264 4:4:4 at CRF 0: only RGB<->YUV rounding (docs/dataset-format.md)
            assert err.mean() < 0.6 and err.max() <= 2


def test_v3_layout_and_metadata(tmp_path):
    rng = np.random.default_rng(1)
    root = write_dataset(tmp_path / "ds", [make_episode(rng, index=i) for i in range(2)], slots=[3, 7])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80
    assert info["total_episodes"] == 2 and info["total_frames"] == 60 and info["total_tasks"] == 2
    depth = info["features"]["observation.images.cam_depth"]
    assert depth["info"]["is_depth_map"] is True and depth["info"]["depth_unit"] == "mm"
    assert info["features"]["observation.images.cam"]["dtype"] == "video"
    assert (root / "videos/observation.images.cam/chunk-000/file-003.mp4").is_file()
    assert (root / "videos/observation.images.cam/chunk-000/file-007.mp4").is_file()
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(60))
    assert data.column("episode_index").to_pylist() == [0] * 30 + [1] * 30
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["videos/observation.images.cam/file_index"] for e in eps] == [3, 7]
    assert eps[1]["dataset_from_index"] == 30 and eps[1]["dataset_to_index"] == 60
    stats = json.loads((root / "meta/stats.json").read_text())
    for key in ("min", "max", "mean", "std", "count", "q01", "q50", "q99"):
        assert key in stats["action"]
    all_actions = np.array(data.column("action").to_pylist())
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), atol=1e-6)
    assert not (root / ".staging").exists() and not (root / PARTIAL_MARKER).exists()


def test_partial_dataset_never_reads_as_complete(tmp_path):
    rng = np.random.default_rng(2)
    root = tmp_path / "ds"
    writer = LeRobotWriter(root, Features("cam", 32, 32, 39, 4, 80), crf=0)
    root.mkdir()
    (root / PARTIAL_MARKER).write_text(json.dumps({"total_slots": 2}))
    writer.write_episode(0, make_episode(rng), {})
    with pytest.raises(DatasetError, match=r"incomplete collection \(1/2 episodes staged\).*--resume"):
        LeRobotDataset(root)


def test_episode_type_rejects_bad_arrays():
    rng = np.random.default_rng(3)
    ep = make_episode(rng)
    with pytest.raises(DatasetError, match="actions must be"):
        Episode(rgb=ep.rgb, actions=ep.actions[:-1], instruction="x", task="t", fps=10)
    with pytest.raises(DatasetError, match="empty episode"):
        Episode(rgb=ep.rgb[:0], actions=None, instruction="x", task="t", fps=10)
    with pytest.raises(DatasetError, match="rgb must be"):
        Episode(rgb=ep.rgb.astype(np.float32), actions=None, instruction="x", task="t", fps=10)


# ---------------------------------------------------------------- what LeRobot's own reader sees


def test_tasks_parquet_in_the_hub_layout(tmp_path):
    # LeRobot takes an item's task string from `tasks.iloc[task_index].name`: the pandas index.
    pd = pytest.importorskip("pandas")
    rng = np.random.default_rng(4)
    root = write_dataset(tmp_path / "ds", [make_episode(rng, index=i) for i in range(3)])
    path = root / "meta/tasks.parquet"
    assert pq.read_schema(path).pandas_metadata["index_columns"] == ["task"]
    tasks = pd.read_parquet(path)
    data = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=["episode_index", "task_index"])
    for ep, task_index in zip(*(data.column(c).to_pylist() for c in ("episode_index", "task_index")), strict=True):
        assert tasks.iloc[task_index].name == f"do thing {ep % 2}"
    assert tasks["task_index"].tolist() == [0, 1]


@pytest.mark.parametrize("layout", ["ours", "plain-columns", "unnamed-index"])
def test_reader_takes_every_tasks_layout(tmp_path, layout):
    pd = pytest.importorskip("pandas")
    import pyarrow as pa

    rng = np.random.default_rng(5)
    root = write_dataset(tmp_path / "ds", [make_episode(rng, index=i) for i in range(2)])
    path = root / "meta/tasks.parquet"
    names = ["do thing 1", "do thing 0"]  # rows out of task_index order: the reader must map, not count
    if layout == "plain-columns":  # our files before the hub layout: no pandas metadata
        pq.write_table(pa.table({"task_index": pa.array([1, 0], pa.int64()), "task": names}), path)
    elif layout == "unnamed-index":  # the hub converter's `DataFrame(..., index=tasks)`: `__index_level_0__`
        pd.DataFrame({"task_index": [1, 0]}, index=names).to_parquet(path)
        assert "__index_level_0__" in pq.read_schema(path).names
    ds = LeRobotDataset(root)
    assert ds.tasks == {0: "do thing 0", 1: "do thing 1"}
    assert [ep.instruction for ep in ds] == ["do thing 0", "do thing 1"]
    assert ds.check() == []


def test_tasks_parquet_without_task_strings(tmp_path):
    import pyarrow as pa

    rng = np.random.default_rng(6)
    root = write_dataset(tmp_path / "ds", [make_episode(rng)])
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64())}), root / "meta/tasks.parquet")
    with pytest.raises(DatasetError, match=r"tasks\.parquet: want column task_index and the task strings"):
        LeRobotDataset(root)
    pq.write_table(
        pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([7])}), root / "meta/tasks.parquet"
    )
    with pytest.raises(DatasetError, match=r"tasks\.parquet: column 'task' holds int64, not task strings"):
        LeRobotDataset(root)


def test_stats_in_the_declared_unit_for_every_feature(tmp_path):
    rng = np.random.default_rng(7)
    eps = [make_episode(rng, t=20 + 5 * i, index=i) for i in range(2)]
    root = write_dataset(tmp_path / "ds", eps)
    info = json.loads((root / "meta/info.json").read_text())
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])  # LeRobot (and lerobot-doctor) expect one entry per feature
    key = "observation.images.cam_depth"
    assert info["features"][key]["info"]["depth_unit"] == "mm"
    valid_mm = np.concatenate([d.depth[d.depth > 0] for d in LeRobotDataset(root)]) * 1000.0  # decoded, in mm
    depth = {k: np.asarray(v).reshape(-1)[0] for k, v in stats[key].items()}
    assert np.asarray(stats[key]["mean"]).shape == (1, 1, 1)
    assert depth["min"] >= valid_mm.min() - 0.5 and depth["max"] <= valid_mm.max() + 0.5
    assert abs(depth["mean"] - valid_mm.mean()) < 20  # stats subsample every 7th pixel; metres would be ~1.7
    assert depth["mean"] > 500
    assert stats["next.success"]["mean"] == [pytest.approx(6 / 45)] and stats["next.success"]["max"] == [1.0]
    assert stats["frame_index"]["max"] == [24] and stats["index"]["max"] == [44]
    assert stats["episode_index"]["count"] == [45] and stats["task_index"]["mean"] == [pytest.approx(25 / 45)]
    eps_meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps_meta[1]["stats/episode_index/min"] == [1] and eps_meta[1]["stats/next.success/mean"] == [0.12]
