"""The CALVIN split reader on small real-layout folders written by tests/fixtures/calvin_layout.py."""

import shutil

import numpy as np
import pytest

from fixtures.calvin_layout import DEFAULT_PLAY_EPISODES, DEFAULT_WINDOWS, lang_ann, write_calvin_split, write_lang_ann
from unilact.cli import main
from unilact.data.calvin import CalvinDataset
from unilact.data.sources import open_dataset
from unilact.data.validate import validate_dataset
from unilact.errors import DatasetError

FIRST = 358482  # the debug training split's first frame id


def frame(root, fid):
    return root / f"episode_{fid:07d}.npz"


def rewrite_frame(root, fid, **changes):
    """Rewrite one frame's npz with keys replaced (value None: key dropped)."""
    with np.load(frame(root, fid)) as npz:
        arrays = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez_compressed(frame(root, fid), **arrays)


@pytest.fixture(scope="module")
def split32(tmp_path_factory):
    return write_calvin_split(tmp_path_factory.mktemp("calvin") / "training")


@pytest.fixture(scope="module")
def split64(tmp_path_factory):
    return write_calvin_split(tmp_path_factory.mktemp("calvin64") / "training", dtype=np.float64, seed=1)


@pytest.fixture
def split(split32, tmp_path):
    """A private copy of the float32 split, free to damage."""
    return shutil.copytree(split32, tmp_path / "training")


def test_open_dataset_detects_calvin(split32):
    ds = open_dataset(split32)
    assert isinstance(ds, CalvinDataset)
    assert (ds.format, ds.fps, ds.root) == ("CALVIN", 30.0, split32)
    assert ds.check() == []


def test_demo_and_video_episodes(split32):
    ds = CalvinDataset(split32)
    demos = [e for e in ds.episodes if e["role"] == "demo"]
    videos = [e for e in ds.episodes if e["role"] == "video"]
    assert [e["role"] for e in ds.episodes] == ["demo"] * 3 + ["video"] * 4  # demos first
    # Both overlapping windows are episodes of their own, in annotation order.
    assert [(e["frame_start"], e["frame_end"], e["length"]) for e in demos] == [
        (s, e, e - s + 1) for s, e, *_ in DEFAULT_WINDOWS
    ]
    assert [(e["task_name"], e["instruction"]) for e in demos] == [(t, a) for *_, t, a in DEFAULT_WINDOWS]
    # Play frames outside every window, split at the windows; ids 358522-358529 do not exist at all.
    spans = [(358482, 358484), (358516, 358521), (358530, 358539), (358561, 358569)]
    assert [(e["frame_start"], e["frame_end"]) for e in videos] == spans
    assert [e["length"] for e in videos] == [3, 6, 10, 9]
    assert all(e["task_name"] == "play" and e["instruction"] == "" for e in videos)
    labelled = {f for s, e, *_ in DEFAULT_WINDOWS for f in range(s, e + 1)}
    video_ids = [int(f) for e in videos for f in e["frame_ids"]]
    assert not labelled & set(video_ids)
    play = {f for s, e in DEFAULT_PLAY_EPISODES for f in range(s, e + 1)}
    assert labelled | set(video_ids) == play  # no run was short enough to drop here
    assert ds.num_frames == 16 + 21 + 21 + 3 + 6 + 10 + 9


def test_short_runs_dropped_and_windows_on_episode_edges(tmp_path):
    # Window A leaves one lone frame (358482) at the start: too short to be a video episode.
    windows = [(358483, 358500, "a", "do a"), (358501, 358501, "b", "do b"), (358504, 358509, "c", "do c")]
    ds = CalvinDataset(write_calvin_split(tmp_path / "s", play_episodes=[(358482, 358509)], windows=windows, size=8))
    assert [e["length"] for e in ds.episodes if e["role"] == "demo"] == [18, 1, 6]
    videos = [(e["frame_start"], e["frame_end"]) for e in ds.episodes if e["role"] == "video"]
    assert videos == [(358502, 358503)]
    assert ds.check() == []


def test_ids_with_other_digit_count(tmp_path):
    root = write_calvin_split(tmp_path / "s", play_episodes=[(10, 15), (40, 49)], windows=[(41, 44, "t", "go")], size=8)
    for p in root.glob("episode_*.npz"):  # the prefix and digit count come from the files, not a constant
        p.rename(root / f"frame_{int(p.stem.split('_')[1]):04d}.npz")
    ds = CalvinDataset(root)
    assert (ds.prefix, ds.digits) == ("frame_", 4)
    assert [(e["frame_start"], e["length"]) for e in ds.episodes] == [(41, 4), (10, 6), (45, 5)]  # 40 alone: dropped
    assert ds.episode(0).meta["frame_start"] == 41


@pytest.mark.parametrize("which", ["split32", "split64"])
def test_values_equal_what_was_written(request, which):
    root = request.getfixturevalue(which)
    ds = CalvinDataset(root)
    for i, meta in enumerate(ds.episodes):
        ep = ds.episode(i)
        keys = ("rgb_static", "depth_static", "rel_actions", "robot_obs")
        want = {k: [] for k in keys}
        for fid in range(meta["frame_start"], meta["frame_end"] + 1):
            with np.load(frame(root, fid)) as npz:
                for k in keys:
                    want[k].append(npz[k])
        np.testing.assert_array_equal(ep.rgb, np.stack(want["rgb_static"]))
        np.testing.assert_array_equal(ep.depth, np.stack(want["depth_static"]))
        np.testing.assert_array_equal(ep.actions, np.stack(want["rel_actions"]).astype(np.float32))
        np.testing.assert_array_equal(ep.states, np.stack(want["robot_obs"]).astype(np.float32))
        assert (ep.actions.dtype, ep.states.dtype, ep.depth.dtype) == (np.float32,) * 3
        assert ep.rgb.shape == (meta["length"], 200, 200, 3) and ep.states.shape == (meta["length"], 15)
        assert (ep.role, ep.task, ep.instruction, ep.index, ep.success) == (
            meta["role"],
            meta["task_name"],
            meta["instruction"],
            i,
            None,
        )
        assert ep.meta["source"] == "calvin"
        assert (ep.meta["frame_start"], ep.meta["frame_end"]) == (meta["frame_start"], meta["frame_end"])
    if which == "split64":
        with np.load(frame(root, FIRST)) as npz:
            assert npz["rel_actions"].dtype == np.float64  # the float64 path really ran


def test_frames_in_order(split32):
    # The fixture's red channel at (0, 0) is 3 * frame_id mod 256, so it shows the decoded order.
    ep = CalvinDataset(split32).episode(1)
    ids = np.arange(ep.meta["frame_start"], ep.meta["frame_end"] + 1)
    np.testing.assert_array_equal(ep.rgb[:, 0, 0, 0], (3 * ids) % 256)
    assert np.all(np.abs(ep.actions[:, 6]) == 1)  # gripper stays exactly +-1


def test_no_rgb_and_other_keys(split32):
    ds = CalvinDataset(split32)
    ep = ds.episode(0, load_rgb=False)
    assert ep.rgb.dtype == np.uint8 and not ep.rgb.any() and ep.depth.shape == (16, 200, 200)
    np.testing.assert_array_equal(ep.actions, ds.episode(0).actions)
    grip = CalvinDataset(split32, rgb_key="rgb_gripper", depth_key="depth_gripper", action_key="actions")
    ep = grip.episode(0)
    assert ep.rgb.shape == (16, 84, 84, 3) and ep.depth.shape == (16, 84, 84)
    np.testing.assert_array_equal(ep.actions[0], np.load(frame(split32, 358485))["actions"])
    assert grip.modalities()["rgb"] == "rgb_gripper (npz, 84x84)"
    no_depth = CalvinDataset(split32, depth_key=None).episode(0, load_rgb=False)
    assert no_depth.depth is None and no_depth.rgb.shape == (16, 1, 1, 3)


def test_depth_absent_from_every_frame(tmp_path):
    root = write_calvin_split(tmp_path / "s", play_episodes=[(5, 9)], windows=[], size=8)
    for fid in range(5, 10):
        rewrite_frame(root, fid, depth_static=None)
    ds = CalvinDataset(root)
    assert ds.episode(0).depth is None and ds.modalities()["depth"] is None


def test_modalities(split32):
    assert CalvinDataset(split32).modalities() == {
        "rgb": "rgb_static (npz, 200x200)",
        "depth": "depth_static (m)",
        "state": "robot_obs [15]",
        "action": "rel_actions [7]",
    }


def test_validate_and_cli(split32, capsys):
    summary, problems = validate_dataset(split32)
    assert problems == []
    # 80 frame files; the two overlapping windows share 6, which the 7 episodes hold twice (86)
    assert (summary["format"], summary["episodes"], summary["frames"], summary["instructions"]) == ("CALVIN", 7, 80, 3)
    assert summary["episode_frames"] == 86
    assert summary["language_windows"] == {"windows": 3, "window_frames": 16 + 21 + 21, "covered_frames": 31 + 21}
    assert summary["roles"] == {"demo": 3, "video": 4}
    assert summary["tasks"]["play"] == 4
    assert main(["validate", str(split32)]) == 0
    out = capsys.readouterr().out
    assert "CALVIN, 7 episodes, 80 frames" in out and "4 tasks, 3 instructions" in out and "demo 3, video 4" in out
    assert "language windows: 3, covering 52 frames (58 summed over the windows: 6 repeats" in out


def test_validate_counts_overlapping_windows_once(tmp_path, capsys):
    # 100 frames, three windows overlapping by 10 and 11 frames: the episodes hold 121 frames
    windows = [(1010, 1049, "a", "do a"), (1040, 1069, "b", "do b"), (1059, 1079, "c", "do c")]
    root = write_calvin_split(tmp_path / "s", play_episodes=[(1000, 1099)], windows=windows, size=8)
    ds = CalvinDataset(root)
    assert (ds.num_frames, ds.unique_frames) == (121, 100)
    summary, problems = validate_dataset(root)
    assert problems == []
    assert (summary["frames"], summary["episode_frames"], summary["duration_s"]) == (100, 121, round(100 / 30, 1))
    assert summary["language_windows"] == {"windows": 3, "window_frames": 40 + 30 + 21, "covered_frames": 70}
    assert main(["validate", str(root)]) == 0
    out = capsys.readouterr().out
    assert "5 episodes, 100 frames" in out and "121 frames" not in out.splitlines()[0]
    assert "language windows: 3, covering 70 frames (91 summed over the windows: 21 repeats" in out
    assert "episodes hold 121 frames" in out


def test_cache_keeps_each_window_whole(tmp_path):
    # By design (docs/data.md): every window is its own episode, so the cache stores shared frames once per
    # window and says how many distinct frames it holds.
    from unilact.config import DataConfig
    from unilact.data.cache import build_cache

    windows = [(1010, 1049, "a", "do a"), (1040, 1069, "b", "do b")]
    root = write_calvin_split(tmp_path / "s", play_episodes=[(1000, 1079)], windows=windows, size=16)
    cache = build_cache(root, tmp_path / "cache", DataConfig(resolution=16), progress=False)
    assert (len(cache), cache.manifest["source_unique_frames"]) == (90, 80)
    assert "90 frames (80 distinct: episodes share frames)" in cache.describe()
    a, b = cache.episodes[0], cache.episodes[1]  # frames 1040-1049: the end of window a, the start of window b
    np.testing.assert_array_equal(cache.rgb[a["start"] + 30 : a["start"] + 40], cache.rgb[b["start"] : b["start"] + 10])


# ---------------------------------------------------------------- bad input


def episode_error(root, i=0):
    with pytest.raises(DatasetError) as e:
        CalvinDataset(root).episode(i)
    return str(e.value)


def test_truncated_npz(split):
    path = frame(split, 358486)  # inside the first window
    path.write_bytes(path.read_bytes()[:100])
    msg = episode_error(split)
    assert str(path) in msg and "unreadable npz" in msg


@pytest.mark.parametrize(
    "changes, key, words",
    [
        ({"rel_actions": None}, "rel_actions", "missing"),
        ({"rgb_static": np.zeros((200, 200, 3), np.float32)}, "rgb_static", "uint8"),
        ({"rgb_static": np.zeros((200, 200), np.uint8)}, "rgb_static", "(H, W, 3)"),
        ({"rel_actions": np.zeros(6, np.float32)}, "rel_actions", "(7,)"),
        ({"robot_obs": np.zeros(15, np.int64)}, "robot_obs", "int64"),
        ({"depth_static": np.ones((100, 100), np.float32)}, "depth_static", "(100, 100)"),
    ],
)
def test_bad_frame(split, changes, key, words):
    rewrite_frame(split, 358490, **changes)
    msg = episode_error(split)
    assert "episode_0358490.npz" in msg and repr(key) in msg and words in msg
    CalvinDataset(split).episode(2)  # other episodes still read


def test_image_size_differs_within_episode(split):
    rewrite_frame(
        split, 358490, rgb_static=np.zeros((100, 100, 3), np.uint8), depth_static=np.ones((100, 100), np.float32)
    )
    msg = episode_error(split)
    assert "episode_0358490.npz" in msg and "'rgb_static'" in msg and "(100, 100, 3)" in msg


def test_depth_size_differs_from_rgb(tmp_path):
    root = write_calvin_split(tmp_path / "s", play_episodes=[(5, 9)], windows=[], size=8)
    for fid in range(5, 10):  # consistent across frames, so only the per-frame rgb/depth check can see it
        rewrite_frame(root, fid, depth_static=np.ones((4, 4), np.float32))
    msg = episode_error(root)
    assert "episode_0000005.npz" in msg and "'depth_static' is (4, 4)" in msg and "'rgb_static' (8, 8)" in msg


def test_depth_missing_in_some_frames(split):
    rewrite_frame(split, 358490, depth_static=None)
    msg = episode_error(split)
    assert "episode_0358490.npz" in msg and "'depth_static' missing" in msg


def test_window_outside_the_data(split):
    write_lang_ann(
        split, lang_ann([*DEFAULT_WINDOWS, (358518, 358533, "x", "cross the gap"), (900000, 900009, "y", "far")])
    )
    ds = CalvinDataset(split)
    problems = ds.check()
    assert len(problems) == 4  # two per window: outside the play episodes, and no npz files
    assert all("auto_lang_ann.npy" in p and "info.indx[" in p for p in problems)
    assert any(
        "info.indx[3] = (358518, 358533): 8 of 16 frame ids lie outside every play episode" in p for p in problems
    )
    assert any(
        "info.indx[4]" in p and "10 of 10 frames have no npz file (first: episode_0900000.npz)" in p for p in problems
    )
    # The straddling window keeps its 8 frames on disk; the far one has none and is no episode.
    assert [e["length"] for e in ds.episodes if e["role"] == "demo"] == [16, 21, 21, 8]


def test_window_end_before_start(split):
    write_lang_ann(split, lang_ann([(358500, 358490, "t", "backwards"), *DEFAULT_WINDOWS]))
    ds = CalvinDataset(split)
    assert ds.check() == [
        f"{split / 'lang_annotations/auto_lang_ann.npy'}: info.indx[0] = (358500, 358490): end < start"
    ]
    assert len(ds) == 7


def test_annotation_lengths_differ(split):
    lang = lang_ann(DEFAULT_WINDOWS)
    lang["language"]["ann"] = lang["language"]["ann"][:2]
    write_lang_ann(split, lang)
    ds = CalvinDataset(split)
    (problem,) = ds.check()
    assert "auto_lang_ann.npy" in problem and "language.ann 2" in problem and "info.indx 3" in problem
    assert sum(e["role"] == "demo" for e in ds.episodes) == 2


def test_annotation_field_missing(split):
    lang = lang_ann(DEFAULT_WINDOWS)
    del lang["info"]["indx"]
    write_lang_ann(split, lang)
    ds = CalvinDataset(split)
    assert ds.check() == [f"{split / 'lang_annotations/auto_lang_ann.npy'}: field info.indx missing"]
    assert {e["role"] for e in ds.episodes} == {"video"}


def test_unreadable_annotations(split):
    path = split / "lang_annotations/auto_lang_ann.npy"
    path.write_bytes(b"not a numpy file")
    with pytest.raises(DatasetError, match="auto_lang_ann.npy: unreadable"):
        CalvinDataset(split)
    np.save(path, np.arange(3))
    with pytest.raises(DatasetError, match="auto_lang_ann.npy: unreadable"):  # .item() of a 3-array
        CalvinDataset(split)
    np.save(path, np.array(5))
    with pytest.raises(DatasetError, match="auto_lang_ann.npy: expected a pickled dict, got int"):
        CalvinDataset(split)


def test_missing_or_bad_ep_start_end_ids(split, capsys):
    path = split / "ep_start_end_ids.npy"
    path.unlink()
    with pytest.raises(DatasetError, match="ep_start_end_ids.npy: missing"):
        open_dataset(split)
    summary, problems = validate_dataset(split)
    assert summary is None and len(problems) == 1 and "ep_start_end_ids.npy: missing" in problems[0]
    assert main(["validate", str(split)]) == 1
    assert "ep_start_end_ids.npy: missing" in capsys.readouterr().out
    np.save(path, np.array([358482, 358521]))
    ds = CalvinDataset(split)
    assert ds.check() == [f"{path}: shape (2,), expected (N, 2) inclusive [start, end] frame ids"]
    assert {e["role"] for e in ds.episodes} == {"demo"}  # windows still read without play episodes
    np.save(path, np.array(DEFAULT_PLAY_EPISODES, np.float64))
    ds = CalvinDataset(split)
    assert (
        ds.check() == [f"{path}: dtype float64, expected an integer type"] and len(ds) == 7
    )  # whole floats still index


def test_play_episode_problems(split):
    frame(split, 358535).unlink()  # a gap inside the second play episode splits its first video run
    np.save(split / "ep_start_end_ids.npy", np.array([*DEFAULT_PLAY_EPISODES, (358600, 358610), (358620, 358610)]))
    ds = CalvinDataset(split)
    where = split / "ep_start_end_ids.npy"
    assert ds.check() == [
        f"{where}: row 1 = [358530, 358569]: frame-id gaps, 1 of 40 frames missing (first: episode_0358535.npz)",
        f"{where}: row 2 = [358600, 358610]: none of its 11 frames has an npz file (empty episode)",
        f"{where}: row 3 = [358620, 358610]: end < start (empty episode)",
    ]
    videos = [(e["frame_start"], e["frame_end"]) for e in ds.episodes if e["role"] == "video"]
    assert videos == [(358482, 358484), (358516, 358521), (358530, 358534), (358536, 358539), (358561, 358569)]


def test_overlapping_play_episodes(split):
    np.save(split / "ep_start_end_ids.npy", np.array([(358482, 358521), (358520, 358569)]))
    problems = CalvinDataset(split).check()
    assert any("rows 0 [358482, 358521] and 1 [358520, 358569] overlap" in p for p in problems)


def test_validate_lists_every_problem(split, capsys):
    lang = lang_ann([*DEFAULT_WINDOWS, (900000, 900009, "y", "far")])
    lang["language"]["task"] = lang["language"]["task"][:3]  # hides the far window, reported as a length mismatch
    write_lang_ann(split, lang)
    path = frame(split, 358486)
    path.write_bytes(path.read_bytes()[:100])
    rewrite_frame(split, 358545, rel_actions=np.zeros(5))
    summary, problems = validate_dataset(split)
    assert summary is None and len(problems) == 3
    assert "language.task 3" in problems[0] and "info.indx 4" in problems[0]
    assert any(str(path) in p and "unreadable npz" in p for p in problems)
    assert any("episode_0358545.npz: key 'rel_actions'" in p for p in problems)
    assert main(["validate", str(split)]) == 1
    out = capsys.readouterr().out
    assert "3 problem(s)" in out and "episode_0358545.npz" in out
