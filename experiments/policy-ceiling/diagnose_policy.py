"""Diagnose a fine-tuned policy (experiments/policy-ceiling/README.md): where does closed-loop success go?

    .venv/bin/python experiments/policy-ceiling/diagnose_policy.py ceiling  --out DIR [--episodes 50]
    .venv/bin/python experiments/policy-ceiling/diagnose_policy.py layouts  --policy RUN --out DIR [--episodes 10]
    .venv/bin/python experiments/policy-ceiling/diagnose_policy.py text     --policy RUN
    .venv/bin/python experiments/policy-ceiling/diagnose_policy.py probe    --policy RUN [--task reach-v3]
    .venv/bin/python experiments/policy-ceiling/diagnose_policy.py reach    --policy RUN [--episodes 50]

- `ceiling`: the scripted expert on the evaluation layouts, executing its actions the way the
  policy's are executed (clipped, gripper binarised to -1 / +1): what a perfect imitator can reach.
- `layouts`: the policy on the layouts of its own training demos vs on evaluation layouts, same
  tasks and episode count: fit (fails on both) vs coverage (fails only on new layouts).
- `text`: held-out action error with the right instruction vs another seen task's instruction
  (if the text were ignored the two would be equal).
- `probe`: ridge regression (`lam_quality.ridge_r2`) from the policy's visual tokens (as the GPT
  sees them, and mean-pooled to one vector) to the object and goal positions in the stored state,
  fit on training demos and scored on held-out demos (R², the mean over x, y, z, and each alone):
  does the front end keep where things are?
- `reach`: the policy on reach's evaluation layouts, tracking the gripper's tool centre: its
  closest approach to the goal, how far the hand follows the goal along each axis, and the error
  split along the camera's ray through the goal (depth, which one view cannot see directly) and
  across it (what the image shows). Beside it: what one view allows (each goal guessed from its
  image position alone), a ridge probe from frame 0's tokens to the goal over fresh layouts, and
  the policy's first action against the expert's on reach's demo frames. Reach succeeds within 5 cm.
Each prints a table and writes `<name>.json` under --out (default: the policy's run directory).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch

from unilact.atomic import write_json_atomic
from unilact.eval.lam_quality import ridge_r2
from unilact.eval.rollout import Counters, EpisodeResult, eval_seed, run_batch, wilson
from unilact.sim.metaworld import MT10, TaskEnv

OBJ, GOAL = slice(4, 7), slice(36, 39)  # Meta-World v3 state: first object's xyz, goal xyz


def ceiling(args) -> dict:
    out = {}
    for task in MT10:
        env = TaskEnv(task, size=16)
        wins = 0
        for i in range(args.episodes):
            state = env.reset(eval_seed(0, task, i))
            for _ in range(args.max_steps):
                a = env.expert_action(state)
                a[-1] = 1.0 if a[-1] > 0 else -1.0
                state, ok = env.step(a)
                if ok:
                    wins += 1
                    break
        env.close()
        out[task] = {"success": wins, "episodes": args.episodes, "ci95": wilson(wins, args.episodes)}
        print(f"{task:24s} {wins:3d}/{args.episodes}", flush=True)
    return out


def _policy_and_data(run: str):
    from unilact.data.cache import FrameCache, default_cache_dir
    from unilact.policy import Policy
    from unilact.train.stage2 import read_policy_meta

    meta = read_policy_meta(run)
    return Policy.from_pretrained(run), meta, FrameCache(default_cache_dir(meta["dataset"]))


def _layout_seeds(dataset: str) -> list[int]:
    """Layout seed of every episode of a collected dataset, in episode order."""
    import pyarrow.parquet as pq

    files = sorted((Path(dataset) / "meta" / "episodes").rglob("*.parquet"))
    rows = [r for f in files for r in pq.read_table(f, columns=["episode_index", "layout_seed"]).to_pylist()]
    return [r["layout_seed"] for r in sorted(rows, key=lambda r: r["episode_index"])]


def layouts(args) -> dict:
    policy, meta, cache = _policy_and_data(args.policy)
    seeds_of = _layout_seeds(meta["dataset"])
    seen = sorted({cache.episodes[i]["task_name"] for i in meta["train_episodes"]})
    collect = json.loads((Path(meta["dataset"]) / "meta" / "unilact.json").read_text())["collect"]
    counters, out = Counters(), {}
    for task in seen:
        train = [i for i in meta["train_episodes"] if cache.episodes[i]["task_name"] == task]
        seeds = {
            "train": [int(seeds_of[i]) for i in train[: args.episodes]],
            "eval": [eval_seed(0, task, i) for i in range(args.episodes)],
        }
        env_list = [TaskEnv(task, collect["camera"], collect["resolution"]) for _ in range(args.num_envs)]
        row = {}
        for split, ss in seeds.items():
            eps = [EpisodeResult(i, s, cache.episodes[train[0]]["instruction"]) for i, s in enumerate(ss)]
            for start in range(0, len(eps), args.num_envs):
                batch = eps[start : start + args.num_envs]
                run_batch(policy, env_list[: len(batch)], batch, args.max_steps, counters)
            row[split] = sum(e.success for e in eps) / len(eps)
        for env in env_list:
            env.close()
        out[task] = row
        print(f"{task:24s} train layouts {row['train']:5.0%}   eval layouts {row['eval']:5.0%}", flush=True)
    return out


def _held_out(meta, cache, n_max=2000):
    """Frame indices of held-out demos (not the last chunk of each) and their tasks."""
    idx, tasks = [], []
    for e in (cache.episodes[i] for i in meta["val_episodes"]):
        frames = range(e["start"], e["start"] + e["length"] - 5)
        idx += list(frames)
        tasks += [e["task_name"]] * len(frames)
    rng = np.random.default_rng(0)
    keep = np.sort(rng.permutation(len(idx))[:n_max])
    return np.asarray(idx)[keep], [tasks[i] for i in keep]


def _first_actions(policy, cache, rows: np.ndarray, sentence: str, batch: int = 64) -> np.ndarray:
    """The policy's first action's xyz (N, 3) on cache frames `rows`, each acted on afresh."""
    out = []
    for s in range(0, len(rows), batch):
        rgb = np.asarray(cache.rgb[rows[s : s + batch]])
        policy.reset()
        out.append(np.asarray(policy.act(rgb, [sentence] * len(rgb)))[:, 0, :3])
    return np.concatenate(out)


def text(args) -> dict:
    policy, meta, cache = _policy_and_data(args.policy)
    idx, tasks = _held_out(meta, cache)
    instr = {cache.episodes[i]["task_name"]: cache.episodes[i]["instruction"] for i in meta["val_episodes"]}
    names = sorted(instr)
    out = {}
    for task in names:
        rows = idx[[t == task for t in tasks]]
        other = names[(names.index(task) + 1) % len(names)]
        truth = np.asarray(cache.actions[rows[:, None] + np.arange(5)])[:, 0, :3]  # first action, xyz
        errs = {}
        for label, sentence in (("right", instr[task]), ("swapped", instr[other])):
            errs[label] = float(np.abs(_first_actions(policy, cache, rows, sentence) - truth).mean())
        out[task] = {**errs, "swapped_with": other}
        print(f"{task:24s} xyz L1 right {errs['right']:.3f}   swapped ({other}) {errs['swapped']:.3f}", flush=True)
    return out


@torch.no_grad()
def _tokens(model, rgb: np.ndarray) -> dict[str, torch.Tensor]:
    """Visual features of frames: `tokens` as the GPT sees them (encoder, pooling, projection),
    `grid` the same without pooling (only for a pooled front end): {name: (B, V, W)}."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2)
    vis = model.image(x.float() / 255.0)
    out = {}
    if model.cfg.visual_pool:
        from unilact.models.policy import _visual_pool

        out["grid"] = model.visual_proj(vis[:, 1:] if model.image.has_cls else vis)
        vis = _visual_pool(vis, model.cfg.visual_pool, model.image.has_cls)
    out["tokens"] = model.visual_proj(vis)
    return out


def probe(args) -> dict:
    policy, meta, cache = _policy_and_data(args.policy)
    model = policy.model.eval()
    splits = {}
    for name, eps in (("train", meta["train_episodes"]), ("test", meta["val_episodes"])):
        picked = [e for e in (cache.episodes[i] for i in eps) if args.task in (None, e["task_name"])]
        if not picked:
            raise SystemExit(f"probe --task {args.task}: no {name} demos of that task in {meta['dataset']}")
        rows = np.concatenate([np.arange(e["start"], e["start"] + e["length"], 4) for e in picked])
        parts = [_tokens(model, cache.rgb[rows[s : s + 128]]) for s in range(0, len(rows), 128)]
        feats = {k: torch.cat([p[k] for p in parts]).numpy() for k in parts[0]}
        state = np.asarray(cache.states[rows])
        splits[name] = (feats, np.concatenate([state[:, OBJ], state[:, GOAL]], 1))
    (ftr, ytr), (fte, yte) = splits["train"], splits["test"]
    out = {}
    for kind in ftr:  # every token flattened, and the mean token
        for label, fn in ((kind, lambda f: f.reshape(len(f), -1)), (f"{kind}-mean", lambda f: f.mean(1))):
            for target, cols in (("object", slice(0, 3)), ("goal", slice(3, 6))):
                out[f"{label}/{target}"] = ridge_r2(
                    fn(ftr[kind]), ytr[:, cols], fn(fte[kind]), yte[:, cols], args.ridge
                )
                for axis, c in zip("xyz", range(cols.start, cols.stop), strict=True):  # each coordinate alone
                    out[f"{label}/{target}.{axis}"] = ridge_r2(
                        fn(ftr[kind]), ytr[:, c : c + 1], fn(fte[kind]), yte[:, c : c + 1], args.ridge
                    )
    for k, v in out.items():
        print(f"R^2 {k:20s} {v:6.3f}")
    return out


class _TracedEnv(TaskEnv):
    """A TaskEnv that keeps the tool centre's and the goal's positions at every step."""

    def reset(self, layout_seed: int) -> np.ndarray:
        state = super().reset(layout_seed)
        self.trace = [(np.array(self.env.tcp_center), state[GOAL].copy())]
        return state

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        state, ok = super().step(action)
        self.trace.append((np.array(self.env.tcp_center), state[GOAL].copy()))
        return state, ok


def _eye(env: TaskEnv) -> np.ndarray:
    """The camera's position (world, m) of `env`'s last render: a mono render is seen from the
    middle of the scene's two stereo eyes (camera[0] alone is the left one, half an ipd aside)."""
    cams = env.camera.renderer.scene.camera
    return (np.array(cams[0].pos) + np.array(cams[1].pos)) / 2


def one_view_ceiling(env: TaskEnv, eye: np.ndarray, size: int = 64, bin_px: float = 0.25, n: int = 1_000_000) -> dict:
    """What one view allows on reach: goals drawn from the task's goal box, each seen only as its
    image position at `size` px (to `bin_px`), guessed as the mean goal of that image position
    (fit on one half of the draws, scored on the other) -> the share of guesses within 5 cm."""
    cam = env.camera.renderer.scene.camera[0]
    fwd, up = np.array(cam.forward), np.array(cam.up)
    right, tan = np.cross(fwd, up), np.tan(np.deg2rad(env.env.model.vis.global_.fovy) / 2)
    space = env.env._random_reset_space
    lo, hi = space.low[3:6], space.high[3:6]  # reach's layout vector: object xyz, then goal xyz
    goals = lo + (hi - lo) * np.random.default_rng(0).random((n, 3))
    d = goals - eye
    uv = np.stack([d @ right, d @ up], 1) / (d @ fwd)[:, None] / tan * size / 2  # pixels from the centre
    _, cell = np.unique(np.round(uv / bin_px).astype(np.int64), axis=0, return_inverse=True)
    cell = cell.ravel()
    fit, test = slice(0, n // 2), slice(n // 2, None)
    count = np.bincount(cell[fit], minlength=cell.max() + 1)
    mean = np.stack([np.bincount(cell[fit], goals[fit, k], minlength=len(count)) for k in range(3)], 1)
    ok = count[cell[test]] > 0
    guess = mean[cell[test][ok]] / count[cell[test][ok], None]
    err = np.linalg.norm(guess - goals[test][ok], axis=1)
    centre = np.linalg.norm(goals - (lo + hi) / 2, axis=1)
    return {
        "size": size,
        "bin_px": bin_px,
        "goal_low": lo.tolist(),
        "goal_high": hi.tolist(),
        "success": float(np.mean(err < 0.05)),
        "median_error": float(np.median(err)),
        "box_centre_success": float(np.mean(centre < 0.05)),
    }


def split_error(err: np.ndarray, goal: np.ndarray, eye: np.ndarray) -> dict[str, float]:
    """A reach error (hand - goal, metres) in the camera's frame at the goal: `along` its ray from
    `eye` through `goal` (depth: positive = beyond the goal), `right` and `up` across it (what moves
    the hand in the image: up = towards the image's top)."""
    ray = (goal - eye) / np.linalg.norm(goal - eye)
    right = np.cross(ray, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, ray)
    return {"along": float(err @ ray), "right": float(err @ right), "up": float(err @ up)}


def _first_frame_probe(model, env: TaskEnv, size: int, layouts: int = 600) -> dict[str, float]:
    """R² of a ridge probe from the tokens of frame 0 (the hand at its start, the goal only a
    marker) to each goal coordinate, over fresh layouts (3/4 fit, 1/4 scored)."""
    from unilact.data.cache import resize_rgb

    frames, goals = [], []
    for seed in range(layouts):
        state = env.reset(10_000 + seed)  # not an evaluation layout (eval_seed draws 32-bit seeds)
        frames.append(resize_rgb(env.render()[0][None], size)[0])
        goals.append(state[GOAL])
    feats = _tokens(model, np.stack(frames))["tokens"].numpy().reshape(layouts, -1)
    goals, fit = np.stack(goals), layouts * 3 // 4
    return {
        ax: ridge_r2(feats[:fit], goals[:fit, k : k + 1], feats[fit:], goals[fit:, k : k + 1])
        for k, ax in enumerate("xyz")
    }


def _demo_actions(policy, meta, cache) -> dict:
    """Mean |action| per arm axis, the expert's and the policy's first action, on reach's training
    and held-out demo frames: at frame 0 and over every frame. A policy that shrinks an axis towards
    zero where the expert moves along it will not close that axis's offset in closed loop."""
    out = {}
    for split in ("train_episodes", "val_episodes"):
        eps = [cache.episodes[i] for i in meta[split] if cache.episodes[i]["task_name"] == "reach-v3"]
        rows = np.concatenate([np.arange(e["start"], e["start"] + e["length"] - 5) for e in eps])
        first = np.searchsorted(rows, [e["start"] for e in eps])
        expert = np.asarray(cache.actions[rows])[:, :3]
        pred = _first_actions(policy, cache, rows, eps[0]["instruction"])
        out[split.split("_")[0]] = {
            ax: {
                "expert_frame0": float(np.abs(expert[first, k]).mean()),
                "policy_frame0": float(np.abs(pred[first, k]).mean()),
                "expert_all": float(np.abs(expert[:, k]).mean()),
                "policy_all": float(np.abs(pred[:, k]).mean()),
                "corr_all": float(np.corrcoef(expert[:, k], pred[:, k])[0, 1]),
            }
            for k, ax in enumerate("xyz")
        }
    return out


def miss_summary(rows: list[dict]) -> tuple[dict | None, dict | None]:
    """The failed episodes' median |miss| and mean signed miss at the closest approach (total and split
    along / right / up of the camera ray); (None, None) when every episode succeeded."""
    fail = [r for r in rows if not r["success"]]
    if not fail:
        return None, None
    parts = ("min_dist", "along", "right", "up")
    return (
        {k: float(np.median([abs(r[k]) for r in fail])) for k in parts},
        {k: float(np.mean([r[k] for r in fail])) for k in parts[1:]},
    )


def reach(args) -> dict:
    policy, meta, cache = _policy_and_data(args.policy)
    collect = json.loads((Path(meta["dataset"]) / "meta" / "unilact.json").read_text())["collect"]
    envs = [_TracedEnv("reach-v3", collect["camera"], collect["resolution"]) for _ in range(args.num_envs)]
    envs[0].reset(0)
    envs[0].render()
    eye, size = _eye(envs[0]), policy.model.cfg.image_size
    ceiling_1v = {f"{b}px": one_view_ceiling(envs[0], eye, size, b) for b in (0.25, 1.0)}
    probe0 = _first_frame_probe(policy.model.eval(), envs[0], size)
    demo = _demo_actions(policy, meta, cache)
    counters, rows = Counters(), []
    eps = [EpisodeResult(i, eval_seed(0, "reach-v3", i), "reach the red goal marker") for i in range(args.episodes)]
    for start in range(0, len(eps), args.num_envs):
        batch = eps[start : start + args.num_envs]
        run_batch(policy, envs[: len(batch)], batch, args.max_steps, counters)
        for ep, env in zip(batch, envs, strict=False):
            tcp, goal = (np.stack(a) for a in zip(*env.trace, strict=True))  # (T, 3) each
            err = tcp - goal
            t = int(np.linalg.norm(err, axis=1).argmin())  # the closest approach
            rows.append(
                {
                    "episode": ep.index,
                    "success": ep.success,
                    "goal": goal[t].tolist(),
                    "start": tcp[0].tolist(),
                    "start_dist": float(np.linalg.norm(err[0])),
                    "min_dist": float(np.linalg.norm(err[t])),
                    "final_dist": float(np.linalg.norm(err[-1])),
                    "err_xyz": err[t].tolist(),
                    **split_error(err[t], goal[t], eye),
                }
            )
    for env in envs:
        env.close()
    goals = np.array([r["goal"] for r in rows])
    hands = goals + np.array([r["err_xyz"] for r in rows])
    fail_abs, fail_mean = miss_summary(rows)
    summary = {
        "success": sum(r["success"] for r in rows),
        "episodes": len(rows),
        "within_10cm": sum(r["min_dist"] < 0.10 for r in rows),
        "camera_pos": eye.tolist(),
        "hand_follows_goal": {ax: float(np.polyfit(goals[:, k], hands[:, k], 1)[0]) for k, ax in enumerate("xyz")},
        "failures_median_abs": fail_abs,
        "failures_mean": fail_mean,
        "one_view_ceiling": ceiling_1v,
        "first_frame_probe_r2": probe0,
        "demo_actions": demo,
    }
    m, b, f = summary["failures_median_abs"], summary["failures_mean"], summary["hand_follows_goal"]
    misses = (
        (
            f"Failures' median |error| {m['min_dist']:.3f} m: along the camera ray {m['along']:.3f}, across it "
            f"right {m['right']:.3f}, up {m['up']:.3f} (mean signed {b['along']:+.3f}, {b['right']:+.3f}, "
            f"{b['up']:+.3f})"
        )
        if m
        else "No failures."
    )
    print(
        f"reach: {summary['success']}/{len(rows)} within 5 cm, {summary['within_10cm']} within 10 cm at the closest "
        f"approach; there the hand follows the goal by x {f['x']:.2f}, y {f['y']:.2f}, z {f['z']:.2f} (slope; 1 = "
        f"exactly). {misses}"
    )
    print(
        f"one view's ceiling (the mean goal of each image position at {size} px, to 1/4 or 1 px): "
        f"{ceiling_1v['0.25px']['success']:.0%}, {ceiling_1v['1.0px']['success']:.0%}; frame-0 tokens -> goal R² "
        + ", ".join(f"{ax} {v:.2f}" for ax, v in probe0.items())
    )
    for split, axes in demo.items():
        print(
            f"{split} demos, mean |first action| expert / policy at frame 0: "
            + ", ".join(f"{ax} {v['expert_frame0']:.2f} / {v['policy_frame0']:.2f}" for ax, v in axes.items())
            + "; every frame: "
            + ", ".join(f"{ax} {v['expert_all']:.2f} / {v['policy_all']:.2f}" for ax, v in axes.items())
        )
    return {"summary": summary, "episodes": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["ceiling", "layouts", "text", "probe", "reach"])
    ap.add_argument("--policy")
    ap.add_argument("--out")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-steps", type=int, default=250)
    ap.add_argument("--num-envs", type=int, default=5)
    ap.add_argument("--task", help="probe: frames of this task's demos only (default: every seen task)")
    ap.add_argument("--ridge", type=float, default=1.0, help="ridge strength (lam_quality.ridge_r2: lam * n / 100)")
    args = ap.parse_args()
    if args.what != "ceiling" and not args.policy:
        ap.error(f"{args.what} needs --policy RUN")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    result = globals()[args.what](args)
    out = Path(args.out or args.policy)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / f"diagnose-{args.what}.json", {"args": vars(args), "result": result})


if __name__ == "__main__":
    main()
