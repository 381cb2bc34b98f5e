"""The frame cache and the training windows, on a small LeRobot dataset built here."""

import json
import os

import numpy as np
import pytest
import torch

from test_lerobot import make_episode, write_dataset
from unilact.config import DataConfig
from unilact.data import depth as depth_norm
from unilact.data.cache import FrameCache, build_cache, resize_nearest
from unilact.data.lerobot import LeRobotDataset
from unilact.data.windows import PairWindows, PolicyWindows, random_shift, split_episodes
from unilact.errors import DatasetError

LENGTHS = (20, 12, 9)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(0)
    eps = [make_episode(rng, t=t, index=i, role=("demo", "video", "demo")[i]) for i, t in enumerate(LENGTHS)]
    return write_dataset(tmp_path_factory.mktemp("c") / "ds", eps)


@pytest.fixture(scope="module")
def cache(dataset, tmp_path_factory):
    return build_cache(dataset, tmp_path_factory.mktemp("cc") / "cache", DataConfig(resolution=32), progress=False)


def test_cache_holds_the_dataset(dataset, cache):
    ds = LeRobotDataset(dataset)
    assert len(cache) == sum(LENGTHS) and cache.rgb.shape == (sum(LENGTHS), 32, 32, 3)
    assert [e["length"] for e in cache.episodes] == list(LENGTHS)
    assert [e["role"] for e in cache.episodes] == ["demo", "video", "demo"]
    for i, e in enumerate(cache.episodes):
        ep = ds.episode(i)
        sl = slice(e["start"], e["start"] + e["length"])
        assert np.abs(cache.rgb[sl].astype(int) - ep.rgb.astype(int)).max() <= 2  # mp4 CRF 0
        np.testing.assert_array_equal(cache.actions[sl], ep.actions)
        want = depth_norm.encode(ep.depth, "clip", 0.2, 3.0)
        np.testing.assert_array_equal(cache.depth[sl], want)
        assert e["instruction"] == ep.instruction
    m = cache.manifest
    assert m["settings"]["depth_norm"] == "clip" and m["settings"]["resolution"] == 32
    assert m["source"] == str(dataset.resolve()) or m["source"] == str(dataset)


def test_cache_is_reused_then_rebuilt_on_change(dataset, tmp_path):
    out = tmp_path / "cache"
    a = build_cache(dataset, out, DataConfig(resolution=16), progress=False)
    stamp = (out / "rgb.npy").stat().st_mtime_ns
    b = build_cache(dataset, out, DataConfig(resolution=16), progress=False)
    assert (out / "rgb.npy").stat().st_mtime_ns == stamp and b.manifest == a.manifest  # reused
    c = build_cache(dataset, out, DataConfig(resolution=16, depth_norm="minmax"), progress=False)
    assert c.settings["depth_norm"] == "minmax"  # settings changed -> rebuilt
    info = dataset / "meta/info.json"
    original = info.read_text()
    try:
        info.write_text(json.dumps({**json.loads(original), "robot_type": "changed"}))
        d = build_cache(dataset, out, DataConfig(resolution=16, depth_norm="minmax"), progress=False)
        assert d.manifest["source_fingerprint"] != c.manifest["source_fingerprint"]
    finally:
        info.write_text(original)
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name or ".old-" in p.name]
    assert c.rgb.shape == (sum(LENGTHS), 16, 16, 3)


def test_cache_refuses_to_replace_a_foreign_directory(dataset, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="not a unilact cache"):
        build_cache(dataset, out, DataConfig(resolution=16), progress=False)
    assert (out / "keep.txt").read_text() == "x"


def test_pairs_never_cross_episodes(cache):
    h = 4
    pairs = PairWindows(cache, offset=h)
    assert len(pairs) == sum(t - h for t in LENGTHS)
    for i in range(len(pairs)):
        item = pairs[i]
        e = cache.episodes[item["episode"]]
        assert 0 <= item["t"] and item["t"] + h < e["length"]
        g = e["start"] + item["t"]
        np.testing.assert_array_equal(item["rgb"][1].numpy(), cache.rgb[g + h].transpose(2, 0, 1))
        np.testing.assert_array_equal(item["actions"].numpy(), cache.actions[g : g + h])
    assert item["rgb"].shape == (2, 3, 32, 32) and item["rgb"].dtype == torch.uint8
    assert item["depth"].shape == (2, 1, 32, 32) and item["depth"].dtype == torch.float32
    only_demo = PairWindows(cache, offset=h, roles=("demo",))
    assert len(only_demo) == (20 - h) + (9 - h)


def test_offset_in_seconds_uses_fps(cache):
    assert DataConfig(frame_offset_s=0.05).offset_frames(cache.fps) == 4  # 80 fps
    assert DataConfig(frame_offset_s=0.05).offset_frames(30.0) == 2
    assert DataConfig(frame_offset=7).offset_frames(80.0) == 7


def test_shift_is_identical_for_rgb_depth_and_both_frames(cache):
    pairs = PairWindows(cache, offset=2, shift=4, seed=1)
    plain = PairWindows(cache, offset=2)
    shifted = [pairs[i] for i in range(10)]
    assert any(not torch.equal(s["rgb"], plain[i]["rgb"]) for i, s in enumerate(shifted))
    # recover the shift from the RGB of frame 0 and check it explains frame 1 and both depths
    for i, s in enumerate(shifted):
        ref = plain[i]
        found = None
        for dy in range(-4, 5):
            for dx in range(-4, 5):
                (cand,) = random_shift([ref["rgb"].numpy().transpose(0, 2, 3, 1)], 4, _Fixed(dy, dx))
                if np.array_equal(cand.transpose(0, 3, 1, 2), s["rgb"].numpy()):
                    found = (dy, dx)
        assert found is not None
        (d,) = random_shift([ref["depth"].numpy()[:, 0]], 4, _Fixed(*found))
        np.testing.assert_array_equal(d, s["depth"].numpy()[:, 0])
    again = PairWindows(cache, offset=2, shift=4, seed=1)
    assert torch.equal(again[3]["rgb"], shifted[3]["rgb"])  # deterministic given the seed


@pytest.mark.parametrize("dy, dx", [(0, 0), (3, -2), (-4, 4), (1, 0)])
def test_random_shift_matches_clipped_indexing(dy, dx):
    im = np.random.default_rng(0).integers(0, 255, (2, 9, 7, 3)).astype(np.uint8)
    (got,) = random_shift([im], 4, _Fixed(dy, dx))
    rows, cols = np.clip(np.arange(9) + dy, 0, 8), np.clip(np.arange(7) + dx, 0, 6)
    np.testing.assert_array_equal(got, im[:, rows][:, :, cols])


class _Fixed:
    def __init__(self, dy, dx):
        self.v = np.array([dy, dx])

    def integers(self, *a, **k):
        return self.v


def test_policy_windows_chunks_and_padding(cache):
    k = 5
    win = PolicyWindows(cache, chunk=k, roles=("demo",))
    assert len(win) == 20 + 9
    last = win[len(win) - 1]  # final frame of the last episode: one real action, four padded
    assert last["action_mask"].tolist() == [True, False, False, False, False]
    assert (last["actions"][1:] == 0).all()
    first = win[0]
    np.testing.assert_array_equal(first["actions"].numpy(), cache.actions[0:k])
    assert first["instruction"] == cache.episodes[0]["instruction"] and first["rgb"].shape == (3, 32, 32)


def test_labels_round_trip_and_filter_windows(cache):
    n = len(cache)
    z = np.tile(np.arange(8, dtype=np.int16), (n, 1))
    z[cache.episodes[0]["length"] - 1] = -1  # no label at the last frame of episode 0
    cache.write_labels("z_unified", z, {"lam": "test", "offset": 1})
    reopened = FrameCache(cache.path)
    assert reopened.label_names() == ["z_unified"]
    win = PolicyWindows(reopened, chunk=3, roles=("demo",), labels=["z_unified"])
    assert len(win) == 20 + 9 - 1
    assert win[0]["targets"]["z_unified"].tolist() == list(range(8))
    assert all(win[i]["latent_valid"] for i in range(len(win)))
    # stage 3 keeps the unlabelled frames for action supervision: the same frames as without labels
    kept = PolicyWindows(reopened, chunk=3, roles=("demo",), labels=["z_unified"], require_labels=False)
    np.testing.assert_array_equal(kept.index, PolicyWindows(reopened, chunk=3, roles=("demo",)).index)
    unlabelled = [i for i in range(len(kept)) if not kept[i]["latent_valid"]]
    assert [int(kept.index[i]) for i in unlabelled] == [cache.episodes[0]["length"] - 1]
    assert kept[unlabelled[0]]["action_mask"].any()
    with pytest.raises(DatasetError, match="no latent labels 'z_rgb'"):
        PolicyWindows(reopened, chunk=3, labels=["z_rgb"])
    with pytest.raises(DatasetError, match="rows"):
        cache.write_labels("bad", z[:-1], {})
    assert not any(".tmp-" in p for p in os.listdir(cache.path / "labels"))


def test_split_episodes_is_stratified_and_disjoint(cache):
    train, held = split_episodes(cache, holdout=0.5, seed=0)
    assert set(train).isdisjoint(held) and sorted(train + held) == [0, 1, 2]
    assert held  # task-0 has two demo episodes, so one of them is held out


def test_one_split_per_dataset_whatever_the_roles_asked_for(tmp_path):
    """Stage 3 asks for the demos only, stages 1-2 for everything: the held-out demos are the same."""
    from types import SimpleNamespace

    episodes = [{"task_name": f"task-{i % 3}", "role": ("demo", "video")[i % 2]} for i in range(60)]
    cache = SimpleNamespace(episodes=episodes)
    train_all, held_all = split_episodes(cache, 0.2, seed=3)
    train_demo, held_demo = split_episodes(cache, 0.2, seed=3, roles=("demo",))
    assert held_demo and set(held_demo) <= set(held_all) and set(train_demo) <= set(train_all)
    assert set(held_demo) == {i for i in held_all if episodes[i]["role"] == "demo"}
    assert len(held_all) == 6 * 2  # per (task, role): round(0.2 * 10)
    # drawn from (seed, task, role) alone: other tasks in the dataset do not move a task's split
    fewer = SimpleNamespace(
        episodes=[e if e["task_name"] == "task-0" else {**e, "task_name": "other"} for e in episodes]
    )
    keep = [i for i, e in enumerate(episodes) if e["task_name"] == "task-0"]
    assert [i for i in split_episodes(fewer, 0.2, seed=3)[1] if i in keep] == [i for i in held_all if i in keep]
    assert split_episodes(cache, 0.2, seed=4)[1] != held_all


def test_resize_nearest_keeps_values():
    codes = np.arange(16, dtype=np.uint16).reshape(1, 4, 4)
    out = resize_nearest(codes, 2)
    assert set(out.ravel()) <= set(codes.ravel())
    np.testing.assert_array_equal(out[0], [[5, 7], [13, 15]])
