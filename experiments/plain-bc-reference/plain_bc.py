"""The reference the policy core must match (experiments/plain-bc-reference/README.md): a plain pixel
behaviour-cloning policy — conv stem + spatial softmax (Levine et al. 2016, "End-to-End Training of
Deep Visuomotor Policies") + a learned task embedding + MLP to a 5-action chunk, L1 — trained on exactly the demos and frames a `unilact
finetune` run used, and evaluated with the same closed loop.

    .venv/bin/python experiments/plain-bc-reference/plain_bc.py --like runs/finetune-none --out runs/plain-bc [--steps 3000]
    .venv/bin/python experiments/plain-bc-reference/plain_bc.py --dataset data/mt10 --tasks push-v3 --resolution 128 --out runs/bc-push

With `--like` it reuses that run's cache and training demos; with `--dataset` it builds its own
cache at `--resolution` (beside the dataset's default one) and takes the dataset's one split
(`data.holdout` 0.15, `data.split_seed` 0), optionally of a few `--tasks` only.

It reuses the project's cache, windows (random shift), conv front end and evaluator; only the GPT
is replaced by an MLP, so a gap between the two isolates the policy core. The plain L1
loss learnt push alone at 2 of 4 seeds here, `--loss gpt` (the core's loss) at all 4
(experiments/push-failure/README.md): prefer it for comparisons.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from unilact.atomic import write_json_atomic
from unilact.config import DataConfig
from unilact.data.cache import FrameCache, build_cache, default_cache_dir, resize_rgb
from unilact.data.windows import PolicyWindows, split_episodes
from unilact.eval.rollout import evaluate
from unilact.models.encoders import SpatialSoftmax
from unilact.sim.metaworld import resolve_tasks
from unilact.train.loop import collate
from unilact.train.stage2 import read_policy_meta
from unilact.train.stage3 import arm_stats


class PlainBC(nn.Module):
    """(B, 3, S, S) uint8 + task ids -> (B, k, A) actions (L1 on all dims, gripper included)."""

    def __init__(
        self,
        tasks: list[str],
        chunk: int,
        action_dim: int,
        keypoints: int = 32,
        hidden: int = 512,
        channels: tuple[int, ...] = (32, 64, 64, 128),
    ):
        super().__init__()
        self.tasks, self.chunk, self.action_dim = list(tasks), chunk, action_dim
        layers, c_in = [], 3
        for i, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, 3, stride=2 if i in (0, 2) else 1, padding=1), nn.GroupNorm(8, c), nn.ReLU()]
            c_in = c
        self.stem = nn.Sequential(*layers, nn.Conv2d(c_in, keypoints, 1))
        self.softmax = SpatialSoftmax()
        self.task = nn.Embedding(len(tasks), 32)
        self.mlp = nn.Sequential(
            nn.Linear(2 * keypoints + 32, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, chunk * action_dim),
        )

    def forward(self, rgb: torch.Tensor, task_ids: torch.Tensor) -> torch.Tensor:
        xy = self.softmax(self.stem(rgb.float() / 127.5 - 1.0)).flatten(1)  # (B, 2K)
        out = self.mlp(torch.cat([xy, self.task(task_ids)], 1))
        return out.view(-1, self.chunk, self.action_dim)


def action_loss(pred: torch.Tensor, batch: dict, kind: str, arm_mean, arm_std) -> torch.Tensor:
    """pred (B, k, A) -> masked loss; `gpt`: the GPT core's arm normalisation and gripper BCE."""
    mask, y = batch["action_mask"].float(), batch["actions"]
    if kind == "l1":
        return ((pred - y).abs().mean(-1) * mask).sum() / mask.sum()
    arm = ((pred[..., :-1] - (y[..., :-1] - arm_mean) / arm_std).abs().mean(-1) * mask).sum() / mask.sum()
    grip = F.binary_cross_entropy_with_logits(pred[..., -1], (y[..., -1] > 0).float(), reduction="none")
    return arm + 0.1 * (grip * mask).sum() / mask.sum()


def fit(model: nn.Module, data: PolicyWindows, step_loss, steps: int, batch_size: int, lr: float, seed: int) -> None:
    """The BC's loop: AdamW (PyTorch's betas, weight decay 1e-4) with a one-cycle lr, no clipping,
    batches of random windows drawn from `seed`; step_loss(batch) -> the loss."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps, pct_start=0.05)
    rng = np.random.default_rng(seed)
    start = time.time()
    for step in range(steps):
        data.set_epoch(step)
        loss = step_loss(collate([data[int(i)] for i in rng.integers(0, len(data), batch_size)]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0 or step == steps - 1:
            print(f"step {step} loss {loss.item():.4f} ({time.time() - start:.0f} s)", flush=True)


class BCPolicy:
    """`evaluate`'s acting interface over a PlainBC (instructions mapped to their task)."""

    def __init__(self, model: PlainBC, task_of: dict[str, str], resolution: int, gripper_threshold: float):
        self.model, self.task_of, self.resolution = model.eval(), task_of, resolution
        self.gripper_threshold = gripper_threshold

    def reset(self) -> None:
        pass

    @torch.no_grad()
    def act(self, rgb: np.ndarray, instruction):
        texts = [instruction] * len(rgb) if isinstance(instruction, str) else list(instruction)
        ids = torch.tensor([self.model.tasks.index(self.task_of[t]) for t in texts])
        x = torch.from_numpy(np.ascontiguousarray(resize_rgb(rgb, self.resolution).transpose(0, 3, 1, 2)))
        a = self.model(x, ids).numpy()
        if self.model.loss == "gpt":  # outputs are normalised arm deltas and a gripper logit
            a[..., :-1] = a[..., :-1] * self.model.arm_std.numpy() + self.model.arm_mean.numpy()
        threshold = 0.0 if self.model.loss == "gpt" else self.gripper_threshold  # gpt: a logit
        a[..., -1] = np.where(a[..., -1] > threshold, 1.0, -1.0)
        return a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--like", help="a `unilact finetune` run: same dataset, cache and demos")
    src.add_argument("--dataset", help="a `unilact collect` dataset: own cache at --resolution, the one split")
    ap.add_argument("--resolution", type=int, default=64, help="with --dataset: frame size of the cache")
    ap.add_argument("--tasks", default=None, help="comma-separated seen tasks to train and evaluate (default: all)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--shift", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--loss",
        choices=["l1", "gpt"],
        default="l1",
        help="l1: L1 on raw actions, gripper included (the plain BC); gpt: the GPT core's loss "
        "(L1 on arm deltas normalised by the demos' mean / std + 0.1 x BCE on the gripper)",
    )
    ap.add_argument("--keypoints", type=int, default=32)
    ap.add_argument("--channels", default="32,64,64,128", help="conv channels, strides 2, 1, 2, 1")
    ap.add_argument("--hidden", type=int, default=512, help="width of the MLP's two hidden layers")
    ap.add_argument(
        "--gripper-threshold",
        type=float,
        default=0.3,
        help="with --loss l1: a regressed gripper above this closes (+1), else opens (-1). Meta-World's "
        "experts open at 0 or -1 and close at 0.6 or 1, so 0 would sit on the open value",
    )
    ap.add_argument(
        "--evaluate-only",
        action="store_true",
        help="load OUT/model.pt (trained with the same arguments) and only evaluate it",
    )
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    torch.manual_seed(args.seed)
    if args.like:
        meta = read_policy_meta(args.like)
        dataset = meta["dataset"]
        cache = FrameCache(default_cache_dir(dataset))
        train_eps = meta["train_episodes"]
    else:
        dataset = args.dataset
        cache_dir = default_cache_dir(dataset).with_name(f"{default_cache_dir(dataset).name}-bc{args.resolution}")
        data_cfg = DataConfig(resolution=args.resolution)
        cache = build_cache(dataset, cache_dir, data_cfg)
        train_eps, _ = split_episodes(cache, data_cfg.holdout, seed=data_cfg.split_seed, roles=("demo",))
    if args.tasks:
        keep = set(resolve_tasks(args.tasks))
        train_eps = [i for i in train_eps if cache.episodes[i]["task_name"] in keep]
    data = PolicyWindows(cache, 5, ("demo",), train_eps, shift=args.shift, seed=args.seed)
    tasks = sorted({cache.episodes[i]["task_name"] for i in train_eps})
    task_of = {cache.episodes[i]["instruction"]: cache.episodes[i]["task_name"] for i in train_eps}
    print(f"{len(train_eps)} demos of {len(tasks)} task(s), {len(data)} windows at {cache.resolution} px", flush=True)
    channels = tuple(int(c) for c in args.channels.split(","))
    model = PlainBC(tasks, 5, cache.actions.shape[1], keypoints=args.keypoints, hidden=args.hidden, channels=channels)
    arm_mean, arm_std = (torch.from_numpy(a) for a in arm_stats(cache, train_eps, gripper_dim=-1))
    model.arm_mean, model.arm_std, model.loss = arm_mean, arm_std, args.loss
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    if args.evaluate_only:
        model.load_state_dict(torch.load(out / "model.pt"))
    else:

        def step_loss(batch: dict) -> torch.Tensor:
            ids = torch.tensor([tasks.index(task_of[t]) for t in batch["instruction"]])
            return action_loss(model(batch["rgb"], ids), batch, args.loss, arm_mean, arm_std)

        fit(model, data, step_loss, args.steps, args.batch_size, args.lr, args.seed)
    if not args.evaluate_only:
        torch.save(model.state_dict(), out / "model.pt")
    eval_dir = "eval"
    if args.evaluate_only:  # beside the training run's own, named by what changed
        eval_dir = f"eval-{args.episodes}ep" + (f"-g{args.gripper_threshold:g}" if args.loss == "l1" else "")
    collect = json.loads((Path(dataset) / "meta" / "unilact.json").read_text())["collect"]
    policy = BCPolicy(model, task_of, cache.resolution, args.gripper_threshold)
    result = evaluate(
        policy,
        tasks,
        out / eval_dir,
        episodes=args.episodes,
        seen_tasks=tasks,
        max_steps=250,
        num_envs=5,
        camera=collect["camera"],
        resolution=collect["resolution"],
        progress=False,
    )
    if not args.evaluate_only:
        write_json_atomic(
            out / "bc.json",
            {"args": vars(args), "train_s": time.time() - start, "params": sum(p.numel() for p in model.parameters())},
        )
    print({t: r["successes"] for t, r in result["tasks"].items()}, "seen", result["seen"])


if __name__ == "__main__":
    main()
