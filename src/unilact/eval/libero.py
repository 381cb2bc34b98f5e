"""LIBERO (Liu et al. 2023) closed-loop evaluation on the real simulator, with the field's protocol.

    policy = Policy.from_pretrained("runs/finetune")
    result = evaluate_libero(policy, "libero_spatial", "runs/libero-spatial", tasks=[0, 1], episodes=2)

The protocol of openpi's `examples/libero/main.py` (docs/libero.md has the citations and where
LeRobot's `envs/libero.py` differs): per task one `OffScreenRenderEnv`; per episode `env.seed(7)`
before `env.reset()` (as OpenVLA's evaluator does; openpi seeds once per task, which makes an
episode's scene depend on the episodes run before it), one of the task's 50 fixed init states, 10
no-op settle steps (arm still, gripper open), then at most the suite's step limit of policy actions at 20 Hz; an episode succeeds when
LIBERO's `done` (the task's goal predicates) turns true. Frames are rotated 180°, as the field's
LIBERO datasets store them. 4-dim Meta-World actions are mapped onto LIBERO's 7-dim OSC_POSE
actions by `to_libero_action`; 7-dim actions pass through.

`out/` receives `episodes.jsonl` (a header line, then one line per finished episode, appended as
it finishes, so an interrupted run continues where it stopped), `eval.json` (Meta-World's eval
layout, `rollout.py`), `success.png` and `videos/task<T>_init<I>.mp4`.

LIBERO is an optional extra; nothing here imports it until a real suite is opened, and then only
after `ensure_libero_config` has pointed LIBERO_CONFIG_PATH at a config file (its import
otherwise asks a question on stdin).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from unilact.atomic import atomic_path, write_json_atomic
from unilact.data.media import encode_video
from unilact.errors import ConfigError, UnilactError, did_you_mean
from unilact.eval.progress import read_progress, rewrite_progress
from unilact.eval.provenance import provenance

log = logging.getLogger(__name__)

INSTALL_HINT = "install it with `make libero` (or `UNILACT_EXTRAS=libero scripts/setup.sh`); see docs/libero.md"
CONFIG_KEYS = ("benchmark_root", "bddl_files", "init_states", "datasets", "assets")

# ---------------------------------------------------------------- the protocol's constants

PROTOCOL = "openpi examples/libero/main.py"
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
# openpi's per-suite limits (the longest training demo plus a margin); OpenVLA's run_libero_eval.py
# uses the same. LeRobot's envs/libero.py gives libero_spatial 280.
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
NUM_STEPS_WAIT = 10  # no-op steps while the objects LIBERO drops into the scene settle
NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # arm still, gripper open
ENV_SEED = 7  # openpi's and OpenVLA's; it places LIBERO's fixtures, which the init state does not restore
NUM_INIT_STATES = 50
FPS = 20  # LIBERO's control frequency
CAMERAS = {"agentview": "agentview_image", "robot0_eye_in_hand": "robot0_eye_in_hand_image"}
ACTION_DIM = 7
PROGRESS_FILE = "episodes.jsonl"
VIDEO_CRF = 23

# Meta-World world axes (Sawyer base at the origin facing +y, +x to its right) -> LIBERO's (Panda
# base at x = -0.66 facing +x, +y to its left); z is up in both.
METAWORLD_TO_LIBERO_AXES = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# Meta-World moves its mocap 1 cm per unit of action per step; LIBERO's OSC_POSE controller targets
# 5 cm per unit (output_max 0.05 m): 0.2 commands the same displacement per step.
METAWORLD_ARM_SCALE = 0.2


class LiberoError(UnilactError):
    """LIBERO missing, half installed, or asked for something it does not have."""


# ---------------------------------------------------------------- installation and config


def _package_root() -> Path:
    """<site-packages>/libero/libero, found without importing it (its __init__ reads the config)."""
    try:
        spec = importlib.util.find_spec("libero.libero")
    except ModuleNotFoundError:
        spec = None
    if spec is None or not spec.origin:
        raise LiberoError(f"LIBERO is not installed in {sys.prefix}: {INSTALL_HINT}")
    return Path(spec.origin).parent


def default_config_dir() -> Path:
    return Path(sys.prefix) / "share" / "unilact" / "libero"


def ensure_libero_config() -> Path:
    """Point LIBERO_CONFIG_PATH at a config.yaml naming this install's folders (written if absent).

    An existing LIBERO_CONFIG_PATH is kept; a config.yaml there that lacks a key is rewritten."""
    import yaml

    root = _package_root()
    folder = Path(os.environ.get("LIBERO_CONFIG_PATH") or default_config_dir())
    os.environ["LIBERO_CONFIG_PATH"] = str(folder)
    path = folder / "config.yaml"
    if path.is_file():
        try:
            existing = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise LiberoError(f"{path}: not valid YAML ({e}); delete it and it is rewritten") from None
        if isinstance(existing, dict) and all(k in existing for k in CONFIG_KEYS):
            return path
    config = {
        "benchmark_root": str(root),
        "bddl_files": str(root / "bddl_files"),
        "init_states": str(root / "init_files"),
        "datasets": str(root.parent / "datasets"),
        "assets": str(root / "assets"),
    }
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(config))
    return path


def check_install() -> None:
    """Raise LiberoError naming what is missing: the package, its scene assets, or an import."""
    ensure_libero_config()
    scene = _package_root() / "assets" / "scenes" / "libero_floor_base_style.xml"
    if not scene.is_file():
        raise LiberoError(f"{scene}: LIBERO's scene assets are missing (hf-libero ships none); {INSTALL_HINT}")
    try:
        import libero.libero.benchmark  # noqa: F401
        import libero.libero.envs  # noqa: F401
    except ImportError as e:
        raise LiberoError(f"LIBERO does not import ({e}); {INSTALL_HINT}") from None


# ---------------------------------------------------------------- frames and actions


def upright(frame: np.ndarray) -> np.ndarray:
    """A raw LIBERO camera frame (OpenGL row order: upside down) rotated 180°, as openpi, LeRobot
    and the LIBERO datasets built from OpenVLA's regenerated demos present it."""
    return np.ascontiguousarray(frame[::-1, ::-1])


def to_libero_action(action: np.ndarray, arm_scale: float = METAWORLD_ARM_SCALE) -> np.ndarray:
    """A policy action -> LIBERO's 7-dim OSC_POSE action [Δpos 3, Δaxis-angle 3, gripper], float64 in [-1, 1].

    7 dims pass through (clipped). 4 dims are Meta-World's [Δxyz, gripper]: Δxyz turned into
    LIBERO's axes and scaled by `arm_scale`, no rotation, the gripper kept (+1 closes in both)."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape == (ACTION_DIM,):
        return np.clip(a, -1.0, 1.0)
    if a.shape == (4,):
        out = np.zeros(ACTION_DIM)
        out[:3] = arm_scale * (METAWORLD_TO_LIBERO_AXES @ a[:3])
        out[6] = a[3]
        return np.clip(out, -1.0, 1.0)
    raise UnilactError(
        f"LIBERO takes 7-dim actions (Δpos 3, Δaxis-angle 3, gripper) or Meta-World's 4 (Δxyz, gripper); got shape {a.shape}"
    )


# ---------------------------------------------------------------- suites and environments


@dataclass(frozen=True)
class LiberoTask:
    id: int  # position in the suite
    name: str  # LIBERO's task name (the BDDL file's stem)
    language: str  # the instruction


class TaskEnv(Protocol):
    """One task's simulator: frames are upright (H, W, 3) uint8 from the evaluated camera."""

    def reset(self, init_state: np.ndarray) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]: ...  # -> frame, task success

    def close(self) -> None: ...


class Suite(Protocol):
    name: str
    tasks: list[LiberoTask]

    def init_states(self, task_id: int) -> np.ndarray: ...

    def make_env(self, task_id: int, camera: str, resolution: int) -> TaskEnv: ...


def check_suite(name: str) -> str:
    if name not in SUITES:
        raise ConfigError(
            f"unknown LIBERO suite {name!r}{did_you_mean(name, SUITES)}; choose one of {', '.join(SUITES)}"
        )
    return name


class SimEnv:
    """`OffScreenRenderEnv` of one task, rendering only the evaluated camera (rendering is most of a
    step's time on a CPU; the physics does not depend on it)."""

    def __init__(self, task, camera: str, resolution: int, seed: int = ENV_SEED):
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        bddl = Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        if not bddl.is_file():
            raise LiberoError(f"{bddl}: BDDL file of task {task.name!r} missing; {INSTALL_HINT}")
        self.key, self.seed = CAMERAS[camera], seed
        self.env = OffScreenRenderEnv(
            bddl_file_name=str(bddl),
            camera_names=[camera],
            camera_heights=resolution,
            camera_widths=resolution,
            camera_depths=False,
        )

    def reset(self, init_state: np.ndarray) -> np.ndarray:
        # reset() samples the fixtures' placement from the env's RNG; re-seeding first makes the
        # scene of an init state the same whatever ran before (a resumed run, a subset of tasks)
        self.env.seed(self.seed)
        self.env.reset()
        return upright(self.env.set_init_state(init_state)[self.key])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        obs, _, done, _ = self.env.step(np.asarray(action, dtype=np.float64).tolist())
        return upright(obs[self.key]), bool(done)

    def close(self) -> None:
        self.env.close()


class SimSuite:
    """A LIBERO benchmark suite on the real simulator."""

    def __init__(self, name: str):
        self.name = check_suite(name)
        check_install()
        from libero.libero import benchmark

        self.benchmark = benchmark.get_benchmark_dict()[name]()
        self.tasks = [LiberoTask(i, t.name, t.language) for i, t in enumerate(self.benchmark.tasks)]

    def init_states(self, task_id: int) -> np.ndarray:
        return np.asarray(self.benchmark.get_task_init_states(task_id))

    def make_env(self, task_id: int, camera: str, resolution: int) -> SimEnv:
        return SimEnv(self.benchmark.get_task(task_id), camera, resolution)


def select_tasks(suite: Suite, tasks: Sequence[int | str] | str | None) -> list[LiberoTask]:
    """`tasks`: None / "all", or task ids and names (a list, or one comma-separated string)."""
    if tasks is None or tasks == "all":
        return list(suite.tasks)
    items = [t.strip() for t in tasks.split(",") if t.strip()] if isinstance(tasks, str) else list(tasks)
    by_name = {t.name: t for t in suite.tasks}
    chosen = []
    for item in items:
        if isinstance(item, int) or (isinstance(item, str) and item.isdigit()):
            i = int(item)
            if not 0 <= i < len(suite.tasks):
                raise ConfigError(f"{suite.name} has tasks 0..{len(suite.tasks) - 1}; got task {i}")
            task = suite.tasks[i]
        elif item in by_name:
            task = by_name[item]
        else:
            raise ConfigError(f"{suite.name} has no task {item!r}{did_you_mean(str(item), by_name)}")
        if task not in chosen:
            chosen.append(task)
    if not chosen:
        raise ConfigError(f"no {suite.name} task selected by {tasks!r}")
    return chosen


# ---------------------------------------------------------------- one episode


@dataclass
class Episode:
    """What one episode did, with its timings: one line of episodes.jsonl."""

    task_id: int
    init_state: int
    instruction: str
    success: bool = False
    steps: int = 0  # policy steps (settle steps not counted)
    policy_calls: int = 0
    reset_s: float = 0.0  # env.reset + set_init_state
    settle_s: float = 0.0  # the NUM_STEPS_WAIT no-op steps
    step_s: float = 0.0  # env.step of the policy's actions (simulation + rendering)
    policy_s: float = 0.0
    wall_s: float = 0.0
    video: str | None = None

    def row(self) -> dict:
        return {k: round(v, 4) if isinstance(v, float) else v for k, v in self.__dict__.items()}


def _plan(policy, frame: np.ndarray, instruction: str) -> np.ndarray:
    """One policy call on one frame -> its (k, A) chunk, checked."""
    chunk = np.asarray(policy.act(frame[None], [instruction]), dtype=np.float32)
    if chunk.ndim != 3 or chunk.shape[0] != 1 or chunk.shape[1] < 1 or chunk.shape[2] not in (4, ACTION_DIM):
        raise UnilactError(f"policy.act on 1 frame returned shape {chunk.shape}; expected (1, k, 7) or (1, k, 4)")
    if not np.isfinite(chunk).all():
        raise UnilactError("policy.act returned non-finite actions")
    return chunk[0]


def run_episode(
    policy,
    env: TaskEnv,
    init_state: np.ndarray,
    episode: Episode,
    max_steps: int,
    execute: int | None = None,
    arm_scale: float = METAWORLD_ARM_SCALE,
    frames: list[np.ndarray] | None = None,
) -> Episode:
    """Reset to `init_state`, settle, then act until success or `max_steps`; fills `episode` in.

    Re-plans from the current frame every `execute` actions (None: the whole chunk). Every frame,
    settle steps included, is appended to `frames` when given (for a video)."""
    start = time.perf_counter()
    frame = env.reset(init_state)
    episode.reset_s = time.perf_counter() - start
    keep = frames.append if frames is not None else (lambda _: None)
    keep(frame)
    t = time.perf_counter()
    for _ in range(NUM_STEPS_WAIT):  # objects fall into place; success is not checked yet (openpi)
        frame, _ = env.step(np.asarray(NOOP_ACTION))
        keep(frame)
    episode.settle_s = time.perf_counter() - t
    policy.reset()
    plan: np.ndarray | None = None
    pos = 0
    while episode.steps < max_steps:
        if plan is None or pos == len(plan):
            t = time.perf_counter()
            chunk = _plan(policy, frame, episode.instruction)
            episode.policy_s += time.perf_counter() - t
            episode.policy_calls += 1
            if execute is not None and execute > len(chunk):
                raise ConfigError(f"execute={execute} but the policy returns chunks of {len(chunk)} actions")
            plan, pos = chunk[: execute or len(chunk)], 0
        t = time.perf_counter()
        frame, done = env.step(to_libero_action(plan[pos], arm_scale))
        episode.step_s += time.perf_counter() - t
        keep(frame)
        pos += 1
        episode.steps += 1
        if done:
            episode.success = True
            break
    episode.wall_s = time.perf_counter() - start
    return episode


# ---------------------------------------------------------------- progress file


def _read_progress(path: Path, header: dict) -> dict[tuple[int, int], dict]:
    """Episodes finished by an earlier run with the same header; a line cut off at the end is dropped."""
    first, rows = read_progress(path)
    if first != header:
        differ = sorted(k for k in header if not isinstance(first, dict) or first.get(k) != header[k])
        raise ConfigError(
            f"{path}: written by a run with other settings ({', '.join(differ) or 'not a header'} differ: "
            f"{ {k: first.get(k) for k in differ} if isinstance(first, dict) else first }, this run "
            f"{ {k: header[k] for k in differ} }); use another --out, or --no-resume to start over"
        )
    done = {}
    for k, row in rows:
        if not isinstance(row.get("task_id"), int) or not isinstance(row.get("init_state"), int):
            raise UnilactError(f"{path}:{k}: want integer task_id and init_state, got {row}")
        done[(row["task_id"], row["init_state"])] = row
    return done


def _start_progress(path: Path, header: dict, resume: bool) -> dict[tuple[int, int], dict]:
    done = _read_progress(path, header) if resume and path.exists() else {}
    rewrite_progress(path, header, [done[k] for k in sorted(done)])
    return done


def _append(path: Path, row: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


# ---------------------------------------------------------------- the entry point


def _check_args(episodes, max_steps, execute, camera, resolution, videos_per_task, arm_scale) -> None:
    for name, value, low, high in (
        ("episodes", episodes, 1, NUM_INIT_STATES),
        ("max_steps", max_steps, 1, 10_000),
        ("resolution", resolution, 8, 1024),
        ("videos_per_task", videos_per_task, 0, 50),
    ):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or not low <= value <= high:
            raise ConfigError(f"evaluate_libero: {name} must be an integer in [{low}, {high}], got {value!r}")
    if execute is not None and (not isinstance(execute, int) or execute < 1):
        raise ConfigError(
            f"evaluate_libero: execute must be None (the whole chunk) or an integer >= 1, got {execute!r}"
        )
    if camera not in CAMERAS:
        raise ConfigError(f"evaluate_libero: camera {camera!r} is not one of {', '.join(CAMERAS)}")
    if not 0 < arm_scale <= 5:
        raise ConfigError(f"evaluate_libero: arm_scale must be in (0, 5], got {arm_scale!r}")


def evaluate_libero(
    policy,
    suite: str | Suite,
    out: str | Path,
    *,
    tasks: Sequence[int | str] | str | None = None,
    episodes: int = NUM_INIT_STATES,
    max_steps: int | None = None,
    execute: int | None = None,
    camera: str = "agentview",
    resolution: int | None = None,
    arm_scale: float = METAWORLD_ARM_SCALE,
    videos_per_task: int = 1,
    resume: bool = True,
    progress: bool = True,
) -> dict:
    """Evaluate `policy` (reset(), act(rgb, instruction) -> (k, 7 or 4)) on a LIBERO suite -> eval.json's dict.

    suite: a suite name (the real simulator) or a `Suite` (tests). tasks: ids / names (None: all).
    episodes: the first N of each task's 50 init states. max_steps: None = the suite's limit.
    resolution: the camera's render size (None: the policy's training resolution).
    resume: keep the episodes an interrupted run with the same settings recorded in episodes.jsonl."""
    from unilact.eval.calvin import _fingerprint as policy_fingerprint
    from unilact.eval.rollout import plot_success

    resolution = int(getattr(policy, "resolution", 128)) if resolution is None else resolution
    name = suite if isinstance(suite, str) else suite.name
    max_steps = MAX_STEPS[check_suite(name)] if max_steps is None else max_steps
    _check_args(episodes, max_steps, execute, camera, resolution, videos_per_task, arm_scale)
    suite = SimSuite(name) if isinstance(suite, str) else suite
    chosen = select_tasks(suite, tasks)
    out = Path(out)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    header = {
        "protocol": PROTOCOL,
        "suite": name,
        "max_steps": max_steps,
        "num_steps_wait": NUM_STEPS_WAIT,
        "env_seed": ENV_SEED,
        "reseed": "every reset",
        "camera": camera,
        "resolution": resolution,
        "execute": execute,
        "arm_scale": arm_scale,
        "policy": policy_fingerprint(policy),
    }
    path = out / PROGRESS_FILE
    done = _start_progress(path, header, resume)
    todo = {t.id: [i for i in range(episodes) if (t.id, i) not in done] for t in chosen}
    if done:
        log.info("%s: resuming, %d episodes already done", path, len(done))
    create_s = []
    with tqdm(
        total=len(chosen) * episodes,
        initial=len(chosen) * episodes - sum(map(len, todo.values())),
        desc=f"{name}",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        for task in chosen:
            if not todo[task.id]:
                continue
            bar.set_description(f"{name} task {task.id}")
            init_states = suite.init_states(task.id)
            if len(init_states) < episodes:
                raise LiberoError(f"{name} task {task.id} has {len(init_states)} init states; {episodes} asked for")
            t = time.perf_counter()
            env = suite.make_env(task.id, camera, resolution)
            create_s.append(time.perf_counter() - t)
            try:
                for i in todo[task.id]:
                    frames = [] if i < videos_per_task else None
                    ep = run_episode(
                        policy,
                        env,
                        init_states[i],
                        Episode(task.id, i, task.language),
                        max_steps,
                        execute,
                        arm_scale,
                        frames,
                    )
                    if frames:
                        ep.video = _write_video(out / "videos", ep, frames)
                    done[(task.id, i)] = ep.row()
                    _append(path, done[(task.id, i)])
                    bar.update(1)
                    ok = [done[(t.id, j)]["success"] for t in chosen for j in range(episodes) if (t.id, j) in done]
                    bar.set_postfix(success=f"{np.mean(ok):.0%}", steps_per_s=f"{ep.steps / max(ep.step_s, 1e-9):.1f}")
            finally:
                env.close()
    result = libero_summary(done, chosen, episodes, header, create_s)
    result["settings"]["decode"] = getattr(policy, "decode", None)
    result.update(provenance(policy))
    write_json_atomic(out / "eval.json", result)
    labels = [f"task {t.id}" for t in chosen]  # the instructions are in eval.json; most begin alike
    plot_success(
        result, out / "success.png", title=f"LIBERO {name}: {result['pc_success']:.1f}%", labels=labels, legend=False
    )
    return result


def _write_video(folder: Path, ep: Episode, frames: list[np.ndarray]) -> str:
    path = folder / f"task{ep.task_id:02d}_init{ep.init_state:02d}.mp4"
    with atomic_path(path) as tmp:
        encode_video(np.stack(frames), tmp, fps=FPS, crf=VIDEO_CRF)
    return f"videos/{path.name}"


def libero_summary(done: dict, chosen: list[LiberoTask], episodes: int, header: dict, create_s: list[float]) -> dict:
    """eval.json: Meta-World's layout (rollout.task_summary / summarize) plus LIBERO's task ids,
    instructions and timings. Every task counts as "seen": LIBERO says nothing of training data."""
    from unilact.eval.rollout import Counters, EpisodeResult, summarize, task_summary

    rows = [done[(t.id, i)] for t in chosen for i in range(episodes)]
    per_task = {}
    for t in chosen:
        mine = [done[(t.id, i)] for i in range(episodes)]
        results = [EpisodeResult(r["init_state"], ENV_SEED, r["instruction"], r["success"], r["steps"]) for r in mine]
        summary = task_summary(results, seen=True)
        summary["per_episode"] = [
            {"init_state": item.pop("episode"), **item, "video": r.get("video")}
            for item, r in zip(summary["per_episode"], mine, strict=True)
        ]
        per_task[t.name] = {"task_id": t.id, "language": t.language, **summary}
    counters = Counters(
        env_steps=sum(r["steps"] for r in rows),
        policy_calls=sum(r["policy_calls"] for r in rows),
        policy_s=sum(r["policy_s"] for r in rows),
    )
    result = {
        "benchmark": "LIBERO",
        "suite": header["suite"],
        **summarize(per_task, sum(r["wall_s"] for r in rows), counters),
    }
    step_s, steps = sum(r["step_s"] for r in rows), counters.env_steps
    result["timing"] = {
        "env_create_s_mean": round(float(np.mean(create_s)), 3) if create_s else None,  # this invocation's envs
        "reset_s_mean": round(float(np.mean([r["reset_s"] for r in rows])), 3),
        "settle_s_mean": round(float(np.mean([r["settle_s"] for r in rows])), 3),
        "sim_steps_per_s": round(steps / step_s, 2) if step_s > 0 else None,  # env.step alone (physics + render)
        "policy_s_per_call": round(counters.policy_s / counters.policy_calls, 4) if counters.policy_calls else None,
    }
    h = header
    replan = f"every {h['execute']} actions" if h["execute"] else "after each whole chunk"
    result["settings"] = {
        **{
            k: h[k]
            for k in (
                "max_steps",
                "num_steps_wait",
                "env_seed",
                "camera",
                "resolution",
                "execute",
                "arm_scale",
                "policy",
            )
        },
        "source": h["protocol"],
        "episodes": episodes,
        "init_states": f"0..{episodes - 1} of {NUM_INIT_STATES} per task",
        "fps": FPS,
        "protocol": (
            f"LIBERO {h['suite']} ({h['protocol']}): init states 0..{episodes - 1} of {NUM_INIT_STATES} "
            f"per task, {h['num_steps_wait']} no-op settle steps, ≤ {h['max_steps']} policy steps at {FPS} Hz, "
            f"env seed {h['env_seed']} at every reset, {h['camera']} camera at {h['resolution']} px rotated 180°, "
            f"re-planning {replan}."
        ),
    }
    result["videos"] = [r["video"] for r in rows if r.get("video")]
    return result
