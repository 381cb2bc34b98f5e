"""Reading LeRobot datasets as the hub has them: v3.0 with concatenated files, several cameras and depth, and v2.1.

The builders below write the real layouts with pyarrow and ffmpeg. Every frame encodes its global
index (a bright bar at that column or row, a depth offset, the first action value), so each test
can tell that an episode's frames come back complete and in order.
"""

import io
import json
import math
import shutil
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from unilact.cli import main
from unilact.data.lerobot import LeRobotDataset
from unilact.data.media import encode_png, encode_video
from unilact.data.sources import open_dataset
from unilact.data.validate import validate_dataset
from unilact.errors import DatasetError

FPS = 10
H, W = 24, 32  # the side camera is H x H
TOP, WRIST = "observation.images.top", "observation.images.wrist"
SIDE, DEPTH = "observation.images.side", "observation.images.top_depth"
TASKS = ["pick up the red cube", "open the top drawer"]
V30_LENGTHS, V30_TASKS = (7, 9, 6), (0, 1, 0)  # episodes start at frames 7 and 16, between keyframes (every 10)
V21_LENGTHS, V21_TASKS = (5, 8, 6), (1, 0, 1)
DEPTH_Q = {"video.depth_min": 0.01, "video.depth_max": 10.0, "video.shift": 3.5, "video.use_log": True}

# ---------------------------------------------------------------- frames that encode their index


def top_frame(g: int) -> np.ndarray:
    im = np.full((H, W, 3), 30, np.uint8)
    im[:, g] = 255
    return im


def wrist_frame(g: int) -> np.ndarray:
    im = np.full((H, W, 3), 60, np.uint8)
    im[g, :] = (250, 200, 40)
    return im


def side_frame(g: int) -> np.ndarray:
    im = np.full((H, H, 3), 10, np.uint8)
    im[g, :] = 240
    return im


def depth_frame(g: int) -> np.ndarray:
    return (0.5 + 0.01 * g + 0.001 * np.arange(W, dtype=np.float32)[None, :].repeat(H, 0)).astype(np.float32)


def action(g: int) -> list[float]:
    return [float(g), -float(g), g / 8]


def bar_columns(frames: np.ndarray) -> list[int]:
    return [int(f.mean(axis=(0, 2)).argmax()) for f in frames]


def bar_rows(frames: np.ndarray) -> list[int]:
    return [int(f.mean(axis=(1, 2)).argmax()) for f in frames]


def starts(lengths) -> list[int]:
    return [sum(lengths[:i]) for i in range(len(lengths))]


# ---------------------------------------------------------------- writing the layouts


def tiff_bytes(depth: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(depth, mode="F").save(buf, format="TIFF")
    return buf.getvalue()


def quantize(depth_m: np.ndarray) -> np.ndarray:
    lo, hi, shift = DEPTH_Q["video.depth_min"], DEPTH_Q["video.depth_max"], DEPTH_Q["video.shift"]
    x = (np.log(depth_m + shift) - math.log(lo + shift)) / (math.log(hi + shift) - math.log(lo + shift))
    return np.clip(np.rint(x * 4095), 0, 4095).astype(np.uint16)


def encode_depth_video(codes: np.ndarray, path: Path) -> None:
    """12-bit codes -> lossless HEVC gray12le, the pixel format LeRobot 0.6 uses for depth."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(
        str(path),
        (codes.shape[2], codes.shape[1]),
        fps=FPS,
        codec="libx265",
        pix_fmt_in="gray12le",
        pix_fmt_out="gray12le",
        output_params=["-x265-params", "lossless=1:log-level=error", "-f", "mp4"],
        macro_block_size=1,
        ffmpeg_log_level="error",
    )
    writer.send(None)
    for c in codes:
        writer.send(np.ascontiguousarray(c))
    writer.close()


def write_video(frames: np.ndarray, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    encode_video(frames, path, FPS, crf=0)


def image_struct(rows: list[dict]) -> pa.Array:
    return pa.array(rows, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))


def video_feature(h: int, w: int, **info) -> dict:
    return {
        "dtype": "video",
        "shape": [h, w, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264",
            "video.pix_fmt": "yuv444p",
            "video.is_depth_map": False,
            "video.fps": FPS,
            "video.channels": 3,
            "has_audio": False,
            **info,
        },
    }


def scalar(dtype: str) -> dict:
    return {"dtype": dtype, "shape": [1], "names": None}


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))


def write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def frame_columns(lengths, tasks, first: int, episodes: range) -> dict:
    """The columns every LeRobot data file has, for `episodes` starting at global frame `first`."""
    ep = np.concatenate([np.full(lengths[e], e) for e in episodes])
    fi = np.concatenate([np.arange(lengths[e]) for e in episodes])
    g = np.arange(first, first + len(ep))
    flat = pa.array(np.array([action(int(k)) for k in g], np.float32).reshape(-1))
    return {
        "action": pa.FixedSizeListArray.from_arrays(flat, 3),
        "timestamp": pa.array(fi / FPS, pa.float32()),
        "frame_index": pa.array(fi, pa.int64()),
        "episode_index": pa.array(ep, pa.int64()),
        "index": pa.array(g, pa.int64()),
        "task_index": pa.array([tasks[e] for e in ep], pa.int64()),
    }


def write_hub_v30(root: Path, depth_video: bool = False) -> Path:
    """v3.0 as LeRobot writes it: concatenated data and video files, 3 cameras + depth, meta in 2 files."""
    n, first = len(V30_LENGTHS), starts(V30_LENGTHS)
    total = sum(V30_LENGTHS)
    data_files = [range(0, 2), range(2, 3)]  # episodes 0-1 share a data file, 2 starts the next
    wrist_files = [range(0, 2), range(2, 3)]
    depth_info = {"is_depth_map": True, "depth_unit": "m"}
    features = {
        TOP: video_feature(H, W),
        WRIST: video_feature(H, W),
        SIDE: {"dtype": "image", "shape": [H, H, 3], "names": ["height", "width", "channels"]},
        DEPTH: {"dtype": "image", "shape": [H, W, 1], "names": ["height", "width", "channels"], "info": depth_info},
        "action": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        "next.reward": scalar("float32"),
        "next.done": scalar("bool"),
        **{
            k: scalar(t)
            for k, t in (
                ("timestamp", "float32"),
                ("frame_index", "int64"),
                ("episode_index", "int64"),
                ("index", "int64"),
                ("task_index", "int64"),
            )
        },
    }
    if depth_video:
        features[DEPTH] = video_feature(H, W, **depth_info, **DEPTH_Q, **{"video.codec": "hevc"})
        features[DEPTH]["shape"] = [H, W, 1]
        features[DEPTH]["info"] |= {"video.pix_fmt": "gray12le", "video.is_depth_map": True, "video.channels": 1}

    for file_index, eps in enumerate(data_files):
        start = first[eps[0]]
        cols = frame_columns(V30_LENGTHS, V30_TASKS, start, eps)
        g = cols["index"].to_numpy()
        cols["next.reward"] = pa.array(np.zeros(len(g)), pa.float32())
        cols["next.done"] = pa.array(
            cols["frame_index"].to_numpy() == np.array([V30_LENGTHS[e] - 1 for e in cols["episode_index"].to_numpy()])
        )
        side = []
        for k, e, f in zip(g, cols["episode_index"].to_numpy(), cols["frame_index"].to_numpy(), strict=True):
            png = encode_png(side_frame(int(k)))
            if e == 1:  # frames left as files beside the parquet: bytes null, path relative to the root
                rel = f"images/{SIDE}/episode-{e:06d}/frame-{f:06d}.png"
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                (root / rel).write_bytes(png)
                side.append({"bytes": None, "path": rel})
            else:
                side.append({"bytes": png, "path": f"frame-{f:06d}.png"})
        cols[SIDE] = image_struct(side)
        if not depth_video:
            cols[DEPTH] = image_struct([{"bytes": tiff_bytes(depth_frame(int(k))), "path": None} for k in g])
        write_parquet(root / f"data/chunk-000/file-{file_index:03d}.parquet", pa.table(cols))

    write_video(np.stack([top_frame(k) for k in range(total)]), root / f"videos/{TOP}/chunk-000/file-000.mp4")
    for file_index, eps in enumerate(wrist_files):
        g = range(first[eps[0]], first[eps[-1]] + V30_LENGTHS[eps[-1]])
        write_video(np.stack([wrist_frame(k) for k in g]), root / f"videos/{WRIST}/chunk-000/file-{file_index:03d}.mp4")
    if depth_video:
        codes = quantize(np.stack([depth_frame(k) for k in range(total)]))
        encode_depth_video(codes, root / f"videos/{DEPTH}/chunk-000/file-000.mp4")

    rows = []
    for e in range(n):
        data_file = next(i for i, eps in enumerate(data_files) if e in eps)
        wrist_file = next(i for i, eps in enumerate(wrist_files) if e in eps)
        wrist_from = first[e] - first[wrist_files[wrist_file][0]]
        row = {
            "episode_index": e,
            "tasks": [TASKS[V30_TASKS[e]]],
            "length": V30_LENGTHS[e],
            "data/chunk_index": 0,
            "data/file_index": data_file,
            "dataset_from_index": first[e],
            "dataset_to_index": first[e] + V30_LENGTHS[e],
        }
        for key, file_index, frm in ((TOP, 0, first[e]), (WRIST, wrist_file, wrist_from)) + (
            ((DEPTH, 0, first[e]),) if depth_video else ()
        ):
            row |= {
                f"videos/{key}/chunk_index": 0,
                f"videos/{key}/file_index": file_index,
                f"videos/{key}/from_timestamp": frm / FPS,
                f"videos/{key}/to_timestamp": (frm + V30_LENGTHS[e]) / FPS,
            }
        row |= {
            "stats/action/mean": [0.0, 0.0, 0.0],
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": e // 2,
        }
        rows.append(row)
    write_parquet(root / "meta/episodes/chunk-000/file-000.parquet", pa.Table.from_pylist(rows[:2]))
    write_parquet(root / "meta/episodes/chunk-000/file-001.parquet", pa.Table.from_pylist(rows[2:]))
    write_parquet(root / "meta/tasks.parquet", pa.table({"task_index": pa.array([0, 1], pa.int64()), "task": TASKS}))
    write_json(root / "meta/stats.json", {"action": {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}})
    write_json(
        root / "meta/info.json",
        {
            "codebase_version": "v3.0",
            "robot_type": "so100",
            "total_episodes": n,
            "total_frames": total,
            "total_tasks": len(TASKS),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": FPS,
            "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features,
        },
    )
    return root


def write_hub_v21(root: Path) -> Path:
    """v2.1: one parquet and one mp4 per episode, JSON-lines episodes, tasks and per-episode stats."""
    n, first = len(V21_LENGTHS), starts(V21_LENGTHS)
    for e in range(n):
        cols = frame_columns(V21_LENGTHS, V21_TASKS, first[e], range(e, e + 1))
        g = cols["index"].to_numpy()
        cols["observation.state"] = pa.array([[float(k), 0.5] for k in g], pa.list_(pa.float32()))
        cols["next.success"] = pa.array(cols["frame_index"].to_numpy() == V21_LENGTHS[e] - 1)
        write_parquet(root / f"data/chunk-000/episode_{e:06d}.parquet", pa.table(cols))
        write_video(np.stack([top_frame(int(k)) for k in g]), root / f"videos/chunk-000/{TOP}/episode_{e:06d}.mp4")
    lines = lambda rows: "".join(json.dumps(r) + "\n" for r in rows)  # noqa: E731
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta/episodes.jsonl").write_text(
        lines({"episode_index": e, "tasks": [TASKS[V21_TASKS[e]]], "length": V21_LENGTHS[e]} for e in range(n))
    )
    (root / "meta/tasks.jsonl").write_text(lines({"task_index": i, "task": t} for i, t in enumerate(TASKS)))
    (root / "meta/episodes_stats.jsonl").write_text(
        lines({"episode_index": e, "stats": {"action": {"mean": [0.0, 0.0, 0.0]}}} for e in range(n))
    )
    features = {
        TOP: video_feature(H, W),
        "observation.state": {"dtype": "float32", "shape": [2], "names": None},
        "action": {"dtype": "float32", "shape": [3], "names": None},
        "next.success": scalar("bool"),
        **{
            k: scalar(t)
            for k, t in (
                ("timestamp", "float32"),
                ("frame_index", "int64"),
                ("episode_index", "int64"),
                ("index", "int64"),
                ("task_index", "int64"),
            )
        },
    }
    write_json(
        root / "meta/info.json",
        {
            "codebase_version": "v2.1",
            "robot_type": "koch",
            "total_episodes": n,
            "total_frames": sum(V21_LENGTHS),
            "total_tasks": len(TASKS),
            "total_videos": n,
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": FPS,
            "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features,
        },
    )
    return root


@pytest.fixture(scope="module")
def hub_v30(tmp_path_factory):
    return write_hub_v30(tmp_path_factory.mktemp("hub") / "v30")


@pytest.fixture(scope="module")
def hub_v21(tmp_path_factory):
    return write_hub_v21(tmp_path_factory.mktemp("hub") / "v21")


def copy(src: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(src, tmp_path / "bad"))


def edit_json(path: Path, **changes) -> None:
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def cli(capsys, *argv) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().out


# ---------------------------------------------------------------- v3.0


def test_v30_every_frame_in_order(hub_v30):
    ds = LeRobotDataset(hub_v30)
    assert ds.format == "LeRobot v3.0" and len(ds) == 3 and ds.num_frames == 22
    assert (ds.rgb_key, ds.depth_key) == (TOP, DEPTH)
    for e, (start, n) in enumerate(zip(starts(V30_LENGTHS), V30_LENGTHS, strict=True)):
        ep = ds.episode(e)
        g = list(range(start, start + n))
        assert bar_columns(ep.rgb) == g
        # H.264 4:4:4 at CRF 0: lossless up to RGB<->YUV rounding
        assert np.abs(ep.rgb.astype(int) - np.stack([top_frame(k) for k in g])).max() <= 2
        np.testing.assert_array_equal(ep.actions, np.array([action(k) for k in g], np.float32))
        np.testing.assert_array_equal(ep.depth, np.stack([depth_frame(k) for k in g]))
        assert ep.instruction == TASKS[V30_TASKS[e]] and ep.task == ep.instruction and ep.role == "demo"
        assert ep.states is None and ep.success is None and ep.index == e


def test_v30_camera_selection(hub_v30):
    wrist = LeRobotDataset(hub_v30, rgb_key=WRIST)
    for e, start in enumerate(starts(V30_LENGTHS)):  # episode 2 is in the camera's second file, from 0 s
        assert bar_rows(wrist.episode(e).rgb) == list(range(start, start + V30_LENGTHS[e]))
    side = open_dataset(hub_v30, rgb_key=SIDE)  # image camera; episode 1's frames are files named by `path`
    assert side.depth_key is None  # the depth map is the top camera's size, not this one's
    for e, start in enumerate(starts(V30_LENGTHS)):
        ep = side.episode(e)
        np.testing.assert_array_equal(ep.rgb, np.stack([side_frame(k) for k in range(start, start + len(ep))]))
    assert LeRobotDataset(hub_v30, depth_key="none").episode(1).depth is None

    with pytest.raises(DatasetError, match="rgb_key='observation.images.front' is not a camera feature") as err:
        LeRobotDataset(hub_v30, rgb_key="observation.images.front")
    assert f"(cameras: {TOP}, {WRIST}, {SIDE}, {DEPTH})" in str(err.value)
    with pytest.raises(DatasetError, match=f"depth_key='{WRIST}' is not flagged is_depth_map"):
        LeRobotDataset(hub_v30, depth_key=WRIST)
    with pytest.raises(DatasetError, match=rf"depth_key='{DEPTH}' is \(24, 32\) but rgb_key='{SIDE}' is \(24, 24\)"):
        LeRobotDataset(hub_v30, rgb_key=SIDE, depth_key=DEPTH)
    with pytest.raises(DatasetError, match=f"rgb_key='{DEPTH}' is a depth map"):
        LeRobotDataset(hub_v30, rgb_key=DEPTH)


def test_v30_validate_summary(hub_v30, capsys):
    summary, problems = validate_dataset(hub_v30)
    assert problems == []
    assert summary["format"] == "LeRobot v3.0" and summary["episodes"] == 3 and summary["frames"] == 22
    assert summary["instructions"] == 2 and summary["tasks"] == {TASKS[0]: 2, TASKS[1]: 1}
    assert summary["roles"] == {"demo": 3} and summary["modalities"]["state"] is None
    assert summary["modalities"]["depth"] == f"{DEPTH} (m)"
    code, out = cli(capsys, "validate", str(hub_v30))
    assert code == 0
    assert "LeRobot v3.0, 3 episodes, 22 frames (2.2 s at 10 fps), 2 tasks, 2 instructions" in out


def test_v30_damage_lists_every_problem(hub_v30, tmp_path, capsys):
    bad = copy(hub_v30, tmp_path)
    (bad / f"videos/{TOP}/chunk-000/file-000.mp4").unlink()
    (bad / f"videos/{WRIST}/chunk-000/file-001.mp4").unlink()
    edit_json(bad / "meta/info.json", total_frames=23, total_episodes=4)
    meta = bad / "meta/episodes/chunk-000/file-001.parquet"
    table = pq.read_table(meta)
    pq.write_table(
        table.set_column(
            table.column_names.index("dataset_from_index"), "dataset_from_index", pa.array([17], pa.int64())
        ),
        meta,
    )

    problems = LeRobotDataset(bad).check()  # all of them from the metadata, before any frame is decoded
    assert len(problems) == 6, problems
    code, out = cli(capsys, "validate", str(bad))
    assert code == 1
    for message in (
        "total_episodes=4 but meta/episodes has 3 rows",
        "total_frames=23 but episode lengths sum to 22",
        "episode 2: dataset_from/to_index do not span length 6",
        "episode 2: dataset_from_index=17, previous episode ends at 16",
        f"videos/{WRIST}/chunk-000/file-001.mp4: video file missing",
        f"videos/{TOP}/chunk-000/file-000.mp4: video file missing",
    ):
        assert message in out, message
    assert "6 problem(s)" in out  # each episode's failure to decode the top video is the same problem


def test_v30_index_gap_and_unknown_task(hub_v30, tmp_path):
    bad = copy(hub_v30, tmp_path)
    meta = bad / "meta/episodes/chunk-000/file-001.parquet"
    table = pq.read_table(meta)
    table = table.set_column(table.column_names.index("episode_index"), "episode_index", pa.array([4], pa.int64()))
    table = table.set_column(table.column_names.index("tasks"), "tasks", pa.array([["fly away"]]))
    pq.write_table(table, meta)
    problems = LeRobotDataset(bad).check()
    assert any("meta/episodes: episode_index is not 0..2 (missing 2, 3)" in p for p in problems), problems
    assert any("episode 4: task 'fly away' is not in tasks.parquet" in p for p in problems), problems


def test_v30_image_file_missing(hub_v30, tmp_path):
    bad = copy(hub_v30, tmp_path)
    (bad / f"images/{SIDE}/episode-000001/frame-000003.png").unlink()
    with pytest.raises(DatasetError, match=r"frame-000003\.png: image file missing \(.*episode 1 .* frame 3\)"):
        LeRobotDataset(bad, rgb_key=SIDE).episode(1)


def test_v30_depth_video(tmp_path):
    root = write_hub_v30(tmp_path / "dv", depth_video=True)
    ds = LeRobotDataset(root)
    assert ds.depth_key == DEPTH and ds.modalities()["depth"] == f"{DEPTH} (m, video)"
    for e, start in enumerate(starts(V30_LENGTHS)):
        ep = ds.episode(e, load_rgb=False)
        want = np.stack([depth_frame(k) for k in range(start, start + V30_LENGTHS[e])])
        assert np.abs(ep.depth - want).max() < 1e-3  # half a 12-bit log step at 1 m is 0.7 mm

    (root / f"videos/{DEPTH}/chunk-000/file-000.mp4").write_bytes(b"\0" * 200)
    with pytest.raises(DatasetError, match="cannot decode depth video .*depth_key='none'"):
        ds.episode(0)
    assert LeRobotDataset(root, depth_key="none").episode(0).depth is None


# ---------------------------------------------------------------- v2.1


def test_v21_reads_like_v30(hub_v21, capsys):
    ds = open_dataset(hub_v21)
    assert ds.format == "LeRobot v2.1" and len(ds) == 3 and ds.num_frames == 19 and ds.depth_key is None
    for e, start in enumerate(starts(V21_LENGTHS)):
        ep = ds.episode(e)
        g = list(range(start, start + V21_LENGTHS[e]))
        assert bar_columns(ep.rgb) == g
        np.testing.assert_array_equal(ep.actions, np.array([action(k) for k in g], np.float32))
        np.testing.assert_array_equal(ep.states, np.array([[k, 0.5] for k in g], np.float32))
        assert ep.success.tolist() == [False] * (len(g) - 1) + [True]
        assert ep.instruction == TASKS[V21_TASKS[e]] and ep.task == ep.instruction and ep.role == "demo"
    summary, problems = validate_dataset(hub_v21)
    assert problems == [] and summary["tasks"] == {TASKS[1]: 2, TASKS[0]: 1} and summary["instructions"] == 2
    code, out = cli(capsys, "validate", str(hub_v21))
    assert code == 0 and "LeRobot v2.1, 3 episodes, 19 frames" in out and "2 instructions" in out


def test_v21_damage_lists_every_problem(hub_v21, tmp_path, capsys):
    bad = copy(hub_v21, tmp_path)
    data = bad / "data/chunk-000/episode_000001.parquet"
    data.write_bytes(data.read_bytes()[:300])
    (bad / f"videos/chunk-000/{TOP}/episode_000002.mp4").unlink()
    edit_json(bad / "meta/info.json", total_frames=20, total_videos=4)
    stats = bad / "meta/episodes_stats.jsonl"
    stats.write_text("".join(stats.read_text().splitlines(keepends=True)[:2]))
    assert len(LeRobotDataset(bad).check()) == 4  # all but the truncated parquet, which takes reading
    code, out = cli(capsys, "validate", str(bad))
    assert code == 1 and "5 problem(s)" in out
    for message in (
        "total_frames=20 but episode lengths sum to 19",
        "total_videos=4 but 3 episodes x 1 video features = 3",
        "episodes_stats.jsonl: no stats for episode(s) 2",
        "episode_000001.parquet: unreadable parquet",
        f"{TOP}/episode_000002.mp4: video file missing",
    ):
        assert message in out, message


def test_v21_bad_jsonl_names_the_line(hub_v21, tmp_path):
    bad = copy(hub_v21, tmp_path)
    path = bad / "meta/episodes.jsonl"
    path.write_text(path.read_text().replace('"length": 8', '"lenght": 8'))
    with pytest.raises(DatasetError, match=r"episodes\.jsonl: row 2: field\(s\) length missing"):
        LeRobotDataset(bad)
