"""The CALVIN long-horizon benchmark (docs/reference/calvin.md): 5-task instruction chains, Avg. Len.

    from unilact.eval.calvin import evaluate_calvin
    res = evaluate_calvin(Policy.from_pretrained("runs/finetune"), "task_ABC_D", "runs/finetune/calvin")
    res["avg_seq_len"], res["chain_sr"]          # e.g. 2.86, {1: 0.93, 2: 0.75, ..., 5: 0.38}

The protocol of calvin's `evaluate_policy.py`, reimplemented:
- `calvin_sequences(1000)`: the evaluation chains. The official list is not a file that ships with
  calvin: `get_sequences` generates it, deterministically, and this is a reimplementation of that
  generator with the same constraints and the same RNG draws (so `seed=0` gives the official chains,
  starting rotate_blue_block_right -> move_slider_right -> ...). Every chain starts from one of 192
  symbolic scene states (blocks on table / in the slider, drawer, slider, lights); its 5 tasks are
  distinct, from distinct categories, and each is applicable in exactly one way to the symbolic state
  the previous ones leave.
- `initial_env_state`: the symbolic start state as robot_obs (15) / scene_obs (24), as calvin builds it
  (the table slots and block yaw are drawn from a seed that hashes the state, FNV-1 32 as pyhash).
- per chain the env is reset once to that state; per subtask the policy is reset, the subtask's
  validation instruction is the language input, up to `ep_len` (360) steps are run and the task oracle
  compares the env info of the subtask's start with the current one after every step; success ends
  the subtask early, the first failure ends the chain.
- metrics: Avg. Len = mean number of consecutive successes, chain_sr[i] = share of chains with at least
  i successes, task_info[task] = {success, total} over attempted subtasks; `results.json` is
  {label: {"avg_seq_len", "chain_sr", "task_info"}} merged with the file's earlier labels, as calvin
  writes it (label: the checkpoint, calvin's "epoch").

Observations: the static camera frame obs["rgb_obs"]["rgb_static"] (200x200x3 uint8) goes to
`policy.act`. Actions: the policy's chunk of 7-dim relative actions (Δpos 3, Δeuler 3 scaled to [-1, 1]
as CALVIN's rel_actions, gripper), re-planned every `execute` steps; each is sent as calvin_env expects
a relative action: float64, arm clipped to [-1, 1] (the range of rel_actions), gripper exactly ±1
(threshold at 0).

Progress is appended to `chains.jsonl` in `out` after every chain, so an interrupted run resumes where
it stopped (same configuration only).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from unilact.data.calvin import load_pickled_dict
from unilact.errors import DatasetError, UnilactError
from unilact.eval.progress import read_progress, rewrite_progress

log = logging.getLogger(__name__)

NUM_CHAINS = 1000
EP_LEN = 360
CHAIN_LEN = 5
CHAINS_FILE = "chains.jsonl"
PROTOCOL = "calvin-long-horizon-v1"
INSTALL_HINT = (
    "calvin_env is not installed; the CALVIN evaluation drives its pybullet simulator. Install it from git "
    "(it is not on PyPI; the PyPI package 'calvin' is unrelated):\n"
    "  git clone --recursive https://github.com/mees/calvin_env.git\n"
    "  cd calvin_env/tacto && pip install -e . && cd .. && pip install -e .\n"
    "(its requirements: pybullet hydra-core omegaconf gym numpy-quaternion numba opencv-python scipy pandas "
    "gitpython cloudpickle matplotlib)"
)

# ---------------------------------------------------------------- the 34 tasks

COLOURS = ("red", "blue", "pink")
_SIDES = ("right", "left")
_SLIDER = ("slider_right", "slider_left")
STATE_KEYS = ("led", "lightbulb", "slider", "drawer", "red_block", "blue_block", "pink_block", "grasped")

# calvin's task order (it fixes which task an RNG draw picks) and its categories: a chain never holds
# two tasks of one category (e.g. rotate and push are one category, the three lifts from the slider another).
TASKS: tuple[str, ...] = (
    *(f"{verb}_{c}_block_{d}" for verb in ("rotate", "push") for c in COLOURS for d in _SIDES),
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    *(f"lift_{c}_block_{where}" for c in COLOURS for where in ("table", "slider", "drawer")),
    "place_in_slider",
    "place_in_drawer",
    "stack_block",
    "unstack_block",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
    "turn_on_led",
    "turn_off_led",
    "push_into_drawer",
)
CATEGORY: dict[str, int] = {
    **{t: 1 for t in TASKS if t.startswith(("rotate_", "push_")) and t != "push_into_drawer"},
    "move_slider_left": 2,
    "move_slider_right": 2,
    "open_drawer": 3,
    "close_drawer": 3,
    **{f"lift_{c}_block_{w}": k for c in COLOURS for w, k in (("table", 4), ("slider", 5), ("drawer", 6))},
    "place_in_slider": 7,
    "place_in_drawer": 7,
    **{t: 8 for t in ("turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led")},
    "push_into_drawer": 9,
    "stack_block": 10,
    "unstack_block": 11,
}

# The first instruction of each task in calvin's validation annotations (conf/annotations/
# new_playtable_validation.yaml; the same sentence is ann[0] of validation/lang_annotations/embeddings.npy).
INSTRUCTIONS: dict[str, str] = {
    **{
        f"{verb}_{c}_block_{d}": f"{verb} the {c} block to the {d}"
        for verb in ("rotate", "push")
        for c in COLOURS
        for d in _SIDES
    },
    "move_slider_left": "slide the door to the left",
    "move_slider_right": "slide the door to the right",
    "open_drawer": "open the drawer",
    "close_drawer": "close the drawer",
    **{f"lift_{c}_block_table": f"pick up the {c} block" for c in COLOURS},
    **{f"lift_{c}_block_slider": f"pick up the {c} block in the sliding cabinet" for c in COLOURS},
    **{f"lift_{c}_block_drawer": f"grasp the {c} block in the drawer" for c in COLOURS},
    "place_in_slider": "put the block in the sliding cabinet",
    "place_in_drawer": "put the block in the drawer",
    "push_into_drawer": "push the block into the drawer",
    "stack_block": "stack the blocks",
    "unstack_block": "unstack the blocks",
    "turn_on_lightbulb": "turn on the light bulb",
    "turn_off_lightbulb": "turn off the light bulb",
    "turn_on_led": "turn on the led light",
    "turn_off_led": "turn off the led light",
}

# The oracle's success tests: calvin_env.envs.tasks.Tasks method + arguments per task, as calvin's
# conf/callbacks/rollout/tasks/new_playtable_tasks.yaml defines them (used when no copy of that file is installed).
ORACLE_TASKS: dict[str, list] = {
    **{
        f"rotate_{c}_block_{d}": ["rotate_object", f"block_{c}", -60 if d == "right" else 60]
        for c in COLOURS
        for d in _SIDES
    },
    **{
        f"push_{c}_block_{d}": ["push_object", f"block_{c}", 0.1 if d == "right" else -0.1, 0]
        for c in COLOURS
        for d in _SIDES
    },
    "move_slider_left": ["move_door_rel", "base__slide", 0.15],
    "move_slider_right": ["move_door_rel", "base__slide", -0.15],
    "open_drawer": ["move_door_rel", "base__drawer", 0.12],
    "close_drawer": ["move_door_rel", "base__drawer", -0.12],
    **{
        f"lift_{c}_block_{w}": ["lift_object", f"block_{c}", z, "table", link]
        for c in COLOURS
        for w, z, link in (
            ("table", 0.05, "base_link"),
            ("slider", 0.03, "plank_link"),
            ("drawer", 0.05, "drawer_link"),
        )
    },
    "place_in_slider": ["place_object", "table", "plank_link"],
    "place_in_drawer": ["place_object", "table", "drawer_link"],
    "stack_block": ["stack_objects"],
    "unstack_block": ["unstack_objects"],
    "turn_on_lightbulb": ["toggle_light", "lightbulb", 0, 1],
    "turn_off_lightbulb": ["toggle_light", "lightbulb", 1, 0],
    "turn_on_led": ["toggle_light", "led", 0, 1],
    "turn_off_led": ["toggle_light", "led", 1, 0],
    "push_into_drawer": [
        "push_object_into",
        [f"block_{c}" for c in COLOURS],
        "table",
        "base_link",
        "table",
        "drawer_link",
    ],
}


def _rules() -> dict[str, list[tuple[dict, dict]]]:
    """Symbolic task model: per task the (precondition, effect) pairs; a precondition maps a state key to
    the tuple of values it allows. calvin counts a task as applicable only if exactly one pair matches."""
    free, held = {"grasped": (0,)}, {"grasped": (1,)}
    rules: dict[str, list[tuple[dict, dict]]] = {}
    for c in COLOURS:
        b = f"{c}_block"
        others = [f"{o}_block" for o in COLOURS if o != c]
        for d in _SIDES:
            rules[f"rotate_{b}_{d}"] = rules[f"push_{b}_{d}"] = [({b: ("table",), **free}, {})]
        rules[f"lift_{b}_table"] = [({b: ("table",), **free}, {b: "grasped", "grasped": 1})]
        # a block on the slider's left half is reachable with the door slid right, and vice versa
        rules[f"lift_{b}_slider"] = [
            ({b: (f"slider_{side}",), "slider": (door,), **free}, {b: "grasped", "grasped": 1})
            for side, door in (("left", "right"), ("right", "left"))
        ]
        rules[f"lift_{b}_drawer"] = [({b: ("drawer",), "drawer": ("open",), **free}, {b: "grasped", "grasped": 1})]
        rules.setdefault("place_in_slider", []).extend(
            ({b: ("grasped",), "slider": (side,), **held}, {b: f"slider_{side}", "grasped": 0}) for side in _SIDES
        )
        rules.setdefault("place_in_drawer", []).append(
            ({b: ("grasped",), "drawer": ("open",), **held}, {b: "drawer", "grasped": 0})
        )
        rules.setdefault("stack_block", []).extend(
            ({b: ("grasped",), o: ("table",), **held}, {b: "stacked_top", o: "stacked_bottom", "grasped": 0})
            for o in others
        )
        rules.setdefault("unstack_block", []).extend(
            ({b: ("stacked_top",), o: ("stacked_bottom",), **free}, {b: "table", o: "table"}) for o in others
        )
        rules.setdefault("push_into_drawer", []).append(
            ({b: ("table",), **{o: _SLIDER for o in others}, "drawer": ("open",), **free}, {b: "drawer"})
        )
    for name, key, before, after in (
        ("move_slider_left", "slider", "right", "left"),
        ("move_slider_right", "slider", "left", "right"),
        ("open_drawer", "drawer", "closed", "open"),
        ("close_drawer", "drawer", "open", "closed"),
        ("turn_on_lightbulb", "lightbulb", 0, 1),
        ("turn_off_lightbulb", "lightbulb", 1, 0),
        ("turn_on_led", "led", 0, 1),
        ("turn_off_led", "led", 1, 0),
    ):
        rules[name] = [({key: (before,), **free}, {key: after})]
    assert set(rules) == set(TASKS) == set(CATEGORY) == set(INSTRUCTIONS) == set(ORACLE_TASKS)
    return rules


RULES = _rules()


def apply_task(state: Mapping, task: str) -> dict | None:
    """The symbolic state after `task`, or None if it is not applicable in exactly one way."""
    hits = [eff for pre, eff in RULES[task] if all(state[k] in allowed for k, allowed in pre.items())]
    return {**state, **hits[0]} if len(hits) == 1 else None


def valid_chain(state: Mapping, chain: Sequence[str]) -> bool:
    """True if each task applies (in exactly one way) after the previous ones and no category repeats."""
    if len({CATEGORY[t] for t in chain}) != len(chain):
        return False
    for task in chain:
        state = apply_task(state, task)
        if state is None:
            return False
    return True


def initial_states() -> list[dict]:
    """calvin's 192 symbolic start states, in its order: nothing grasped, 1-2 blocks on the table, the
    others in the sliding cabinet (at most one per side)."""
    values = {
        "led": (0, 1),
        "lightbulb": (0, 1),
        "slider": _SIDES,
        "drawer": ("closed", "open"),
        **{f"{c}_block": ("table", *_SLIDER) for c in COLOURS},
        "grasped": (0,),
    }
    out = []
    for combo in itertools.product(*(values[k] for k in STATE_KEYS)):
        blocks = combo[4:7]
        if blocks.count("table") in (1, 2) and all(blocks.count(s) < 2 for s in _SLIDER):
            out.append(dict(zip(STATE_KEYS, combo, strict=True)))
    return out


_CATEGORY_IDS = [CATEGORY[t] for t in TASKS]
_CHAIN_CACHE: dict[tuple[int, int], list] = {}


def chains_for_state(state: Mapping, n: int, rng_seed: int) -> list[tuple[str, ...]]:
    """The first n chains a RandomState(rng_seed) draws for one start state: 5 distinct tasks per draw
    (np.random.choice(34, 5, replace=False)), kept if `valid_chain` accepts them.

    The draw is done as choice does it internally (legacy choice without replacement is
    permutation(34)[:5], i.e. shuffle of arange(34)), ~4x faster: acceptance is rare (~1e-4 for some
    states), so the official 1000 chains take millions of draws."""
    rng = np.random.RandomState(rng_seed)
    base = np.arange(len(TASKS))
    perm = base.copy()
    out: list[tuple[str, ...]] = []
    while len(out) < n:
        perm[:] = base
        rng.shuffle(perm)
        idx = perm[:CHAIN_LEN].tolist()
        if len({_CATEGORY_IDS[j] for j in idx}) < CHAIN_LEN:
            continue
        chain = tuple(TASKS[j] for j in idx)
        if valid_chain(state, chain):
            out.append(chain)
    return out


def chains_per_state(num_chains: int) -> list[int]:
    """How many chains each of the 192 start states gets (np.array_split of range(num_chains))."""
    return [len(part) for part in np.array_split(np.arange(num_chains), len(initial_states()))]


def calvin_sequences(num_chains: int = NUM_CHAINS, seed: int = 0) -> list[tuple[dict, tuple[str, ...]]]:
    """-> [(initial symbolic state, 5 task names)] * num_chains, as calvin's `get_sequences(num_chains)`.

    The chains are spread evenly over the 192 start states (np.array_split); start state i takes the
    first `chains_for_state(state, n_i, i)`, and the whole list is shuffled with RandomState(0). `seed`
    shifts both (state i uses seed * 192 + i, the shuffle `seed`): 0 is the official list; other values
    give other chains under the same constraints. Note num_chains=10 is not the first 10 of the 1000
    (like calvin's, it spreads 10 chains over the first 10 start states). Cached per process; the
    official 1000 take about 15-60 s of CPU once."""
    key = (num_chains, seed)
    if key not in _CHAIN_CACHE:
        if num_chains < 1:
            raise UnilactError(f"num_chains must be >= 1, got {num_chains}")
        states = initial_states()
        chains: list[tuple[dict, tuple[str, ...]]] = []
        for i, (state, n) in enumerate(zip(states, chains_per_state(num_chains), strict=True)):
            chains += [(state, c) for c in chains_for_state(state, n, seed * len(states) + i)]
        np.random.RandomState(seed).shuffle(chains)
        _CHAIN_CACHE[key] = chains
    return [(dict(s), c) for s, c in _CHAIN_CACHE[key]]


# ---------------------------------------------------------------- symbolic state -> simulator state

_ROBOT_START = (
    0.02586889,
    -0.2313129,
    0.5712808,
    3.09045411,
    -0.02908596,
    1.50013585,
    0.07999963,
    -1.21779124,
    1.03987629,
    2.11978254,
    -2.34205014,
    -0.87015899,
    1.64119093,
    0.55344928,
    1.0,
)
_BLOCK_TABLE = ((5.00000896e-02, -1.20000177e-01, 4.59990009e-01), (2.29995412e-01, -1.19995140e-01, 4.59990010e-01))
_BLOCK_SLIDER = {
    "slider_left": (-2.40851662e-01, 9.24044687e-02, 4.60990009e-01),
    "slider_right": (7.03416330e-02, 9.24044687e-02, 4.60990009e-01),
}
_YAW_RANGE = (math.pi / 2 - math.pi / 8, math.pi / 2 + math.pi / 8)


def fnv1_32(data: bytes, h: int = 0) -> int:
    """32-bit FNV-1 (multiply, then xor each byte) from `h`; pyhash.fnv1_32() starts from 0."""
    for byte in data:
        h = ((h * 0x01000193) & 0xFFFFFFFF) ^ byte
    return h


def initial_env_state(state: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """-> (robot_obs (15,), scene_obs (24,)) for `env.reset`, as calvin's get_env_state_for_initial_condition.

    The robot starts in one fixed pose. The two table slots are shuffled and the three block yaws drawn
    from [pi/2 - pi/8, pi/2 + pi/8] by a RandomState seeded with pyhash's fnv1_32 of
    str(state.values()) (a Python str: hashed as UTF-16-LE), so each start state always looks the same."""
    values = {k: state[k] for k in STATE_KEYS}
    rng = np.random.RandomState(fnv1_32(str(values.values()).encode("utf-16-le")))
    table = [np.array(p) for p in _BLOCK_TABLE]
    rng.shuffle(table)
    scene = np.zeros(24)
    scene[0] = 0.28 if values["slider"] == "left" else 0.0
    scene[1] = 0.22 if values["drawer"] == "open" else 0.0
    scene[3] = 0.088 if values["lightbulb"] == 1 else 0.0
    scene[4], scene[5] = values["lightbulb"], values["led"]
    # the first block on the table takes slot 0, a second one slot 1 (pink always 1: it is last)
    slot = {"red_block": 0, "blue_block": 1 if values["red_block"] == "table" else 0, "pink_block": 1}
    for k, b in enumerate(("red_block", "blue_block", "pink_block")):
        where = values[b]
        scene[6 + 6 * k : 9 + 6 * k] = _BLOCK_SLIDER[where] if where in _BLOCK_SLIDER else table[slot[b]]
        scene[11 + 6 * k] = rng.uniform(*_YAW_RANGE)
    return np.array(_ROBOT_START), scene


# ---------------------------------------------------------------- env / oracle interfaces


@runtime_checkable
class CalvinEnv(Protocol):
    """What the evaluation needs of calvin_env's PlayTableSimEnv (old gym API)."""

    def reset(self, robot_obs: np.ndarray | None = None, scene_obs: np.ndarray | None = None) -> dict:
        """Set the robot and scene state; -> obs."""

    def get_obs(self) -> dict:
        """{"rgb_obs": {"rgb_static": (200, 200, 3) uint8, ...}, "depth_obs": {...}, "robot_obs", "scene_obs"}."""

    def get_info(self) -> dict:
        """{"robot_info": ..., "scene_info": ...}: what the task oracle compares."""

    def step(self, action: np.ndarray) -> tuple[dict, Any, Any, dict]:
        """One 30 Hz control step of a 7-dim relative action -> (obs, reward, done, info)."""


@runtime_checkable
class TaskOracle(Protocol):
    """calvin_env.envs.tasks.Tasks."""

    def get_task_info_for_set(self, start_info: dict, end_info: dict, task_filter: set[str]) -> set[str]:
        """The tasks of `task_filter` that the change from start_info to end_info achieves."""


def split_dir(dataset_dir: str | Path) -> Path:
    """The split calvin evaluates on: `dataset_dir/validation`, or dataset_dir itself if it is a split."""
    root = Path(dataset_dir)
    for cand in (root / "validation", root):
        if (cand / ".hydra" / "merged_config.yaml").is_file():
            return cand
    raise DatasetError(
        f"{root}: neither it nor {root / 'validation'} holds .hydra/merged_config.yaml "
        "(the environment config calvin_env's get_env reads); pass the CALVIN dataset root, "
        "e.g. task_ABC_D"
    )


def make_env(dataset_dir: str | Path) -> CalvinEnv:
    """calvin_env's simulator configured by the validation split (calvin's make_env)."""
    split = split_dir(dataset_dir)
    try:
        from calvin_env.envs.play_table_env import get_env
    except ImportError as e:
        raise UnilactError(f"{INSTALL_HINT}\n(import failed: {e})") from None
    return get_env(split, show_gui=False)


def make_oracle() -> TaskOracle:
    """calvin_env's Tasks with the official task definitions: an installed new_playtable_tasks.yaml
    (calvin_models' or calvin_env's copy) if there is one that defines all 34 tasks, else ORACLE_TASKS."""
    try:
        import calvin_env
        from calvin_env.envs.tasks import Tasks
    except ImportError as e:
        raise UnilactError(f"{INSTALL_HINT}\n(import failed: {e})") from None
    import importlib.util

    candidates = [Path(calvin_env.__file__).resolve().parents[1] / "conf/tasks/new_playtable_tasks.yaml"]
    agent = importlib.util.find_spec("calvin_agent")
    if agent is not None and agent.origin:
        conf = Path(agent.origin).resolve().parents[1] / "conf"
        candidates.insert(0, conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml")
    for path in candidates:
        if path.is_file():
            from omegaconf import OmegaConf

            tasks = OmegaConf.load(path).get("tasks")
            if tasks is not None and set(TASKS) <= set(tasks):
                log.info("task oracle: %s", path)
                return Tasks({t: tasks[t] for t in TASKS})  # forks add tasks whose methods upstream lacks
    log.info("task oracle: calvin_env Tasks with the built-in copy of new_playtable_tasks.yaml")
    return Tasks(ORACLE_TASKS)


def load_instructions(dataset_dir: str | Path | None) -> dict[str, str]:
    """Task -> instruction: ann[0] of validation/lang_annotations/embeddings.npy where the split has it,
    calvin's validation sentences (INSTRUCTIONS) for the rest."""
    out = dict(INSTRUCTIONS)
    if dataset_dir is None:
        return out
    root = Path(dataset_dir)
    path = next(
        (
            p
            for p in (root / "validation/lang_annotations/embeddings.npy", root / "lang_annotations/embeddings.npy")
            if p.is_file()
        ),
        None,
    )
    if path is None:
        return out
    table = load_pickled_dict(path, "a pickled dict task -> {emb, ann}")
    for task in TASKS:
        ann = table.get(task, {}).get("ann") if isinstance(table.get(task), dict) else None
        if ann is not None and len(ann):
            out[task] = str(ann[0])
    return out


# ---------------------------------------------------------------- actions, metrics


def env_action(action: np.ndarray) -> np.ndarray:
    """One policy action -> what calvin_env's step takes: a fresh float64 (7,) relative action, arm in
    [-1, 1], gripper exactly +1 (open) / -1 (close). A fresh array: calvin_env scales it in place."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (7,):
        raise UnilactError(f"CALVIN takes 7-dim relative actions (Δpos 3, Δeuler 3, gripper), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise UnilactError(f"policy action is not finite: {a.tolist()}")
    out = np.clip(a, -1.0, 1.0)
    out[6] = 1.0 if a[6] > 0 else -1.0
    return out


def count_success(results: Sequence[int]) -> list[float]:
    """Share of chains with at least i consecutive successes, i = 1..5."""
    r = np.asarray(results)
    return [float(np.mean(r >= i)) for i in range(1, CHAIN_LEN + 1)]


def chain_metrics(results: Sequence[int], chains: Sequence[Sequence[str]]) -> dict:
    """calvin's results.json entry: avg_seq_len, chain_sr {1..5: rate}, task_info {task: {success, total}}."""
    success: Counter = Counter()
    total: Counter = Counter()
    for n, chain in zip(results, chains, strict=True):
        success.update(chain[:n])
        total.update(chain[: n + 1])  # the solved ones and the one it failed at
    return {
        "avg_seq_len": float(np.mean(results)),
        "chain_sr": {i + 1: sr for i, sr in enumerate(count_success(results))},
        "task_info": {t: {"success": success[t], "total": total[t]} for t in total},
    }


# ---------------------------------------------------------------- rollout


def _static_rgb(obs: Mapping) -> np.ndarray:
    try:
        rgb = obs["rgb_obs"]["rgb_static"]
    except (KeyError, TypeError):
        raise UnilactError("env observation has no ['rgb_obs']['rgb_static'] (the static camera)") from None
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(rgb)


def _chunk(actions) -> np.ndarray:
    a = np.asarray(actions)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != 7:
        raise UnilactError(f"policy.act must return (k, 7) relative actions for CALVIN, got shape {a.shape}")
    return a


def rollout(
    env: CalvinEnv,
    oracle: TaskOracle,
    policy,
    task: str,
    instruction: str,
    ep_len: int = EP_LEN,
    execute: int | None = None,
) -> tuple[bool, int]:
    """One subtask from the env's current state -> (solved, env steps taken). The policy is reset, then
    re-plans from the current static frame every `execute` steps (None: its whole chunk)."""
    obs = env.get_obs()
    policy.reset()
    start_info = env.get_info()
    steps = 0
    while steps < ep_len:
        chunk = _chunk(policy.act(_static_rgb(obs), instruction))
        for a in chunk[: execute or len(chunk)]:
            obs, _, _, info = env.step(env_action(a))
            steps += 1
            if oracle.get_task_info_for_set(start_info, info, {task}):
                return True, steps
            if steps >= ep_len:
                break
    return False, steps


def run_chain(
    env: CalvinEnv,
    oracle: TaskOracle,
    policy,
    state: Mapping,
    chain: Sequence[str],
    instructions: Mapping[str, str],
    ep_len: int = EP_LEN,
    execute: int | None = None,
) -> tuple[int, list[int]]:
    """One chain: reset the env to the start state once, run the subtasks until the first failure
    -> (number solved, env steps of each attempted subtask)."""
    robot_obs, scene_obs = initial_env_state(state)
    env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    steps = []
    for task in chain:
        ok, n = rollout(env, oracle, policy, task, instructions[task], ep_len, execute)
        steps.append(n)
        if not ok:
            return len(steps) - 1, steps
    return len(steps), steps


# ---------------------------------------------------------------- progress file, outputs


def _read_progress(path: Path, header: dict, chains: list) -> dict[int, dict]:
    """Finished chains recorded in chains.jsonl by an earlier run of the same configuration."""
    first, rows = read_progress(path)
    if first != header:
        raise UnilactError(
            f"{path}: progress of another configuration ({first}); this run is {header}. "
            "Pass resume=False to start over, or choose another output directory"
        )
    done = {}
    for k, row in rows:
        i = row.get("chain")
        if not isinstance(i, int) or not 0 <= i < len(chains) or tuple(row.get("sequence", ())) != chains[i][1]:
            raise UnilactError(f"{path}:{k}: chain {i} does not match this run's chain list; pass resume=False")
        done[i] = row
    return done


def _fingerprint(policy) -> str | None:
    """A short hash of the policy's checkpoint metadata (Policy.meta), so a resume never mixes two policies."""
    meta = getattr(policy, "meta", None)
    if not meta:
        return None
    import hashlib

    return hashlib.sha1(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _jsonable(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_results(out: Path, label: str, data: dict) -> Path:
    """results.json as calvin writes it: {label: {avg_seq_len, chain_sr, task_info}}, earlier labels kept."""
    path = out / "results.json"
    previous = {}
    if path.exists():
        try:
            previous = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise UnilactError(f"{path}: not JSON ({e}); move it away to write new results") from None
        if not isinstance(previous, dict):
            raise UnilactError(f"{path}: expected a JSON object label -> results; move it away")
    previous[label] = data
    _write_atomic(path, json.dumps(previous, indent=2, default=_jsonable) + "\n")
    return path


def write_results_md(out: Path, res: dict) -> Path:
    n = res["num_chains"]
    se = float(np.std(res["results"], ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    sr = res["chain_sr"]
    which = "the official chain list" if res["seed"] == 0 and n == NUM_CHAINS else f"chain seed {res['seed']}"
    replan = f"every {res['execute']} steps" if res["execute"] else "after each whole action chunk"
    where = "A given environment" if res["dataset"] is None else f"Dataset `{Path(res['dataset']).name}`"
    lines = [
        "# CALVIN long-horizon evaluation",
        "",
        f"{where}, label `{res['label']}`: {n} chains of {CHAIN_LEN} subtasks ({which}), "
        f"at most {res['ep_len']} steps per subtask, re-planning {replan}.",
        "",
        "| tasks in a row | 1 | 2 | 3 | 4 | 5 | Avg. Len |",
        "|---|---|---|---|---|---|---|",
        "| success rate | " + " | ".join(f"{100 * sr[i]:.1f}%" for i in range(1, 6)) + f" | {res['avg_seq_len']:.3f} |",
        "",
        f"Avg. Len standard error: {se:.3f}. Paper (CALVIN ABC→D, 1000 chains): UniLACT 2.86, Moto 2.60.",
        "",
        "| task | success | total | rate |",
        "|---|---|---|---|",
    ]
    for task, v in sorted(res["task_info"].items(), key=lambda kv: -kv[1]["success"] / kv[1]["total"]):
        lines.append(f"| {task} | {v['success']} | {v['total']} | {100 * v['success'] / v['total']:.1f}% |")
    path = out / "results.md"
    _write_atomic(path, "\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------- entry point


def evaluate_calvin(
    policy,
    dataset_dir: str | Path | None,
    out: str | Path,
    num_chains: int = NUM_CHAINS,
    ep_len: int = EP_LEN,
    execute: int | None = None,
    seed: int = 0,
    env: CalvinEnv | None = None,
    progress: bool = True,
    *,
    oracle: TaskOracle | None = None,
    instructions: Mapping[str, str] | None = None,
    label: str | None = None,
    resume: bool = True,
) -> dict:
    """Run the CALVIN long-horizon protocol with `policy` (reset(), act(rgb, instruction) -> (k, 7)).

    dataset_dir: the CALVIN dataset root (e.g. task_ABC_D) or its validation split: configures the
        simulator and supplies the instructions; may be None when `env` is given.
    out: directory for results.json, results.md and chains.jsonl (progress, one line per chain).
    num_chains / ep_len: 1000 / 360 in the official protocol. execute: env steps per policy call
        (None: the policy's whole chunk). seed: 0 = the official chains (see calvin_sequences).
    env / oracle: a CalvinEnv / TaskOracle; None builds calvin_env's (UnilactError if it is not installed).
    instructions: task -> instruction (default: load_instructions(dataset_dir)).
    label: the results.json key (calvin: the checkpoint's epoch); default the policy's training step.
    resume: continue from chains.jsonl written by an interrupted run of the same configuration.

    -> {"avg_seq_len", "chain_sr" {1..5: rate}, "task_info", "results" (per chain), "sequences",
        "num_chains", "ep_len", "execute", "seed", "label", "dataset", "seconds"}.
    """
    if ep_len < 1:
        raise UnilactError(f"ep_len must be >= 1, got {ep_len}")
    if execute is not None and execute < 1:
        raise UnilactError(f"execute must be >= 1 (or None for the whole chunk), got {execute}")
    out = Path(out)
    if env is None:
        if dataset_dir is None:
            raise UnilactError("evaluate_calvin: dataset_dir is needed to build the CALVIN environment")
        env = make_env(dataset_dir)
    if oracle is None:
        oracle = make_oracle()
    instr = load_instructions(dataset_dir) if instructions is None else {**INSTRUCTIONS, **instructions}
    if label is None:
        label = str((getattr(policy, "meta", None) or {}).get("step", 0))
    chains = calvin_sequences(num_chains, seed)

    out.mkdir(parents=True, exist_ok=True)
    progress_path = out / CHAINS_FILE
    header = {
        "protocol": PROTOCOL,
        "num_chains": num_chains,
        "ep_len": ep_len,
        "execute": execute,
        "seed": seed,
        "label": label,
        "policy": _fingerprint(policy),
    }
    done = _read_progress(progress_path, header, chains) if resume and progress_path.exists() else {}
    if done:
        log.info("%s: resuming, %d of %d chains already done", progress_path, len(done), num_chains)
    rewrite_progress(progress_path, header, [done[i] for i in sorted(done)], default=_jsonable)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_chains, initial=len(done), desc="CALVIN chains", dynamic_ncols=True)
    t0 = time.time()
    try:
        with progress_path.open("a") as f:
            for i, (state, chain) in enumerate(chains):
                if i in done:
                    continue
                n, steps = run_chain(env, oracle, policy, state, chain, instr, ep_len, execute)
                done[i] = {"chain": i, "initial_state": state, "sequence": list(chain), "result": n, "steps": steps}
                f.write(json.dumps(done[i], default=_jsonable) + "\n")
                f.flush()
                if bar is not None:
                    bar.update(1)
                    rates = count_success([done[j]["result"] for j in done])
                    bar.set_postfix_str(" ".join(f"{k + 1}:{100 * r:.0f}%" for k, r in enumerate(rates)))
    finally:
        if bar is not None:
            bar.close()

    results = [done[i]["result"] for i in range(num_chains)]
    data = chain_metrics(results, [c for _, c in chains])
    write_results(out, label, data)
    res = {
        **data,
        "results": results,
        "sequences": [list(c) for _, c in chains],
        "num_chains": num_chains,
        "ep_len": ep_len,
        "execute": execute,
        "seed": seed,
        "label": label,
        "dataset": None if dataset_dir is None else str(dataset_dir),
        "seconds": time.time() - t0,
    }
    write_results_md(out, res)
    log.info(
        "CALVIN: Avg. Len %.3f over %d chains; %s",
        data["avg_seq_len"],
        num_chains,
        " ".join(f"{k}/5 {100 * v:.1f}%" for k, v in data["chain_sr"].items()),
    )
    return res
