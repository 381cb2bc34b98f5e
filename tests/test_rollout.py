import json
import warnings

import numpy as np
import pytest

from unilact.data.media import decode_video
from unilact.errors import ConfigError, UnilactError
from unilact.eval import rollout
from unilact.eval.rollout import eval_seed, evaluate, wilson, write_eval_markdown
from unilact.sim import instructions
from unilact.sim.collect import layout_seed
from unilact.sim.metaworld import MT10, TaskEnv

warnings.filterwarnings("ignore", message="Constant", category=UserWarning)  # the experts' gains

RES = 32


class RecordingEnv(TaskEnv):
    """A TaskEnv that remembers its state and whether its episode is still running, so a test
    double can act as the scripted expert on exactly the envs `evaluate` is asking about."""

    live: list["RecordingEnv"] = []
    max_steps = 0

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.state, self.running, self.t = None, False, 0
        RecordingEnv.live.append(self)

    def reset(self, layout_seed):
        self.state, self.running, self.t = super().reset(layout_seed), True, 0
        return self.state

    def step(self, action):
        self.state, ok = super().step(action)
        self.t += 1
        self.running = not ok and self.t < RecordingEnv.max_steps
        return self.state, ok

    def close(self):
        RecordingEnv.live.remove(self)
        super().close()


class ExpertDouble:
    """Acts like a policy; returns `chunk` copies of the scripted expert's action from each env's state."""

    def __init__(self, chunk: int = 3):
        self.chunk, self.calls, self.resets = chunk, [], 0

    def reset(self):
        self.resets += 1

    def act(self, rgb, texts):
        envs = [e for e in RecordingEnv.live if e.running]
        assert len(envs) == len(rgb) == len(texts), "evaluate must send exactly the running episodes"
        self.calls.append((rgb.shape, rgb.dtype, list(texts)))
        actions = np.stack([e.expert_action(e.state) for e in envs])
        return np.repeat(actions[:, None], self.chunk, axis=1)


class ConstantPolicy:
    def __init__(self, chunk: int = 5, dim: int = 4, value: float = 0.0):
        self.chunk, self.dim, self.value, self.calls = chunk, dim, value, []

    def reset(self):
        pass

    def act(self, rgb, texts):
        self.calls.append((rgb.shape, rgb.dtype, list(texts)))
        return np.full((len(rgb), self.chunk, self.dim), self.value, np.float32)


@pytest.fixture
def expert_envs(monkeypatch):
    monkeypatch.setattr(rollout, "TaskEnv", RecordingEnv)

    def configure(max_steps):
        RecordingEnv.max_steps = max_steps

    yield configure
    assert not RecordingEnv.live, "evaluate left envs open"


def test_wilson_known_values():
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson(1, 20) == pytest.approx((0.0089, 0.2361), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="k=3, n=2"):
        wilson(3, 2)


def test_eval_seeds_are_disjoint_from_collection_seeds():
    for seed in (0, 1, 7):
        for task in MT10:
            train = {layout_seed(seed, task, k, attempt) for k in range(200) for attempt in range(5)}
            evals = [eval_seed(seed, task, i) for i in range(200)]
            assert len(set(evals)) == len(evals)
            assert train.isdisjoint(evals), (seed, task)
    assert eval_seed(0, "reach-v3", 3) == eval_seed(0, "reach-v3", 3)
    assert eval_seed(0, "reach-v3", 3) != eval_seed(1, "reach-v3", 3)


def test_expert_double_succeeds_on_reach(tmp_path, expert_envs):
    expert_envs(150)
    policy = ExpertDouble(chunk=3)
    out = tmp_path / "eval"
    result = evaluate(policy, ["reach"], out, episodes=2, max_steps=150, resolution=RES, progress=False)
    task = result["tasks"]["reach-v3"]
    assert task["successes"] == 2 and task["rate"] == 1.0
    assert task["ci95"] == pytest.approx(list(wilson(2, 2)))
    assert 0 < task["mean_steps"] < 150  # stopped at first success
    assert result["overall"] == 1.0 and result["pc_success"] == 100.0
    assert result["settings"]["execute"] == 3  # the whole chunk by default
    shape, dtype, texts = policy.calls[0]
    assert shape == (1, RES, RES, 3) and dtype == np.uint8
    assert texts == [instructions.training_instructions("reach-v3")[0]]
    assert policy.resets == 2
    # re-planning every 3 steps: ceil(steps / 3) calls per episode
    assert len(policy.calls) == sum(-(-ep["steps"] // 3) for ep in task["per_episode"])

    on_disk = json.loads((out / "eval.json").read_text())
    assert on_disk == json.loads(json.dumps(result))
    for key in ("seen", "unseen", "overall", "pc_success", "settings", "wall_s", "env_steps_per_s"):
        assert key in on_disk
    assert on_disk["unseen"] is None  # seen_tasks=None: every task counts as seen
    assert [ep["seed"] for ep in task["per_episode"]] == [eval_seed(0, "reach-v3", i) for i in range(2)]
    assert on_disk["env_steps"] == sum(ep["steps"] for ep in task["per_episode"])
    for i, ep in enumerate(task["per_episode"]):
        frames = decode_video(out / "videos" / f"reach-v3_{i}.mp4")
        assert frames.shape == (ep["steps"] + 1, RES, RES, 3)  # every step's frame + the last one
    assert (out / "success.png").stat().st_size > 1000
    assert not list(out.glob("*.tmp-*"))


def test_zero_policy_fails_and_replans_every_execute_steps(tmp_path):
    policy = ConstantPolicy(chunk=5)
    result = evaluate(
        policy,
        ["reach-v3", "drawer-close-v3"],
        tmp_path,
        episodes=2,
        seen_tasks=["reach-v3"],
        max_steps=9,
        execute=2,
        seed=3,
        videos_per_task=1,
        resolution=RES,
        progress=False,
    )
    reach, drawer = result["tasks"]["reach-v3"], result["tasks"]["drawer-close-v3"]
    assert reach["successes"] == 0 and reach["rate"] == 0.0 and reach["mean_steps"] == 9
    assert reach["ci95"] == pytest.approx([0.0, wilson(0, 2)[1]])
    assert reach["seen"] is True and drawer["seen"] is False
    assert result["seen"] == 0.0 and result["unseen"] == drawer["rate"]
    assert result["overall"] == pytest.approx((reach["rate"] + drawer["rate"]) / 2)
    assert len(policy.calls) == 2 * 2 * 5  # 2 tasks x 2 episodes x ceil(9 / 2) plans
    assert result["policy_calls"] == 20 and result["settings"]["execute"] == 2
    assert result["settings"]["seed"] == 3 and result["settings"]["max_steps"] == 9
    videos = sorted(p.name for p in (tmp_path / "videos").iterdir())
    assert videos == ["drawer-close-v3_0.mp4", "reach-v3_0.mp4"]
    assert (tmp_path / "success.png").exists()

    md = write_eval_markdown(result)
    assert "| reach-v3 | seen | 0/2 | 0.0% | [0.0%, 65.8%] |" in md
    assert f"| drawer-close-v3 | unseen | {drawer['successes']}/2 |" in md
    assert "overall" in md


def test_num_envs_2_matches_num_envs_1(tmp_path, expert_envs):
    expert_envs(40)
    runs = {}
    for n in (1, 2):
        policy = ExpertDouble(chunk=2)
        runs[n] = evaluate(
            policy,
            ["reach"],
            tmp_path / str(n),
            episodes=3,
            max_steps=40,
            num_envs=n,
            videos_per_task=0,
            resolution=RES,
            instructions="held_out",
            progress=False,
        )
        batch_sizes = {shape[0] for shape, _, _ in policy.calls}
        assert max(batch_sizes) == n  # vectorised: one call for the whole batch
    one, two = (runs[n]["tasks"]["reach-v3"]["per_episode"] for n in (1, 2))
    assert one == two
    held = instructions.held_out_instructions("reach-v3")
    assert [ep["instruction"] for ep in one] == [held[0], held[1], held[0]]
    assert runs[1]["env_steps"] == runs[2]["env_steps"]


def test_bad_arguments(tmp_path):
    with pytest.raises(ConfigError, match="execute=7 but the policy returns chunks of 5"):
        evaluate(
            ConstantPolicy(5),
            ["reach"],
            tmp_path,
            episodes=1,
            max_steps=3,
            execute=7,
            resolution=RES,
            videos_per_task=0,
            progress=False,
        )
    with pytest.raises(UnilactError, match=r"returned shape \(1, 5, 7\); expected \(1, k, 4\)"):
        evaluate(
            ConstantPolicy(5, dim=7),
            ["reach"],
            tmp_path,
            episodes=1,
            max_steps=3,
            resolution=RES,
            videos_per_task=0,
            progress=False,
        )
    with pytest.raises(UnilactError, match="non-finite"):
        evaluate(
            ConstantPolicy(5, value=np.nan),
            ["reach"],
            tmp_path,
            episodes=1,
            max_steps=3,
            resolution=RES,
            videos_per_task=0,
            progress=False,
        )
    with pytest.raises(ConfigError, match="max_steps=600 exceeds Meta-World's episode cap of 500"):
        evaluate(ConstantPolicy(), ["reach"], tmp_path, episodes=1, max_steps=600, resolution=RES, progress=False)
    with pytest.raises(ConfigError, match="unknown instructions mode 'heldout'"):
        evaluate(ConstantPolicy(), ["reach"], tmp_path, instructions="heldout", progress=False)
    for bad in ({"num_envs": 0}, {"episodes": 2.5}, {"execute": 0}, {"camera": "corner5"}):
        with pytest.raises(ConfigError, match=f"{next(iter(bad))}"):
            evaluate(ConstantPolicy(), ["reach"], tmp_path, progress=False, **bad)
    with pytest.raises(ConfigError, match="unknown Meta-World task"):
        evaluate(ConstantPolicy(), ["rech-v9"], tmp_path, progress=False)


def test_evaluation_acts_on_the_gpu_where_there_is_one(tmp_path, monkeypatch):
    """`unilact eval` loads the policy on CUDA when torch sees it (the paper preset's ViT-L takes
    seconds per call on a CPU), on the CPU otherwise."""
    import torch

    from unilact import pipeline
    from unilact.config import Config
    from unilact.policy import Policy

    class Loaded(Exception):
        pass

    devices = []

    def from_pretrained(run, device="cpu", decode=None):
        devices.append(device)
        raise Loaded

    monkeypatch.setattr(Policy, "from_pretrained", staticmethod(from_pretrained))
    for available in (True, False):
        monkeypatch.setattr(torch.cuda, "is_available", lambda available=available: available)
        with pytest.raises(Loaded):
            pipeline.evaluate_stage(tmp_path / "ft", tmp_path / "eval", Config())
    assert devices == ["cuda", "cpu"]
