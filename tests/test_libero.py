"""LIBERO evaluation against a fake suite (protocol, actions, frames, resume, eval.json), its config
file, and a LIBERO dataset in the LeRobot layout. The real simulator: test_libero_sim.py (slow)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fixtures.libero_layout import INSTRUCTIONS, MAIN, WRIST, action, pixel, state, write_libero_lerobot
from unilact.cli import main
from unilact.data.media import decode_video
from unilact.errors import ConfigError, UnilactError
from unilact.eval import libero as lb
from unilact.eval.libero import (
    MAX_STEPS,
    NOOP_ACTION,
    NUM_STEPS_WAIT,
    Episode,
    LiberoError,
    LiberoTask,
    evaluate_libero,
    run_episode,
    to_libero_action,
    upright,
)
from unilact.eval.rollout import wilson, write_eval_markdown

RES = 8
SUCCESS_AT = (0, 3, 7)  # policy step at which an episode succeeds (0: never), by (task + init) % 3


def frame_value(task_id: int, init: int, t: int) -> int:
    return (50 * task_id + 11 * init + t) % 256


class FakeEnv:
    """One task: frames encode (task, init state, env step); success after SUCCESS_AT policy steps."""

    def __init__(self, suite, task_id: int, camera: str, resolution: int):
        self.suite, self.task_id, self.camera, self.resolution = suite, task_id, camera, resolution
        self.actions: list[np.ndarray] = []

    def _frame(self) -> np.ndarray:
        return np.full((self.resolution, self.resolution, 3), frame_value(self.task_id, self.init, self.t), np.uint8)

    def reset(self, init_state):
        self.init, self.succeed_at, self.t = int(init_state[1]), int(init_state[0]), 0
        self.actions = []
        self.suite.resets.append((self.task_id, self.init))
        return self._frame()

    def step(self, a):
        a = np.asarray(a, np.float64)
        assert a.shape == (7,) and np.all(np.abs(a) <= 1)
        self.actions.append(a)
        self.t += 1
        acted = self.t - NUM_STEPS_WAIT
        return self._frame(), self.succeed_at > 0 and acted >= self.succeed_at

    def close(self):
        self.suite.closed += 1


class FakeSuite:
    def __init__(self, name="libero_spatial", n_tasks=3):
        self.name = name
        self.tasks = [LiberoTask(i, f"task_{i}_name", f"do thing number {i}") for i in range(n_tasks)]
        self.resets, self.closed, self.envs = [], 0, []

    def init_states(self, task_id):
        states = np.zeros((50, 4))
        states[:, 1] = np.arange(50)
        states[:, 0] = [SUCCESS_AT[(task_id + i) % 3] for i in range(50)]
        return states

    def make_env(self, task_id, camera, resolution):
        env = FakeEnv(self, task_id, camera, resolution)
        self.envs.append(env)
        return env


class FakePolicy:
    """Chunks of `chunk` actions: Δx = 0.5 + 0.01 * position in the chunk, gripper closed."""

    resolution = RES
    meta = {"stage": "finetune", "step": 3}

    def __init__(self, dim=4, chunk=5, interrupt_at=None):
        self.dim, self.chunk, self.interrupt_at = dim, chunk, interrupt_at
        self.calls, self.resets, self.frames = 0, 0, []

    def reset(self):
        self.resets += 1

    def act(self, rgb, instruction):
        self.calls += 1
        if self.interrupt_at is not None and self.calls >= self.interrupt_at:
            raise KeyboardInterrupt
        assert rgb.shape[0] == 1 and isinstance(instruction, list)
        self.frames.append(rgb[0].copy())
        out = np.zeros((1, self.chunk, self.dim), np.float32)
        out[0, :, 0] = 0.5 + 0.01 * np.arange(self.chunk)
        out[0, :, -1] = 1.0
        return out


def run(tmp_path, name="out", **kw):
    kw.setdefault("episodes", 4)
    suite = kw.pop("suite", None) or FakeSuite()
    policy = kw.pop("policy", None) or FakePolicy()
    res = evaluate_libero(policy, suite, tmp_path / name, progress=False, **kw)
    return res, suite, policy


# ---------------------------------------------------------------- actions and frames


def test_metaworld_actions_map_onto_libero_axes():
    # Meta-World +y (away from the Sawyer) is LIBERO +x (away from the Panda); +x (its right) is -y
    np.testing.assert_allclose(to_libero_action([0, 1, 0, -1]), [0.2, 0, 0, 0, 0, 0, -1])
    np.testing.assert_allclose(to_libero_action([1, 0, 0, 1]), [0, -0.2, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(to_libero_action([0, 0, -0.5, 1], arm_scale=1.0), [0, 0, -0.5, 0, 0, 0, 1])
    np.testing.assert_allclose(to_libero_action([0, 10, 0, 3]), [1, 0, 0, 0, 0, 0, 1])  # clipped
    assert to_libero_action([0, 0, 0, 1]).dtype == np.float64


def test_seven_dim_actions_pass_through():
    a = np.random.default_rng(0).uniform(-1, 1, 7)
    np.testing.assert_array_equal(to_libero_action(a), a)
    np.testing.assert_array_equal(to_libero_action([2, -3, 0, 0, 0, 0, 1]), [1, -1, 0, 0, 0, 0, 1])
    with pytest.raises(UnilactError, match="7-dim"):
        to_libero_action(np.zeros(6))


def test_upright_rotates_half_a_turn():
    raw = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    up = upright(raw)
    assert up.flags["C_CONTIGUOUS"] and up.shape == raw.shape
    np.testing.assert_array_equal(up[0, 0], raw[-1, -1])
    np.testing.assert_array_equal(up[1, 2], raw[0, 0])
    np.testing.assert_array_equal(upright(up), raw)


def test_protocol_constants_are_openpis():
    assert MAX_STEPS == {
        "libero_spatial": 220,
        "libero_object": 280,
        "libero_goal": 300,
        "libero_10": 520,
        "libero_90": 400,
    }
    assert NUM_STEPS_WAIT == 10 and NOOP_ACTION == (0, 0, 0, 0, 0, 0, -1) and lb.ENV_SEED == 7
    assert lb.NUM_INIT_STATES == 50 and lb.FPS == 20


@pytest.mark.parametrize("suite", ["libero_10", "libero_goal"])
def test_step_limit_defaults_to_the_suites(tmp_path, suite):
    res, _, _ = run(tmp_path, suite=FakeSuite(suite), tasks=[0], episodes=1)  # task 0, init 0: never succeeds
    assert res["settings"]["max_steps"] == MAX_STEPS[suite]
    assert res["tasks"]["task_0_name"]["per_episode"][0]["steps"] == MAX_STEPS[suite]


# ---------------------------------------------------------------- one episode


def test_episode_settles_then_acts_on_the_latest_frame():
    suite, policy = FakeSuite(), FakePolicy()
    env = suite.make_env(0, "agentview", RES)
    frames = []
    init = suite.init_states(0)[2]  # succeeds at policy step 7
    ep = run_episode(policy, env, init, Episode(0, 2, "do it"), max_steps=50, frames=frames)
    assert ep.success and ep.steps == 7 and policy.calls == 2 and policy.resets == 1
    for a in env.actions[:NUM_STEPS_WAIT]:
        np.testing.assert_array_equal(a, NOOP_ACTION)
    chunk = policy.act(np.zeros((1, RES, RES, 3), np.uint8), ["x"])[0]
    want = [to_libero_action(chunk[k % 5]) for k in range(7)]
    np.testing.assert_allclose(env.actions[NUM_STEPS_WAIT:], want)
    # the policy saw the frame after the settle steps, then the frame after 5 of its actions
    assert [f[0, 0, 0] for f in policy.frames[:2]] == [frame_value(0, 2, 10), frame_value(0, 2, 15)]
    assert len(frames) == 1 + NUM_STEPS_WAIT + 7 and frames[-1][0, 0, 0] == frame_value(0, 2, 17)


def test_episode_without_success_runs_to_the_limit_and_replans_every_execute():
    suite, policy = FakeSuite(), FakePolicy(dim=7)
    env = suite.make_env(0, "agentview", RES)
    ep = run_episode(policy, env, suite.init_states(0)[0], Episode(0, 0, "x"), max_steps=9, execute=2)
    assert not ep.success and ep.steps == 9 and policy.calls == math.ceil(9 / 2)
    np.testing.assert_allclose(env.actions[NUM_STEPS_WAIT][:2], [0.5, 0])  # 7 dims pass through unscaled
    with pytest.raises(ConfigError, match="execute=6"):
        run_episode(FakePolicy(), env, suite.init_states(0)[0], Episode(0, 0, "x"), max_steps=9, execute=6)


def test_bad_policy_output_is_an_error(tmp_path):
    policy = FakePolicy(dim=6)
    with pytest.raises(UnilactError, match=r"\(1, k, 7\)"):
        run(tmp_path, policy=policy, episodes=1)


# ---------------------------------------------------------------- eval.json


def test_eval_json_has_the_metaworld_layout(tmp_path):
    res, suite, _ = run(tmp_path, tasks="0,task_2_name", episodes=4, videos_per_task=1)
    assert list(res["tasks"]) == ["task_0_name", "task_2_name"] and suite.closed == 2
    assert json.loads((tmp_path / "out/eval.json").read_text()) == json.loads(json.dumps(res))
    for key in (
        "tasks",
        "seen",
        "unseen",
        "overall",
        "pc_success",
        "wall_s",
        "env_steps",
        "env_steps_per_s",
        "policy_calls",
        "policy_s",
        "settings",
        "videos",
    ):
        assert key in res, key
    rates = []
    for tid, name in ((0, "task_0_name"), (2, "task_2_name")):
        t = res["tasks"][name]
        wins = [SUCCESS_AT[(tid + i) % 3] > 0 for i in range(4)]
        assert t["task_id"] == tid and t["language"] == f"do thing number {tid}" and t["seen"] is True
        assert t["successes"] == sum(wins) and t["episodes"] == 4 and t["ci95"] == list(wilson(sum(wins), 4))
        assert [e["init_state"] for e in t["per_episode"]] == [0, 1, 2, 3]
        assert [e["success"] for e in t["per_episode"]] == wins
        rates.append(sum(wins) / 4)
    assert res["pc_success"] == pytest.approx(100 * np.mean(rates)) and res["unseen"] is None
    assert res["env_steps"] == sum(e["steps"] for t in res["tasks"].values() for e in t["per_episode"])
    assert res["timing"]["sim_steps_per_s"] > 0 and res["timing"]["env_create_s_mean"] >= 0
    md = write_eval_markdown(res)
    assert "task_0_name" in md and "10 no-op settle steps" in md and "≤ 220 policy steps" in md
    assert (tmp_path / "out/success.png").stat().st_size > 0
    assert res["videos"] == ["videos/task00_init00.mp4", "videos/task02_init00.mp4"]
    video = decode_video(tmp_path / "out/videos/task00_init00.mp4")
    steps = res["tasks"]["task_0_name"]["per_episode"][0]["steps"]
    assert video.shape == (1 + NUM_STEPS_WAIT + steps, RES, RES, 3)


def test_bad_arguments_are_config_errors(tmp_path):
    for kw, match in (
        (dict(episodes=51), "episodes"),
        (dict(camera="top"), "camera"),
        (dict(tasks="7"), "0..2"),
        (dict(tasks="task_1_nam"), "did you mean 'task_1_name'"),
        (dict(execute=0), "execute"),
    ):
        with pytest.raises(ConfigError, match=match):
            run(tmp_path, **kw)
    with pytest.raises(ConfigError, match="did you mean 'libero_goal'"):
        lb.check_suite("libero_gaol")


# ---------------------------------------------------------------- resume


def test_interrupted_run_resumes_and_matches_an_uninterrupted_one(tmp_path):
    whole, _, _ = run(tmp_path, "whole", episodes=3, max_steps=10)
    policy = FakePolicy(interrupt_at=6)  # task 0 takes 2 + 1 + 2 policy calls: dies in the 4th episode
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, "cut", episodes=3, max_steps=10, policy=policy)
    progress = tmp_path / "cut/episodes.jsonl"
    rows = progress.read_text().splitlines()
    assert len(rows) == 1 + 3 and json.loads(rows[0])["suite"] == "libero_spatial"
    with progress.open("a") as f:
        f.write('{"task_id": 1, "init_st')  # a line a kill cut off
    res, suite, _ = run(tmp_path, "cut", episodes=3, max_steps=10)
    done_before = {(json.loads(r)["task_id"], json.loads(r)["init_state"]) for r in rows[1:]}
    assert set(suite.resets) == {(t, i) for t in range(3) for i in range(3)} - done_before  # only the rest ran
    assert len(progress.read_text().splitlines()) == 1 + 9
    strip = ("wall_s", "env_steps_per_s", "policy_s", "timing")
    assert {k: v for k, v in res.items() if k not in strip} == {k: v for k, v in whole.items() if k not in strip}
    again, suite, _ = run(tmp_path, "cut", episodes=3, max_steps=10)  # nothing left to do
    assert suite.resets == [] and again["tasks"] == res["tasks"]


def test_resume_refuses_other_settings(tmp_path):
    run(tmp_path, episodes=2)
    with pytest.raises(ConfigError, match="max_steps"):
        run(tmp_path, episodes=2, max_steps=30)
    res, suite, _ = run(tmp_path, episodes=2, max_steps=30, resume=False)
    assert len(suite.resets) == 6 and res["settings"]["max_steps"] == 30
    more, suite, _ = run(tmp_path, episodes=3, max_steps=30)  # more init states: only the new ones run
    assert sorted(suite.resets) == [(0, 2), (1, 2), (2, 2)] and more["tasks"]["task_0_name"]["episodes"] == 3


# ---------------------------------------------------------------- installation and config


@pytest.fixture
def fake_install(tmp_path, monkeypatch):
    root = tmp_path / "site/libero/libero"
    root.mkdir(parents=True)
    monkeypatch.setattr(lb, "_package_root", lambda: root)
    monkeypatch.setattr(lb, "default_config_dir", lambda: tmp_path / "cfg")
    monkeypatch.delenv("LIBERO_CONFIG_PATH", raising=False)
    return root


def test_config_file_is_written_before_libero_is_imported(fake_install, tmp_path, monkeypatch):
    import os

    import yaml

    path = lb.ensure_libero_config()
    assert path == tmp_path / "cfg/config.yaml" and os.environ["LIBERO_CONFIG_PATH"] == str(tmp_path / "cfg")
    config = yaml.safe_load(path.read_text())
    assert config == {
        "benchmark_root": str(fake_install),
        "bddl_files": str(fake_install / "bddl_files"),
        "init_states": str(fake_install / "init_files"),
        "assets": str(fake_install / "assets"),
        "datasets": str(fake_install.parent / "datasets"),
    }
    path.write_text(yaml.safe_dump({**config, "datasets": "/elsewhere"}))  # a user's complete file is kept
    assert yaml.safe_load(lb.ensure_libero_config().read_text())["datasets"] == "/elsewhere"
    path.write_text(yaml.safe_dump({"assets": "/x"}))  # an incomplete one is rewritten
    assert yaml.safe_load(lb.ensure_libero_config().read_text()) == config
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "mine"))
    assert lb.ensure_libero_config() == tmp_path / "mine/config.yaml"


def test_missing_assets_name_the_file_and_the_install_command(fake_install):
    with pytest.raises(LiberoError, match=r"libero_floor_base_style.xml.*make libero"):
        lb.check_install()


def test_missing_libero_says_how_to_install(monkeypatch, capsys):
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(LiberoError, match=r"not installed.*make libero.*UNILACT_EXTRAS=libero"):
        lb.SimSuite("libero_spatial")
    assert main(["eval-libero", "--policy", "nowhere", "--suite", "libero_nope"]) == 2
    assert "unknown LIBERO suite 'libero_nope'" in capsys.readouterr().err


# ---------------------------------------------------------------- a LIBERO dataset in the LeRobot layout


@pytest.mark.parametrize("wrist_first", [False, True])
def test_libero_lerobot_dataset_reads_through_open_dataset(tmp_path, wrist_first):
    from unilact.data.sources import open_dataset
    from unilact.data.validate import validate_dataset

    root = write_libero_lerobot(tmp_path / "libero", lengths=(6, 9, 5), tasks=(0, 1, 0), wrist_first=wrist_first)
    ds = open_dataset(root)
    assert ds.rgb_key == MAIN and ds.depth_key is None and len(ds) == 3
    assert ds.tasks == {0: INSTRUCTIONS[0], 1: INSTRUCTIONS[1]}
    ep = ds.episode(1)
    assert ep.instruction == INSTRUCTIONS[1] and ep.fps == 10 and ep.depth is None
    assert ep.rgb.shape == (9, 16, 16, 3) and ep.states.shape == (9, 8) and ep.actions.shape == (9, 7)
    assert [int(f[0, 0, 0]) for f in ep.rgb] == [pixel(MAIN, 1, f) for f in range(9)]
    np.testing.assert_array_equal(ep.states, [state(1, f) for f in range(9)])
    np.testing.assert_array_equal(ep.actions, [action(1, f) for f in range(9)])
    wrist = open_dataset(root, rgb_key=WRIST).episode(2)
    assert [int(f[0, 0, 0]) for f in wrist.rgb] == [pixel(WRIST, 2, f) for f in range(5)]
    summary, problems = validate_dataset(root)
    assert problems == [] and summary is not None


def test_libero_dataset_trains_from_the_cache(tmp_path):
    from unilact.config import DataConfig
    from unilact.data.cache import build_cache

    root = write_libero_lerobot(tmp_path / "libero")
    cache = build_cache(root, tmp_path / "cache", DataConfig(resolution=16), progress=False)
    assert cache.actions.shape == (20, 7) and cache.rgb.shape == (20, 16, 16, 3)
    assert [e["instruction"] for e in cache.episodes] == [INSTRUCTIONS[0], INSTRUCTIONS[1], INSTRUCTIONS[0]]
    assert int(cache.rgb[6, 0, 0, 0]) == pixel(MAIN, 1, 0)
