"""Closed-loop Meta-World evaluation: success per task with Wilson 95% intervals, videos and a plot.

    policy = Policy.from_pretrained("runs/finetune")
    result = evaluate(policy, ["reach-v3", "push-v3"], "runs/finetune/eval", seen_tasks=["reach-v3"])
    print(write_eval_markdown(result))

Every episode starts from a layout drawn from an *evaluation* seed (`eval_seed`, tag 1), a stream
separate from the collector's `layout_seed` (tag 0), so no evaluated layout was recorded for
training. The policy sees frames from the collector's camera at the collector's resolution. It
re-plans every `execute` steps from the current frame; with `num_envs > 1` that many episodes of
one task run in lockstep and the policy is called once per re-plan on the whole batch.

`out/` receives `eval.json` (written atomically), `success.png` and `videos/<task>_<i>.mp4`.
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from unilact.atomic import atomic_path, write_json_atomic
from unilact.data.media import encode_video
from unilact.errors import ConfigError, UnilactError
from unilact.eval.provenance import provenance
from unilact.eval.study_stats import mean_rate
from unilact.sim import instructions as paraphrases
from unilact.sim.metaworld import FPS, TaskEnv, check_camera, resolve_tasks

log = logging.getLogger(__name__)

ACTION_DIM = 4
EVAL_TAG = 1  # `layout_seed` (collection) hashes tag 0 into its seed sequence
INSTRUCTION_MODES = ("train", "held_out")
VIDEO_CRF = 23


class ActingPolicy(Protocol):
    """What `evaluate` needs: `unilact.policy.Policy`, or any object with these two methods."""

    def reset(self) -> None: ...

    def act(self, rgb: np.ndarray, instruction: str | list[str]) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    index: int  # episode number within its task
    seed: int
    instruction: str
    success: bool = False
    steps: int = 0
    frames: list[np.ndarray] | None = field(default=None, repr=False)  # video frames, when recorded


@dataclass
class Counters:
    env_steps: int = 0
    policy_calls: int = 0
    policy_s: float = 0.0
    execute: int | None = None  # resolved from the first chunk when not given


# ---------------------------------------------------------------- statistics and seeds


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of `k` successes in `n` trials (z = 1.96: 95%). n = 0 -> (0, 1)."""
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p, z2 = k / n, z * z
    denom = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def eval_seed(seed: int, task: str, episode: int) -> int:
    """Layout seed of evaluation episode `episode` of `task`: the collector's hash with tag 1."""
    ss = np.random.SeedSequence([seed, zlib.crc32(task.encode()), episode, 0, EVAL_TAG])
    return int(ss.generate_state(1)[0])


def episode_instruction(task: str, mode: str, episode: int) -> str:
    """`train`: the first training paraphrase; `held_out`: the held-out ones, cycled over episodes."""
    if mode == "train":
        return paraphrases.training_instructions(task)[0]
    if mode == "held_out":
        options = paraphrases.held_out_instructions(task)
        return options[episode % len(options)]
    raise ConfigError(f"unknown instruction mode {_mode_hint(mode)}")


def _mode_hint(mode: str) -> str:
    return f"{mode!r}; choose one of {', '.join(INSTRUCTION_MODES)}"


# ---------------------------------------------------------------- rollouts


def _act(policy: ActingPolicy, rgb: np.ndarray, texts: list[str], counters: Counters) -> np.ndarray:
    """One batched policy call -> validated (B, k, 4) float32 actions clipped to [-1, 1]."""
    start = time.perf_counter()
    chunk = np.asarray(policy.act(rgb, texts), dtype=np.float32)
    counters.policy_s += time.perf_counter() - start
    counters.policy_calls += 1
    if chunk.ndim != 3 or chunk.shape[0] != len(rgb) or chunk.shape[2] != ACTION_DIM:
        raise UnilactError(
            f"policy.act on {len(rgb)} frames returned shape {chunk.shape}; expected ({len(rgb)}, k, {ACTION_DIM})"
        )
    if not np.isfinite(chunk).all():
        raise UnilactError("policy.act returned non-finite actions")
    if counters.execute is None:
        counters.execute = chunk.shape[1]
    if counters.execute > chunk.shape[1]:
        raise ConfigError(f"execute={counters.execute} but the policy returns chunks of {chunk.shape[1]} actions")
    return np.clip(chunk, -1.0, 1.0)


def run_batch(
    policy: ActingPolicy,
    envs: list[TaskEnv],
    episodes: list[EpisodeResult],
    max_steps: int,
    counters: Counters,
    record: Collection[int] = (),
) -> list[EpisodeResult]:
    """Run `episodes` in lockstep, one per env, until success or `max_steps`; fills them in place.

    Finished episodes drop out of the batch; the rest re-plan together every `counters.execute`
    steps. Episodes whose `index` is in `record` keep every frame (for videos)."""
    policy.reset()
    for env, ep in zip(envs, episodes, strict=False):
        env.reset(ep.seed)
        ep.frames = [] if ep.index in record else None
    active = list(range(len(episodes)))
    plan: dict[int, np.ndarray] = {}
    pos = 0  # actions executed from the current chunks
    for _ in range(max_steps):
        replan = not plan or pos == counters.execute
        frames = {i: envs[i].render()[0] for i in active if replan or episodes[i].frames is not None}
        for i in active:
            if episodes[i].frames is not None:
                episodes[i].frames.append(frames[i])
        if replan:
            chunk = _act(
                policy, np.stack([frames[i] for i in active]), [episodes[i].instruction for i in active], counters
            )
            plan, pos = dict(zip(active, chunk, strict=True)), 0
        for i in list(active):
            _, ok = envs[i].step(plan[i][pos])
            episodes[i].steps += 1
            if ok:
                episodes[i].success = True
                active.remove(i)
        pos += 1
        if not active:
            break
    for i, ep in enumerate(episodes):
        if ep.frames is not None:
            ep.frames.append(envs[i].render()[0])
    counters.env_steps += sum(ep.steps for ep in episodes)
    return episodes


def evaluate_task(
    policy: ActingPolicy,
    task: str,
    episodes: int,
    counters: Counters,
    *,
    max_steps: int,
    seed: int,
    num_envs: int,
    videos_per_task: int,
    camera: str,
    resolution: int,
    instructions: str,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """All `episodes` of one task, `num_envs` at a time -> results in episode order."""
    planned = [
        EpisodeResult(i, eval_seed(seed, task, i), episode_instruction(task, instructions, i)) for i in range(episodes)
    ]
    envs = []
    try:
        for _ in range(min(num_envs, episodes)):
            envs.append(TaskEnv(task, camera, resolution))
        for start in range(0, episodes, num_envs):
            batch = planned[start : start + num_envs]
            run_batch(policy, envs, batch, max_steps, counters, record=set(range(videos_per_task)))
            for ep in batch:
                if on_episode is not None:
                    on_episode(ep)
    finally:
        for env in envs:
            env.close()
    return planned


# ---------------------------------------------------------------- the entry point


def _is_int(value, low: int) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= low


def _check_args(episodes, max_steps, execute, num_envs, videos_per_task, camera, resolution, instructions) -> None:
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    for name, value, low in (
        ("episodes", episodes, 1),
        ("max_steps", max_steps, 1),
        ("num_envs", num_envs, 1),
        ("videos_per_task", videos_per_task, 0),
        ("resolution", resolution, 8),
    ):
        if not _is_int(value, low):
            raise ConfigError(f"evaluate: {name} must be an integer >= {low}, got {value!r}")
    if max_steps > SawyerXYZEnv.max_path_length:
        raise ConfigError(
            f"evaluate: max_steps={max_steps} exceeds Meta-World's episode cap of {SawyerXYZEnv.max_path_length} steps"
        )
    if execute is not None and not _is_int(execute, 1):
        raise ConfigError(f"evaluate: execute must be None (the whole chunk) or an integer >= 1, got {execute!r}")
    if instructions not in INSTRUCTION_MODES:
        raise ConfigError(f"evaluate: unknown instructions mode {_mode_hint(instructions)}")
    check_camera(camera)


def evaluate(
    policy: ActingPolicy,
    tasks: list[str],
    out: str | Path,
    episodes: int = 10,
    seen_tasks: list[str] | None = None,
    max_steps: int = 250,
    execute: int | None = None,
    seed: int = 0,
    num_envs: int = 1,
    videos_per_task: int = 2,
    camera: str | None = None,
    resolution: int | None = None,
    instructions: str = "train",
    progress: bool = True,
) -> dict:
    """Evaluate `policy` closed loop on `tasks`, `episodes` each -> the dict written to `out/eval.json`.

    `seen_tasks`: the tasks with action-labelled training demos (None: every task counts as seen).
    `execute`: actions run from each chunk before re-planning (None: the whole chunk).
    `instructions`: "train" (first training paraphrase) or "held_out" (held-out paraphrases, cycled).
    `camera` / `resolution`: what renders the frames; None = the camera of the policy's training
    frames (`policy.camera`), or `workspace` at 128 px for an acting object that records none. Another
    camera than the policy's is evaluated on purpose only: it is logged, and eval.json names both."""
    trained = getattr(policy, "camera", None)
    camera = camera or (trained["name"] if trained else "workspace")
    resolution = resolution or (trained["resolution"] if trained else 128)
    if trained and (camera, resolution) != (trained["name"], trained["resolution"]):
        log.warning(
            "evaluate: the policy was trained on %s frames at %d px, evaluated on %s at %d px",
            trained["name"],
            trained["resolution"],
            camera,
            resolution,
        )
    _check_args(episodes, max_steps, execute, num_envs, videos_per_task, camera, resolution, instructions)
    tasks = resolve_tasks(tasks)
    seen = set(tasks) if seen_tasks is None else set(resolve_tasks(seen_tasks))
    out = Path(out)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    counters = Counters(execute=execute)
    start = time.perf_counter()
    per_task, videos = {}, []
    with tqdm(total=len(tasks) * episodes, desc="eval", unit="ep", disable=not progress, dynamic_ncols=True) as bar:
        done = {"n": 0, "ok": 0}

        def on_episode(ep: EpisodeResult) -> None:
            done["n"] += 1
            done["ok"] += ep.success
            bar.update(1)
            bar.set_postfix(success=f"{done['ok'] / done['n']:.0%}")

        for task in tasks:
            bar.set_description(f"eval {task}")
            results = evaluate_task(
                policy,
                task,
                episodes,
                counters,
                max_steps=max_steps,
                seed=seed,
                num_envs=num_envs,
                videos_per_task=videos_per_task,
                camera=camera,
                resolution=resolution,
                instructions=instructions,
                on_episode=on_episode,
            )
            videos += _write_videos(out / "videos", task, results)
            per_task[task] = task_summary(results, task in seen)
    wall = time.perf_counter() - start
    result = summarize(per_task, wall, counters)
    result["settings"] = {
        "episodes": episodes,
        "max_steps": max_steps,
        "execute": counters.execute,
        "execute_setting": execute,
        "seed": seed,
        "seed_stream": f"eval_seed (SeedSequence tag {EVAL_TAG}; collection uses tag 0)",
        "num_envs": num_envs,
        "camera": camera,
        "resolution": resolution,
        "policy_camera": trained,
        "instructions": instructions,
        "decode": getattr(policy, "decode", None),  # None: an acting object without the choice
    }
    result.update(provenance(policy))
    result["videos"] = videos
    plot_success(result, out / "success.png")
    write_json_atomic(out / "eval.json", result)  # last: an eval folder with eval.json is complete
    return result


def _write_videos(folder: Path, task: str, results: list[EpisodeResult]) -> list[str]:
    paths = []
    for ep in results:
        if ep.frames:
            path = folder / f"{task}_{ep.index}.mp4"
            encode_video(np.stack(ep.frames), path, fps=FPS, crf=VIDEO_CRF)
            paths.append(f"videos/{path.name}")
            ep.frames = None  # free the memory
    return paths


def task_summary(results: list[EpisodeResult], seen: bool) -> dict:
    k, n = sum(ep.success for ep in results), len(results)
    return {
        "successes": k,
        "episodes": n,
        "rate": k / n,
        "ci95": list(wilson(k, n)),
        "seen": seen,
        "mean_steps": float(np.mean([ep.steps for ep in results])),
        "per_episode": [
            {
                "episode": ep.index,
                "seed": ep.seed,
                "instruction": ep.instruction,
                "success": ep.success,
                "steps": ep.steps,
            }
            for ep in results
        ],
    }


def summarize(per_task: dict, wall: float, counters: Counters) -> dict:
    overall = mean_rate(per_task, None)
    return {
        "tasks": per_task,
        "seen": mean_rate(per_task, True),
        "unseen": mean_rate(per_task, False),
        "overall": overall,
        "pc_success": 100.0 * overall,
        "wall_s": round(wall, 3),
        "env_steps": counters.env_steps,
        "env_steps_per_s": round(counters.env_steps / wall, 1) if wall > 0 else None,
        "policy_calls": counters.policy_calls,
        "policy_s": round(counters.policy_s, 3),
    }


# ---------------------------------------------------------------- plot and markdown


def plot_success(
    result: dict, path: Path, title: str | None = None, labels: list[str] | None = None, legend: bool = True
) -> Path:
    """Per-task success-rate bars with Wilson 95% error bars, seen and unseen tasks coloured apart.

    `title` / `labels` (one per task) replace the Meta-World title and task-name tick labels;
    `legend=False` leaves out the seen / unseen legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    colours = {True: "tab:blue", False: "tab:orange"}
    names = list(result["tasks"])
    rows = [result["tasks"][n] for n in names]
    rates = np.array([r["rate"] for r in rows])
    lo, hi = np.array([r["ci95"] for r in rows]).T
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(4.0, 0.7 * len(names) + 2), 3.6))
    ax.bar(x, rates, color=[colours[r["seen"]] for r in rows], yerr=[rates - lo, hi - rates], capsize=3)
    ax.set_xticks(x, labels or [n.removesuffix("-v3") for n in names], rotation=40, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.set_title(title or f"Meta-World closed loop: {result['pc_success']:.1f}% overall")
    present = sorted({r["seen"] for r in rows}, reverse=True)
    if legend:
        ax.legend(
            handles=[Patch(color=colours[s], label="seen" if s else "unseen") for s in present], loc="upper right"
        )
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def write_eval_markdown(result: dict) -> str:
    """A markdown table of an `evaluate` result: task, seen/unseen, k/n, rate, 95% CI, then the means."""
    lines = ["| task | split | success | rate | 95% CI |", "|---|---|---|---|---|"]
    for task, r in result["tasks"].items():
        lo, hi = r["ci95"]
        lines.append(
            f"| {task} | {'seen' if r['seen'] else 'unseen'} | {r['successes']}/{r['episodes']} | {_pct(r['rate'])} "
            f"| [{_pct(lo)}, {_pct(hi)}] |"
        )
    lines.append("")
    lines.append(
        f"Mean of per-task rates: seen {_pct(result['seen'])}, unseen {_pct(result['unseen'])}, "
        f"overall {_pct(result['overall'])}."
    )
    s = result.get("settings")
    if s and "protocol" in s:  # another benchmark's evaluator states its own protocol
        lines.append(s["protocol"])
    elif s:
        decode = {True: ", latents decoded before acting", False: ", latents skipped"}.get(s.get("decode"), "")
        lines.append(
            f"{s['episodes']} episodes per task on evaluation layout seeds (base seed {s['seed']}), "
            f"≤ {s['max_steps']} steps, re-planning every {s['execute']} steps, {s['instructions']} instructions{decode}."
        )
    lines += provenance_lines(result)
    return "\n".join(lines) + "\n"


def provenance_lines(result: dict) -> list[str]:
    """What an eval.json says it evaluated (`provenance`), as report lines; none for a result
    written before it was recorded."""
    from unilact.config import policy_head_line

    p, code, out = result.get("policy"), result.get("code") or {}, []
    if p:
        out.append(
            f"Policy `{Path(p['path']).name}` (model.safetensors sha256 {p['sha256'][:12]}…; variant {p['variant']}, "
            f"preset {p.get('preset') or 'not recorded'}, training seed {p.get('seed')}, "
            f"initialised from {Path(p['init']).name if p.get('init') else 'scratch'})."
        )
        if "head" in p:
            out.append(policy_head_line(p["head"]))
    if result.get("torch"):
        commit = code.get("commit")
        where = (
            f"code {commit[:12]}{' with uncommitted changes' if code.get('dirty') else ''}"
            if commit
            else "code outside git"
        )
        out.append(
            f"Evaluated by {where}, torch {result['torch']} on {result.get('cpu')} "
            f"({result.get('torch_threads')} threads)."
        )
    return out
