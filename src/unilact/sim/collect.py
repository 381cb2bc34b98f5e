"""`unilact collect`: scripted-expert RGB-D demonstrations of Meta-World tasks -> LeRobot v3.0.

Work is split into *slots* (task, k-th episode of that task). A slot's layouts come from seeds
derived from (seed, task, slot, attempt), so the dataset is the same whatever the number of workers
or interruptions. Workers stage finished episodes atomically; the main process finalizes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
import resource
import time
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from unilact.atomic import write_json_atomic
from unilact.config import CollectConfig
from unilact.data.episode import Episode
from unilact.data.lerobot import PARTIAL_MARKER, STAGING
from unilact.data.lerobot_writer import Features, LeRobotWriter
from unilact.errors import ConfigError
from unilact.sim import instructions
from unilact.sim.metaworld import FPS, check_camera, resolve_tasks
from unilact.sim.play import Play

log = logging.getLogger(__name__)

STATE_DIM, ACTION_DIM = 39, 4
# Config fields that do not change what is collected (may differ on --resume).
_RUNTIME_FIELDS = ("workers",)


@dataclass(frozen=True)
class Slot:
    index: int  # global slot number; also the video file index
    task: str
    k: int  # k-th episode of this task
    role: str  # "demo" | "video"


def plan_slots(cfg: CollectConfig) -> list[Slot]:
    """Every episode to collect, in dataset order, with its role under the seen/unseen protocol."""
    tasks = resolve_tasks(cfg.tasks)
    seen = set(resolve_tasks(cfg.seen_tasks)) if cfg.seen_tasks else set()
    by_task = {resolve_tasks([t])[0]: f for t, f in cfg.demo_fraction_by_task.items()}
    slots = []
    for task in tasks:
        fraction = by_task.get(task, cfg.demo_fraction if task in seen else 0.0)
        n_demo = round(fraction * cfg.episodes_per_task)
        for k in range(cfg.episodes_per_task):
            slots.append(Slot(len(slots), task, k, "demo" if k < n_demo else "video"))
    return slots


def layout_seed(seed: int, task: str, k: int, attempt: int) -> int:
    """The layout seed of one attempt; evaluation draws from a different stream (tag 1)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(task.encode()), k, attempt, 0])
    return int(ss.generate_state(1)[0])


def behaviour(cfg: CollectConfig, role: str) -> str:
    """What drives an episode of `role`: `expert` (every demo) or `cfg.video_behaviour` (video)."""
    return cfg.video_behaviour if role == "video" else "expert"


def record_attempt(env, cfg: CollectConfig, seed: int, how: str = "expert") -> tuple[dict, int | None]:
    """Run the expert (`how="play"`: perturbed, `sim/play.py`) from a fresh layout -> (per-step
    arrays, step of first success or None)."""
    rng = np.random.default_rng(seed)
    play = Play(cfg, np.random.default_rng([seed, 1])) if how == "play" else None
    state = env.reset(seed)
    rgb, depth, states, actions, success = [], [], [], [], []
    first_success = None
    for t in range(cfg.max_steps + cfg.post_success_steps):
        frame_rgb, frame_depth = env.render()
        action = env.expert_action(state)
        if play is not None:
            action = play.act(action, state)
        if cfg.action_noise_std > 0:
            action = np.clip(action + rng.normal(0.0, cfg.action_noise_std, action.shape), -1, 1).astype(np.float32)
        rgb.append(frame_rgb)
        depth.append(frame_depth)
        states.append(state.astype(np.float32))
        actions.append(action)
        state, ok = env.step(action)
        success.append(ok)
        if ok and first_success is None:
            first_success = t
        if first_success is not None and t - first_success >= cfg.post_success_steps:
            break
        if first_success is None and t + 1 >= cfg.max_steps:
            break
    arrays = {
        "rgb": np.stack(rgb),
        "depth": np.stack(depth),
        "states": np.stack(states),
        "actions": np.stack(actions),
        "success": np.array(success),
    }
    return arrays, first_success


# ---------------------------------------------------------------- workers

_worker: dict = {}


def _init_worker(out: str, cfg_dict: dict, features: Features) -> None:
    # The experts' gains trip a harmless "may be too high" warning on every episode.
    warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    _worker.update(cfg=CollectConfig(**cfg_dict), features=features, env=None, task=None)
    _worker["writer"] = LeRobotWriter(
        Path(out), features, crf=cfg_dict["video_crf"], depth_max_m=cfg_dict["depth_max_m"]
    )


def _env_for(task: str):
    from unilact.sim.metaworld import TaskEnv

    if _worker["task"] != task:
        if _worker["env"] is not None:
            _worker["env"].close()
        f = _worker["features"]
        _worker["env"], _worker["task"] = TaskEnv(task, f.camera, f.height), task
    return _worker["env"]


def _run_slot(slot: Slot) -> dict:
    """Collect one slot: retry fresh layouts until success or max_attempts; stage the result."""
    cfg, writer = _worker["cfg"], _worker["writer"]
    env = _env_for(slot.task)
    start, steps = time.perf_counter(), 0
    for attempt in range(cfg.max_attempts):
        seed = layout_seed(cfg.seed, slot.task, slot.k, attempt)
        arrays, first_success = record_attempt(env, cfg, seed, behaviour(cfg, slot.role))
        steps += len(arrays["actions"])
        if first_success is None:
            continue
        rng = np.random.default_rng(seed + 1)
        ep = Episode(
            **arrays,
            instruction=instructions.sample_instruction(slot.task, rng),
            task=slot.task,
            fps=FPS,
            role=slot.role,
            index=slot.index,
        )
        meta = {
            "layout_seed": seed,
            "attempts": attempt + 1,
            "success_step": first_success,
            "steps": steps,
            "behaviour": behaviour(cfg, slot.role),
        }
        writer.write_episode(slot.index, ep, meta)
        return {
            "slot": slot.index,
            "task": slot.task,
            "ok": True,
            "failures": attempt,
            "steps": steps,
            "seconds": time.perf_counter() - start,
            "pid": os.getpid(),
        }
    write_json_atomic(
        writer.staging / f"failed_{slot.index:06d}.json", {"slot": slot.index, "task": slot.task, "steps": steps}
    )
    return {
        "slot": slot.index,
        "task": slot.task,
        "ok": False,
        "failures": cfg.max_attempts,
        "steps": steps,
        "seconds": time.perf_counter() - start,
        "pid": os.getpid(),
    }


def _close_worker() -> None:
    if _worker.get("env") is not None:
        _worker["env"].close()
        _worker["env"] = None


# ---------------------------------------------------------------- driver


def _identity(cfg: CollectConfig) -> dict:
    d = dataclasses.asdict(cfg)
    for k in _RUNTIME_FIELDS:
        d.pop(k)
    return d


def _diff(a: dict, b: dict) -> str:
    keys = [k for k in a if a.get(k) != b.get(k)] + [k for k in b if k not in a]
    return ", ".join(f"collect.{k}: {b.get(k)!r} here vs {a.get(k)!r} there" for k in keys)


def _prepare_out(out: Path, cfg: CollectConfig, resume: bool, total: int) -> str:
    """Check what `out` holds -> 'new' | 'resume' | 'complete'. Never deletes anything."""
    ident = _identity(cfg)
    marker = out / PARTIAL_MARKER
    if marker.exists():
        state = json.loads(marker.read_text())
        if not resume:
            raise ConfigError(f"{out}: holds an interrupted collection; add --resume to finish it")
        if state.get("collect") != ident:
            raise ConfigError(f"{out}: --resume with different settings ({_diff(state['collect'], ident)})")
        return "resume"
    if (out / "meta/info.json").exists():
        extra = out / "meta/unilact.json"
        stored = json.loads(extra.read_text()).get("collect") if extra.exists() else None
        if stored is None:
            raise ConfigError(f"{out}: is a dataset not written by `unilact collect`; choose another --out")
        if stored != ident:
            raise ConfigError(
                f"{out}: already holds a complete dataset collected differently ({_diff(stored, ident)}); choose another --out"
            )
        return "complete"
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"{out}: exists and is not a unilact dataset; nothing was written (choose another --out)")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, {"collect": ident, "total_slots": total, "started": time.time()})
    return "new"


def collect(cfg: CollectConfig, out: str | Path, resume: bool = False, progress: bool = True) -> dict:
    """Collect `cfg` into `out` (new, resumed or already complete) -> summary dict."""
    out = Path(out)
    check_camera(cfg.camera)
    slots = plan_slots(cfg)
    state = _prepare_out(out, cfg, resume, len(slots))
    if state == "complete":
        log.info("%s is already complete", out)
        return {**json.loads((out / "meta/unilact.json").read_text())["summary"], "already_complete": True}

    features = Features(cfg.camera, cfg.resolution, cfg.resolution, STATE_DIM, ACTION_DIM, FPS, cfg.rgb_format)
    writer = LeRobotWriter(out, features, crf=cfg.video_crf, depth_max_m=cfg.depth_max_m)
    removed = writer.clean_temporaries()
    done = set(writer.staged_slots()) | {int(p.stem.split("_")[1]) for p in (out / STAGING).glob("failed_*.json")}
    todo = [s for s in slots if s.index not in done]
    if state == "resume":
        log.info("resuming %s: %d/%d slots done, %d half-written files removed", out, len(done), len(slots), removed)

    results = _run_slots(todo, out, cfg, features, progress, already=len(done), total=len(slots))
    summary = _summarise(out, slots, results)
    extra = {
        "source": "metaworld",
        "collect": _identity(cfg),
        "camera": cfg.camera,
        "tasks": resolve_tasks(cfg.tasks),
        "seen_tasks": [t for t in resolve_tasks(cfg.tasks) if any(s.task == t and s.role == "demo" for s in slots)],
        "instructions": {
            t: {"train": instructions.training_instructions(t), "held_out": instructions.held_out_instructions(t)}
            for t in resolve_tasks(cfg.tasks)
        },
        "summary": summary,
    }
    writer.finalize(robot_type="sawyer", extra_meta=extra)
    return summary


def _run_slots(todo, out, cfg, features, progress, already, total) -> list[dict]:
    results: list[dict] = []
    bar = tqdm(total=total, initial=already, desc="collect", unit="ep", disable=not progress, dynamic_ncols=True)
    t0, steps, ok = time.perf_counter(), 0, 0

    def update(r):
        nonlocal steps, ok
        results.append(r)
        steps += r["steps"]
        ok += r["ok"]
        tries = sum(x["failures"] + x["ok"] for x in results)
        bar.update(1)
        bar.set_postfix(success=f"{ok / max(1, tries):.0%}", steps_s=f"{steps / (time.perf_counter() - t0):.0f}")

    init_args = (str(out), dataclasses.asdict(cfg), features)
    try:
        if cfg.workers == 1 or len(todo) <= 1:
            _init_worker(*init_args)
            try:
                for slot in todo:
                    update(_run_slot(slot))
            finally:
                _close_worker()
        else:
            ctx = mp.get_context("spawn")  # fresh interpreters: no GL or MuJoCo state crosses a fork
            with ctx.Pool(min(cfg.workers, len(todo)), initializer=_init_worker, initargs=init_args) as pool:
                for r in pool.imap_unordered(_run_slot, todo, chunksize=1):
                    update(r)
    finally:
        bar.close()
    for r in results:
        r["wall"] = time.perf_counter() - t0
    return results


def _summarise(out: Path, slots: list[Slot], results: list[dict]) -> dict:
    """Counts from the staged records (so a resumed run reports the whole dataset) + this run's speed."""
    staging = out / STAGING
    staged = [json.loads(p.read_text()) for p in sorted(staging.glob("episode_*.json"))]
    failed = [json.loads(p.read_text()) for p in sorted(staging.glob("failed_*.json"))]
    per_task: dict[str, dict] = {}
    for s in slots:
        per_task.setdefault(s.task, {"episodes": 0, "demo": 0, "video": 0, "failed_attempts": 0, "gave_up": 0})
    for r in staged:
        t = per_task[r["task_name"]]
        t["episodes"] += 1
        t[r["role"]] += 1
        t["failed_attempts"] += r["attempts"] - 1
    for r in failed:
        per_task[r["task"]]["gave_up"] += 1
    steps = sum(r["steps"] for r in results)
    wall = max((r["wall"] for r in results), default=0.0)
    busy: dict[int, list[float]] = {}
    for r in results:
        b = busy.setdefault(r["pid"], [0, 0.0])
        b[0] += r["steps"]
        b[1] += r["seconds"]
    per_worker = [s / t for s, t in busy.values() if t > 0]
    rss_main = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    rss_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # the largest child
    return {
        "episodes": len(staged),
        "frames": sum(r["length"] for r in staged),
        "requested": len(slots),
        "failed_attempts": sum(t["failed_attempts"] for t in per_task.values()),
        "gave_up": len(failed),
        "per_task": per_task,
        "this_run": {
            "env_steps": steps,
            "wall_s": round(wall, 2),
            "steps_per_s": round(steps / wall, 1) if wall else None,
            "steps_per_s_per_worker": round(float(np.mean(per_worker)), 1) if per_worker else None,
            "workers": len(busy),
            "peak_rss_mb_main": round(rss_main, 1),
            "peak_rss_mb_largest_child": round(rss_child, 1),
        },
    }
