"""The no-latent GPT core trained by the plain BC's loop, on push alone (experiments/push-failure/README.md),
to tell the core's model from its training loop.

    .venv/bin/python experiments/push-failure/core_in_bc_loop.py --like RUN --out DIR [--seed S] [overrides...]

RUN is a `unilact finetune 'finetune.tasks=[push-v3]'` run: its dataset cache and its training /
held-out demos are used. The model is `UniLACT(cfg.policy)` with no latents (the cpu preset plus
the overrides); the loop is experiments/plain-bc-reference/plain_bc.py's `fit`: AdamW with PyTorch's betas, one-cycle lr, no
clipping, batch 64, lr 1e-3, 2,000 steps, shift 4. Variants of the model, each a measured piece:
`--no-pool-token` (the conv front end's pooled token zeroed), `--first-kernel 3` (the front end's
first conv 3x3 like the BC's, not 5x5: `policy.conv_first_kernel`), `--init default` (the front end
and visual projection at PyTorch's fan-in init instead of GPT-2's N(0, 0.02): `policy.conv_init=fan_in`;
the earliest runs of this script swapped the 3x3 conv in after construction: the same model, other random
draws; both default to the old front end, 5 and gpt2, whatever the preset says), `--head bc` (the core's front end's keypoints
straight into the BC's 2-layer ReLU MLP of width 512, no tokens, no transformer). Writes
DIR/model.pt, DIR/eval/eval.json (50 push episodes, eval seed 0) and prints the train / held-out
arm L1 (arm_error.py's measure).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch
from torch import nn

from unilact.config import load_config
from unilact.data.cache import FrameCache, default_cache_dir
from unilact.data.windows import PolicyWindows
from unilact.eval.rollout import evaluate
from unilact.models import encoders
from unilact.models.policy import UniLACT
from unilact.policy import Policy
from unilact.train.stage3 import action_loss, arm_stats

# arm_error.py sits beside this script, plain_bc.py with the experiment that defines it.
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plain-bc-reference"))
from arm_error import error  # noqa: E402
from plain_bc import fit  # noqa: E402


class BCHead(nn.Module):
    """The core's conv front end -> keypoints (B, 2K) -> the plain BC's MLP -> arm / gripper outputs."""

    def __init__(self, core: UniLACT, hidden: int = 512):
        super().__init__()
        self.enc, self.cfg, self.latent = core.image, core.cfg, None
        self.chunk, self.action_dim, self.gripper_dim = core.chunk, core.action_dim, core.gripper_dim
        k = self.enc.to_maps.out_channels
        self.mlp = nn.Sequential(
            nn.Linear(2 * k, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, self.chunk * self.action_dim),
        )
        self.register_buffer("arm_mean", core.arm_mean.clone())
        self.register_buffer("arm_std", core.arm_std.clone())

    def forward(self, rgb, texts, *_):
        x = rgb.float() / 255.0
        xy = self.enc.softmax(self.enc.to_maps(self.enc.features(x))).flatten(1)
        out = self.mlp(xy).view(-1, self.chunk, self.action_dim)
        return {"arm": out[..., :-1], "gripper": out[..., -1]}

    def generate(self, rgb, texts, decode=False):
        return self(rgb, texts)

    actions = UniLACT.actions


def zero_pool_token() -> None:
    """Change ConvKeypoints for this process: its pooled token zeroed."""
    forward = encoders.ConvKeypoints.forward

    def new_forward(self, x, with_xy=False):
        t, xy = forward(self, x, with_xy=True)
        t = torch.cat([t[:, :-1], torch.zeros_like(t[:, -1:])], 1)
        return (t, xy) if with_xy else t

    encoders.ConvKeypoints.forward = new_forward


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--like", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--shift", type=int, default=4)
    ap.add_argument("--no-pool-token", action="store_true")
    ap.add_argument("--first-kernel", type=int, default=5)
    ap.add_argument("--init", choices=["gpt2", "default"], default="gpt2")
    ap.add_argument("--head", choices=["core", "bc"], default="core")
    ap.add_argument("overrides", nargs="*", help="config overrides, e.g. policy.mlp_hidden=512")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    if args.no_pool_token:
        zero_pool_token()
    init = {"gpt2": "gpt2", "default": "fan_in"}[args.init]
    cfg = load_config(
        "cpu", [f"policy.conv_first_kernel={args.first_kernel}", f"policy.conv_init={init}", *args.overrides]
    )
    meta = json.loads((Path(args.like) / "config.json").read_text())
    cache = FrameCache(default_cache_dir(meta["dataset"]))
    train_eps, val_eps = meta["train_episodes"], meta["val_episodes"]
    torch.manual_seed(args.seed)
    model = UniLACT(cfg.policy, None, cache.actions.shape[1], meta["chunk"], [])
    mean, std = arm_stats(cache, train_eps, -1)
    model.arm_mean.copy_(torch.from_numpy(mean))
    model.arm_std.copy_(torch.from_numpy(std))
    if args.head == "bc":
        model = BCHead(model)
    data = PolicyWindows(cache, model.chunk, ("demo",), train_eps, shift=args.shift, seed=args.seed)
    model.train()
    fit(
        model,
        data,
        lambda batch: action_loss(model, model(batch["rgb"], batch["instruction"], None, None, True), batch)[0],
        args.steps,
        args.batch_size,
        args.lr,
        args.seed,
    )
    model.eval()

    def act(b: dict) -> torch.Tensor:
        return model.actions(model.generate(b["rgb"], b["instruction"], decode=False))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / "model.pt")
    with torch.no_grad():
        (train_l1, _), (val_l1, _) = (error(act, cache, eps, model.chunk) for eps in (train_eps, val_eps))
    print(f"train arm L1 {train_l1:.4f} held-out {val_l1:.4f}", flush=True)
    tasks = sorted({cache.episodes[i]["task_name"] for i in train_eps})
    collect = json.loads((Path(meta["dataset"]) / "meta" / "unilact.json").read_text())["collect"]
    result = evaluate(
        Policy(model, {"resolution": cache.resolution}),
        tasks,
        out / "eval",
        episodes=50,
        seen_tasks=tasks,
        max_steps=250,
        num_envs=5,
        camera=collect["camera"],
        resolution=collect["resolution"],
        progress=False,
    )
    print({t: r["successes"] for t, r in result["tasks"].items()})


if __name__ == "__main__":
    main()
