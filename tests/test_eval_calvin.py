"""CALVIN long-horizon protocol (unilact.eval.calvin) against a fake env and task oracle."""

from __future__ import annotations

import json
import sys
from collections import Counter

import numpy as np
import pytest

from unilact.errors import UnilactError
from unilact.eval import calvin as C

N = 12  # chains per test run: 12 start states, 60 subtasks at most


class FakeEnv:
    """calvin_env's interface; info["t"] counts env steps, so the oracle can time successes."""

    def __init__(self):
        self.t = 0
        self.resets: list[tuple[np.ndarray, np.ndarray]] = []
        self.actions: list[np.ndarray] = []

    def _obs(self):
        rgb = np.full((200, 200, 3), self.t % 256, np.uint8)
        return {
            "rgb_obs": {"rgb_static": rgb, "rgb_gripper": np.zeros((84, 84, 3), np.uint8)},
            "depth_obs": {},
            "robot_obs": np.zeros(15),
            "scene_obs": np.zeros(24),
        }

    def reset(self, robot_obs=None, scene_obs=None):
        self.resets.append((robot_obs, scene_obs))
        return self._obs()

    def get_obs(self):
        return self._obs()

    def get_info(self):
        return {"t": self.t}

    def step(self, action):
        assert isinstance(action, np.ndarray) and action.dtype == np.float64 and action.shape == (7,)
        assert action[6] in (-1.0, 1.0) and np.all(np.abs(action[:6]) <= 1.0)
        action *= 0.02  # calvin_env scales the action in place: the evaluation must pass a fresh array
        self.actions.append(action)
        self.t += 1
        return self._obs(), 0, False, self.get_info()


class FakeOracle:
    """Task `x` is solved `after[x]` (default 3) steps into its subtask; tasks in `never` are never solved."""

    def __init__(self, after=None, never=()):
        self.after, self.never = after or {}, set(never)
        self.calls: list[set] = []

    def get_task_info_for_set(self, start_info, end_info, task_filter):
        self.calls.append(set(task_filter))
        (task,) = task_filter
        if task in self.never or end_info["t"] - start_info["t"] < self.after.get(task, 3):
            return set()
        return {task}


class FakePolicy:
    def __init__(self, chunk=4, action=None, interrupt_after=None):
        self.chunk, self.resets, self.acts, self.instructions = chunk, 0, 0, []
        self.action = np.array([0.5, -2.0, 0.1, 0.0, 0.0, 3.0, 0.3] if action is None else action, np.float32)
        self.interrupt_after = interrupt_after

    def reset(self):
        self.resets += 1

    def act(self, rgb, instruction):
        assert rgb.dtype == np.uint8 and rgb.shape == (200, 200, 3)
        self.acts += 1
        if self.interrupt_after is not None and self.acts > self.interrupt_after:
            raise KeyboardInterrupt
        self.instructions.append(instruction)
        return np.tile(self.action, (self.chunk, 1))


def run(tmp_path, policy=None, oracle=None, env=None, **kw):
    policy, oracle, env = policy or FakePolicy(), oracle or FakeOracle(), env or FakeEnv()
    kw.setdefault("num_chains", N)
    res = C.evaluate_calvin(policy, None, tmp_path, env=env, oracle=oracle, progress=False, **kw)
    return res, policy, oracle, env


# ---------------------------------------------------------------- chains


def test_official_first_chain():
    """The shuffled official list starts with the chain the spec names; found without generating all 1000."""
    order = np.random.RandomState(0).permutation(C.NUM_CHAINS)  # where shuffle(list) puts each item
    k = int(order[0])  # the unshuffled index that ends up first
    counts = np.cumsum(C.chains_per_state(C.NUM_CHAINS))
    s = int(np.searchsorted(counts, k, side="right"))
    offset = k - (counts[s - 1] if s else 0)
    chain = C.chains_for_state(C.initial_states()[s], offset + 1, s)[offset]
    assert chain == (
        "rotate_blue_block_right",
        "move_slider_right",
        "lift_red_block_slider",
        "place_in_slider",
        "turn_off_lightbulb",
    )


def test_chain_constraints():
    assert len(C.TASKS) == 34 and len(set(C.TASKS)) == 34
    states = C.initial_states()
    assert len(states) == 192 and all(s["grasped"] == 0 for s in states)
    chains = C.calvin_sequences(N)
    assert len(chains) == N and chains == C.calvin_sequences(N)  # deterministic
    assert len({tuple(s.items()) for s, _ in chains}) == N  # 12 chains -> 12 distinct start states
    for state, chain in chains:
        assert len(chain) == 5 and len({C.CATEGORY[t] for t in chain}) == 5
        for task in chain:
            state = C.apply_task(state, task)
            assert state is not None
    assert C.calvin_sequences(N, seed=1) != chains


def test_symbolic_rules():
    s = {
        "led": 0,
        "lightbulb": 1,
        "slider": "right",
        "drawer": "open",
        "red_block": "table",
        "blue_block": "table",
        "pink_block": "slider_left",
        "grasped": 0,
    }
    assert C.apply_task(s, "lift_pink_block_slider")["pink_block"] == "grasped"
    assert C.apply_task(s, "turn_on_lightbulb") is None
    held = C.apply_task(s, "lift_red_block_table")
    assert C.apply_task(held, "open_drawer") is None  # nothing but placing while a block is held
    assert C.apply_task(held, "stack_block")["blue_block"] == "stacked_bottom"
    assert C.apply_task(C.apply_task(s, "lift_pink_block_slider"), "stack_block") is None  # two ways: ambiguous
    assert not C.valid_chain(s, ("rotate_red_block_left", "push_blue_block_right"))  # one category


def test_initial_env_state():
    state = {
        "led": 1,
        "lightbulb": 0,
        "slider": "left",
        "drawer": "closed",
        "red_block": "table",
        "blue_block": "slider_right",
        "pink_block": "table",
        "grasped": 0,
    }
    robot, scene = C.initial_env_state(state)
    assert robot.shape == (15,) and scene.shape == (24,) and robot[-1] == 1.0
    assert scene[0] == 0.28 and scene[1] == 0 and scene[4] == 0 and scene[5] == 1
    np.testing.assert_allclose(scene[12:15], [7.03416330e-02, 9.24044687e-02, 4.60990009e-01])
    assert {round(scene[6], 3), round(scene[18], 3)} == {0.05, 0.23}  # the two table slots
    assert all(np.pi / 2 - np.pi / 8 <= scene[i] <= np.pi / 2 + np.pi / 8 for i in (11, 17, 23))
    np.testing.assert_array_equal(C.initial_env_state(state)[1], scene)  # same state, same scene


def test_fnv1_32_matches_pyhash():
    # pyhash's own test vectors for fnv1_32: b"test" and u"test" (hashed as UTF-16-LE)
    assert C.fnv1_32(b"test") == 3698262380
    assert C.fnv1_32("test".encode("utf-16-le")) == 3910690890


# ---------------------------------------------------------------- metrics, actions


def test_chain_metrics_by_hand():
    chains = [tuple(s) for s in ("abcde", "bacde", "acbde", "cabde")]
    m = C.chain_metrics([5, 0, 2, 3], chains)
    assert m["avg_seq_len"] == 2.5
    assert m["chain_sr"] == {1: 0.75, 2: 0.75, 3: 0.5, 4: 0.25, 5: 0.25}
    assert m["task_info"]["a"] == {"success": 3, "total": 3}  # chain 1 failed at b, before reaching a
    assert m["task_info"]["b"] == {"success": 2, "total": 4}  # chains 1 and 2 failed at b
    assert m["task_info"]["d"] == {"success": 1, "total": 2}
    assert m["task_info"]["e"] == {"success": 1, "total": 1}


def test_env_action():
    a = C.env_action(np.array([0.5, -2.0, 0.1, 0, 0, 3.0, 0.0], np.float32))
    assert a.dtype == np.float64 and a.tolist() == [0.5, -1.0, pytest.approx(0.1), 0, 0, 1.0, -1.0]
    assert C.env_action(np.r_[np.zeros(6), 0.2])[6] == 1.0
    with pytest.raises(UnilactError, match="7-dim"):
        C.env_action(np.zeros(6))
    with pytest.raises(UnilactError, match="not finite"):
        C.env_action(np.r_[np.nan, np.zeros(6)])


# ---------------------------------------------------------------- the loop


def test_all_succeed(tmp_path):
    res, policy, oracle, env = run(tmp_path)
    assert res["avg_seq_len"] == 5.0 and res["chain_sr"] == {i: 1.0 for i in range(1, 6)}
    assert res["results"] == [5] * N
    assert len(env.resets) == N  # env reset once per chain
    assert policy.resets == 5 * N  # policy reset at every subtask
    assert len(env.actions) == 3 * 5 * N  # each subtask ends at its first successful step
    assert sum(v["total"] for v in res["task_info"].values()) == 5 * N
    # instructions: calvin's validation sentence for each subtask, in chain order
    want = [C.INSTRUCTIONS[t] for chain in res["sequences"] for t in chain]
    assert policy.instructions == want
    for state, (_, scene) in zip([s for s, _ in C.calvin_sequences(N)], env.resets, strict=True):
        np.testing.assert_array_equal(scene, C.initial_env_state(state)[1])


def test_one_task_always_fails(tmp_path):
    chains = [c for _, c in C.calvin_sequences(N)]
    failing = Counter(t for c in chains for t in c).most_common(1)[0][0]
    res, policy, oracle, env = run(tmp_path, oracle=FakeOracle(never={failing}), ep_len=20)
    expected = [c.index(failing) if failing in c else 5 for c in chains]
    assert any(e < 5 for e in expected) and res["results"] == expected
    assert res["avg_seq_len"] == pytest.approx(sum(expected) / N)
    assert res["chain_sr"] == {i: sum(e >= i for e in expected) / N for i in range(1, 6)}
    assert res["task_info"][failing]["success"] == 0
    assert res["task_info"][failing]["total"] == sum(e < 5 for e in expected)
    attempted = sum(min(e + 1, 5) for e in expected)
    assert policy.resets == attempted
    assert len(env.actions) == 3 * sum(expected) + 20 * sum(e < 5 for e in expected)


def test_step_limit_and_replanning(tmp_path):
    never = set(C.TASKS)
    # chunk 4, execute 3, ep_len 10: 4 policy calls (3+3+3+1 steps), exactly 10 env steps per subtask
    res, policy, oracle, env = run(
        tmp_path, policy=FakePolicy(chunk=4), oracle=FakeOracle(never=never), ep_len=10, execute=3
    )
    assert res["avg_seq_len"] == 0.0 and res["chain_sr"][1] == 0.0
    assert len(env.actions) == 10 * N and policy.acts == 4 * N and policy.resets == N
    assert len(oracle.calls) == 10 * N and all(len(c) == 1 for c in oracle.calls)
    # default execute: the whole chunk; success at step 7 -> two policy calls of 4
    at7 = FakeOracle(after={t: 7 for t in C.TASKS})
    res, policy, oracle, env = run(tmp_path / "b", policy=FakePolicy(chunk=4), oracle=at7)
    assert res["avg_seq_len"] == 5.0 and len(env.actions) == 7 * 5 * N and policy.acts == 2 * 5 * N
    # success exactly at the limit counts; one step later does not
    res, *_ = run(tmp_path / "c", oracle=FakeOracle(after={t: 10 for t in C.TASKS}), ep_len=10)
    assert res["avg_seq_len"] == 5.0
    res, *_ = run(tmp_path / "d", oracle=FakeOracle(after={t: 11 for t in C.TASKS}), ep_len=10)
    assert res["avg_seq_len"] == 0.0


def test_actions_sent_to_env(tmp_path):
    _, _, _, env = run(tmp_path, num_chains=1)
    first = env.actions[0] / 0.02  # FakeEnv scaled it in place
    np.testing.assert_allclose(first, [0.5, -1.0, 0.1, 0.0, 0.0, 1.0, 1.0], rtol=1e-6)
    with pytest.raises(UnilactError, match=r"\(k, 7\)"):
        run(tmp_path / "bad", policy=FakePolicy(action=np.zeros(8)), num_chains=1)


def test_results_files(tmp_path):
    res, *_ = run(tmp_path, label="ep3", oracle=FakeOracle(never={"open_drawer", "turn_on_led"}))
    data = json.loads((tmp_path / "results.json").read_text())
    assert list(data) == ["ep3"]
    entry = data["ep3"]
    assert set(entry) == {"avg_seq_len", "chain_sr", "task_info"}
    assert entry["avg_seq_len"] == res["avg_seq_len"]
    assert entry["chain_sr"] == {str(i): res["chain_sr"][i] for i in range(1, 6)}
    assert all(set(v) == {"success", "total"} for v in entry["task_info"].values())
    md = (tmp_path / "results.md").read_text()
    assert "Avg. Len" in md and f"{res['avg_seq_len']:.3f}" in md
    # a second label is merged in, as calvin does; a rerun with the same label resumes from chains.jsonl
    run(tmp_path, label="ep4", resume=False)
    data = json.loads((tmp_path / "results.json").read_text())
    assert list(data) == ["ep3", "ep4"] and data["ep4"]["avg_seq_len"] == 5.0
    assert not list(tmp_path.glob("*.tmp-*"))


def test_resume(tmp_path):
    def oracle():
        return FakeOracle(never={"open_drawer"})

    whole, *_ = run(tmp_path / "whole", oracle=oracle(), ep_len=20)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", policy=FakePolicy(interrupt_after=30), oracle=oracle(), ep_len=20)
    progress = tmp_path / "cut" / C.CHAINS_FILE
    lines = progress.read_text().splitlines()
    finished = len(lines) - 1
    assert 0 < finished < N
    progress.write_text(progress.read_text() + '{"chain": 11, "seq')  # a line cut off mid-write
    res, policy, _, env = run(tmp_path / "cut", oracle=oracle(), ep_len=20)
    assert res["results"] == whole["results"] and res["avg_seq_len"] == whole["avg_seq_len"]
    assert len(env.resets) == N - finished  # only the unfinished chains ran again
    assert len(progress.read_text().splitlines()) == N + 1  # header + one line per chain, the cut line gone
    res, _, _, env = run(tmp_path / "cut", oracle=oracle(), ep_len=20)  # all done: nothing runs
    assert res["results"] == whole["results"] and not env.resets
    with pytest.raises(UnilactError, match="another configuration"):
        run(tmp_path / "cut", ep_len=100)
    # another checkpoint (same default label, other metadata) never resumes this one's chains
    first, other = FakePolicy(), FakePolicy()
    first.meta, other.meta = {"step": 7, "run": "a"}, {"step": 7, "run": "b"}
    res, *_ = run(tmp_path / "meta", policy=first, num_chains=2)
    assert res["label"] == "7"
    with pytest.raises(UnilactError, match="another configuration"):
        run(tmp_path / "meta", policy=other, num_chains=2)


def test_instructions_from_validation_split(tmp_path):
    lang = tmp_path / "data" / "validation" / "lang_annotations"
    lang.mkdir(parents=True)
    table = {"open_drawer": {"emb": np.zeros((2, 1, 384), np.float32), "ann": ["pull the drawer open", "x"]}}
    np.save(lang / "embeddings.npy", table, allow_pickle=True)
    got = C.load_instructions(tmp_path / "data")
    assert got["open_drawer"] == "pull the drawer open" and got["close_drawer"] == "close the drawer"


def test_missing_calvin_env(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "calvin_env", None)  # makes `import calvin_env...` fail
    hydra = tmp_path / "task_D_D" / "validation" / ".hydra"
    hydra.mkdir(parents=True)
    (hydra / "merged_config.yaml").write_text("env: {}\n")
    with pytest.raises(UnilactError, match="calvin_env is not installed") as e:
        C.evaluate_calvin(FakePolicy(), tmp_path / "task_D_D", tmp_path / "out", num_chains=1, progress=False)
    assert "pip install -e ." in str(e.value) and "git clone" in str(e.value)
    with pytest.raises(UnilactError, match="calvin_env is not installed"):  # a given env still needs the oracle
        C.evaluate_calvin(FakePolicy(), None, tmp_path / "out", num_chains=1, env=FakeEnv(), progress=False)
    with pytest.raises(UnilactError, match="merged_config.yaml"):
        C.evaluate_calvin(FakePolicy(), tmp_path / "nowhere", tmp_path / "out", num_chains=1, progress=False)


def test_builds_calvin_env_when_installed(tmp_path, monkeypatch):
    """With calvin_env importable: get_env(validation split, show_gui=False) and Tasks(the 34 definitions)."""
    import types

    made = {}

    class Tasks(FakeOracle):
        def __init__(self, tasks):
            super().__init__()
            made["tasks"] = dict(tasks)

    def get_env(split, show_gui=True):
        made["split"], made["gui"] = split, show_gui
        return FakeEnv()

    pkg = types.ModuleType("calvin_env")
    pkg.__file__ = str(tmp_path / "site" / "calvin_env" / "__init__.py")  # no conf/ beside it
    modules = {
        "calvin_env": pkg,
        "calvin_env.envs": types.ModuleType("calvin_env.envs"),
        "calvin_env.envs.tasks": types.ModuleType("calvin_env.envs.tasks"),
        "calvin_env.envs.play_table_env": types.ModuleType("calvin_env.envs.play_table_env"),
    }
    modules["calvin_env.envs.tasks"].Tasks = Tasks
    modules["calvin_env.envs.play_table_env"].get_env = get_env
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setattr("importlib.util.find_spec", lambda name, *a: None)  # no calvin_agent either
    split = tmp_path / "task_D_D" / "validation"
    (split / ".hydra").mkdir(parents=True)
    (split / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    res = C.evaluate_calvin(FakePolicy(), tmp_path / "task_D_D", tmp_path / "out", num_chains=2, progress=False)
    assert made["split"] == split and made["gui"] is False
    assert made["tasks"] == C.ORACLE_TASKS and res["avg_seq_len"] == 5.0
