"""`unilact collect` for real, at tiny size: round trip, roles, workers, kill -9 and resume."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from unilact.config import CollectConfig
from unilact.data.lerobot import PARTIAL_MARKER, LeRobotDataset
from unilact.data.validate import validate_dataset
from unilact.errors import ConfigError, DatasetError
from unilact.sim.collect import collect, plan_slots, record_attempt
from unilact.sim.metaworld import TaskEnv

TINY = dict(
    tasks=["reach-v3", "drawer-close-v3"], episodes_per_task=2, resolution=32, max_steps=150, seen_tasks=["reach-v3"]
)


def tiny(**kw) -> CollectConfig:
    return CollectConfig(**{**TINY, **kw})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    summary = collect(tiny(action_noise_std=0.05), out, progress=False)
    return out, summary


def test_collect_writes_a_valid_dataset(dataset):
    out, summary = dataset
    assert summary["episodes"] == 4 and summary["requested"] == 4
    s, problems = validate_dataset(out)
    assert problems == []
    assert s["episodes"] == 4 and s["tasks"] == {"reach-v3": 2, "drawer-close-v3": 2}
    assert s["roles"] == {"demo": 1, "video": 3}  # reach is seen (half demo), drawer-close unseen
    ds = LeRobotDataset(out)
    for ep in ds:
        assert ep.success[-1] and ep.rgb.shape[1:] == (32, 32, 3) and ep.depth.shape[1:] == (32, 32)
        assert ep.actions.shape[1] == 4 and ep.states.shape[1] == 39
        assert np.abs(ep.actions).max() <= 1.0  # the executed (clipped) action, not the expert's raw output
        train = ds.extra["instructions"][ep.task]["train"]
        assert ep.instruction in train and ep.instruction not in ds.extra["instructions"][ep.task]["held_out"]


def test_saved_episode_matches_a_fresh_rerender(dataset):
    """Write -> read against the simulator itself: re-running the stored layout seed gives the
    same trajectory; RGB within the codec's 2/255, depth within 1 mm, actions and states exact."""
    out, _ = dataset
    ds = LeRobotDataset(out)
    ep = ds.episode(0)
    env = TaskEnv(ep.task, "workspace", 32)
    arrays, _ = record_attempt(env, tiny(action_noise_std=0.05), ep.meta["layout_seed"])
    env.close()
    n = len(ep)
    np.testing.assert_array_equal(ep.actions, arrays["actions"][:n])
    np.testing.assert_array_equal(ep.states, arrays["states"][:n])
    assert np.abs(ep.rgb.astype(int) - arrays["rgb"][:n].astype(int)).max() <= 2
    depth = arrays["depth"][:n]
    valid = depth <= 10.0
    assert np.abs(ep.depth[valid] - depth[valid]).max() <= 0.001
    assert (ep.depth[~valid] == 0).all()


def test_roles_follow_seen_split_and_per_task_override():
    slots = plan_slots(
        CollectConfig(
            tasks=["reach", "push", "door-open"],
            episodes_per_task=4,
            seen_tasks=["reach", "push"],
            demo_fraction=0.5,
            demo_fraction_by_task={"push": 1.0, "door-open": 0.25},
        )
    )
    roles = {t: [s.role for s in slots if s.task == t] for t in ("reach-v3", "push-v3", "door-open-v3")}
    assert roles["reach-v3"] == ["demo", "demo", "video", "video"]
    assert roles["push-v3"] == ["demo"] * 4
    assert roles["door-open-v3"] == ["demo", "video", "video", "video"]
    assert [s.index for s in slots] == list(range(12))


def test_complete_dataset_is_reused_or_refused(dataset):
    out, _ = dataset
    again = collect(tiny(action_noise_std=0.05, workers=2), out, progress=False)
    assert again["already_complete"] and again["episodes"] == 4
    before = sorted(p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file())
    with pytest.raises(ConfigError, match=r"collected differently.*action_noise_std"):
        collect(tiny(), out, progress=False)
    assert sorted(p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()) == before


def test_two_workers_give_the_same_dataset(dataset, tmp_path):
    out, _ = dataset
    collect(tiny(action_noise_std=0.05, workers=2), tmp_path / "w2", progress=False)
    a, b = LeRobotDataset(out), LeRobotDataset(tmp_path / "w2")
    for i in range(len(a)):
        ea, eb = a.episode(i, load_rgb=False), b.episode(i, load_rgb=False)
        assert ea.meta["layout_seed"] == eb.meta["layout_seed"]
        np.testing.assert_array_equal(ea.actions, eb.actions)


def _default_sigint() -> None:
    # A child inherits an *ignored* SIGINT, and Python then leaves it ignored: if anything earlier in
    # this pytest process set SIG_IGN, Ctrl-C would never reach the CLI. Give the child the default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cli(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "unilact.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
        **kw,
    )


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_interrupted_collection_is_resumable(tmp_path, sig, dataset):
    out = tmp_path / "ds"
    args = [
        "collect",
        "--out",
        str(out),
        "--quiet",
        "--tasks",
        "reach-v3,drawer-close-v3",
        "--episodes-per-task",
        "2",
        "--resolution",
        "32",
        "collect.max_steps=150",
        "collect.seen_tasks=[reach-v3]",
        "collect.action_noise_std=0.05",
        "collect.video_behaviour=expert",  # the reference fixture's (CollectConfig's default); the cpu preset plays
    ]
    proc = _cli(*args)
    deadline = time.time() + 120
    while not list((out / ".staging").glob("episode_*.json")) and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGINT:
        assert proc.returncode == 130 and "resumable" in err
    else:
        assert proc.returncode == -signal.SIGKILL
    assert (out / PARTIAL_MARKER).exists() and not (out / "meta/info.json").exists()
    with pytest.raises(DatasetError, match="incomplete collection"):
        LeRobotDataset(out)
    summary, problems = validate_dataset(out)
    assert summary is None and "--resume" in problems[0]

    # Without --resume nothing is touched; with it the same dataset as an uninterrupted run results.
    refused = _cli(*args)
    _, err = refused.communicate(timeout=60)
    assert refused.returncode == 2 and "add --resume" in err
    done = _cli(*args, "--resume")
    _, err = done.communicate(timeout=180)
    assert done.returncode == 0, err
    assert validate_dataset(out)[1] == []
    ref, got = LeRobotDataset(dataset[0]), LeRobotDataset(out)
    assert len(got) == len(ref) == 4
    for i in range(4):
        np.testing.assert_array_equal(got.episode(i, load_rgb=False).actions, ref.episode(i, load_rgb=False).actions)
    assert not list(out.rglob("*.tmp-*"))
