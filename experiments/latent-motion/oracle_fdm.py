"""Where does the stage-1 link break? The cpu preset's RGB decoder (FDM) under four conditionings.

The FDM of `lam.mode=rgb` is trained on (o_t, o_{t+H}) as in stage 1, with its N latent tokens
taken from (`--condition`):
- `actions`: a linear map of the H executed actions a_t..a_{t+H-1} (the expert's, kept in the
  simulated video): can the decoder and the loss carry motion at all?
- `idm`: the IDM's continuous outputs z~, no quantiser: can the IDM find the motion?
- `vq`: the IDM and the stage-1 quantiser (vector-quantize-pytorch, the cpu preset's settings);
- `fsq`: the IDM and finite scalar quantisation (vector-quantize-pytorch's FSQ, levels 8 x 4 x 4
  = 128 codes a token, the codebook size of the cpu preset).
`--batch-norm`: z~ standardised per dimension over the batch (BatchNorm without affine) before the
quantiser, so that the samples' differences, not the tokens' shared offset, set z~'s scale.
`--stacked`: the IDM's encoder reads the pair channel-stacked, [o_t, o_{t+H}, o_{t+H} - o_t] (9
channels), so that every patch token sees both frames (early fusion), instead of each frame alone.
A decoder that reconstructs the changed pixels much better with its own conditioning than with
another pair's (control ratio well above 1) reads it.

    .venv/bin/python experiments/latent-motion/oracle_fdm.py --dataset D --out DIR --condition actions

Writes DIR/oracle_fdm.json after every evaluation (`--eval-every` steps): the held-out
changed-pixel MSE with the pair's own conditioning, with another pair's (the batch rolled by one)
and of copying o_t, and their ratio. AdamW at the preset's learning rate, no schedule.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from unilact.config import load_config
from unilact.data.cache import build_cache
from unilact.data.windows import PairWindows, split_episodes
from unilact.models.encoders import build_encoder
from unilact.models.unilarn import FDM, IDM, _vq, changed_mask, pair_inputs, recon_loss, resize
from unilact.train.loop import collate


class Conditioned(nn.Module):
    """FDM(o_t, tokens) with tokens from the actions, the IDM, the IDM + VQ or the IDM + FSQ."""

    def __init__(
        self, cfg, horizon: int, condition: str, stacked: bool = False, batch_norm: bool = False, action_dim: int = 4
    ):
        super().__init__()
        self.norm = nn.BatchNorm1d(cfg.code_dim, affine=False) if batch_norm else None
        self.condition, self.n, self.d, self.stacked = condition, cfg.queries, cfg.code_dim, stacked
        self.fdm = FDM(cfg, "rgb")
        nn.init.zeros_(self.fdm.head.weight)  # the copy-o_t start of a stage-1 decoder
        nn.init.zeros_(self.fdm.head.bias)
        if condition == "actions":
            self.embed = nn.Linear(horizon * action_dim, self.n * self.d)
            return
        self.idm = IDM(cfg, build_encoder(cfg, 9 if stacked else 3))
        if condition == "vq":
            self.quantiser = _vq(cfg, cfg.codebook_size, False)
        elif condition == "fsq":
            from vector_quantize_pytorch import FSQ

            self.quantiser = FSQ(levels=[8, 4, 4], dim=cfg.code_dim)

    def tokens(self, o_t, o_h, actions) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (B, N, D) conditioning, auxiliary loss."""
        zero = torch.zeros(())
        if self.condition == "actions":
            return self.embed(actions.flatten(1)).view(-1, self.n, self.d), zero
        if self.stacked:  # one encoding of the stacked pair, given to the IDM as both frames' rows
            f = self.idm.encoder(torch.cat([o_t, o_h, o_h - o_t], dim=1))
            z = self.idm(o_t, o_h, torch.cat([f, f]))
        else:
            z = self.idm(o_t, o_h)
        if self.norm is not None:
            z = self.norm(z.flatten(0, 1)).view_as(z)
        if self.condition == "vq":
            q, _, loss = self.quantiser(z)
            return q, loss.sum()
        if self.condition == "fsq":
            return self.quantiser(z)[0], zero
        return z, zero

    def forward(self, o_t, o_h, actions, roll: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        cond, aux = self.tokens(o_t, o_h, actions)
        return self.fdm(o_t, cond.roll(1, 0) if roll else cond), aux


@torch.no_grad()
def evaluate(model, windows, idx, size: int) -> dict:
    sums = {"own": 0.0, "other": 0.0, "copy": 0.0, "pixels": 0.0}
    for start in range(0, len(idx), 64):
        batch = collate([windows[int(i)] for i in idx[start : start + 64]])
        o_t, o_h = pair_inputs(batch, ("rgb",))
        target, copy = resize(o_h["rgb"], size), resize(o_t["rgb"], size)
        mask = changed_mask(copy, target)
        args = (o_t["rgb"], o_h["rgb"], batch["actions"].float())
        for key, pred in (("own", model(*args)[0]), ("other", model(*args, roll=True)[0]), ("copy", copy)):
            sums[key] += float((((pred - target) ** 2).mean(dim=1, keepdim=True) * mask).sum())
        sums["pixels"] += float(mask.sum())
    out = {k: sums[k] / sums["pixels"] for k in ("own", "other", "copy")}
    out["control_ratio"] = out["other"] / out["own"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--changed-weight", type=float, default=0.0)
    ap.add_argument("--condition", choices=("actions", "idm", "vq", "fsq"), default="actions")
    ap.add_argument("--stacked", action="store_true", help="the IDM reads the channel-stacked pair")
    ap.add_argument("--batch-norm", action="store_true", help="z~ standardised over the batch before quantising")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. lam.vq_diversity=0")
    args = ap.parse_args()
    cfg = load_config("cpu", ["lam.mode=rgb", *args.overrides])
    torch.manual_seed(0)
    cache = build_cache(args.dataset, None, cfg.data, progress=False)
    h = cfg.data.offset_frames(cache.fps)
    train_eps, val_eps = split_episodes(cache, cfg.data.holdout, seed=cfg.data.split_seed)
    train = PairWindows(cache, h, episodes=train_eps, shift=cfg.data.augment_shift, seed=0)
    val = PairWindows(cache, h, episodes=val_eps)
    idx = np.linspace(0, len(val) - 1, 512).astype(int)
    model = Conditioned(cfg.lam, h, args.condition, args.stacked, args.batch_norm)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lam_train.lr)
    rng, size, log = np.random.default_rng(0), cfg.lam.image_size, []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "dataset": Path(args.dataset).name,
        "horizon": h,
        "condition": args.condition,
        "stacked": args.stacked,
        "batch_norm": args.batch_norm,
        "overrides": args.overrides,
        "changed_weight": args.changed_weight,
        "steps": args.steps,
        "evals": log,
    }
    for step in range(1, args.steps + 1):
        batch = collate([train[int(i)] for i in rng.integers(len(train), size=cfg.lam_train.batch_size)])
        o_t, o_h = pair_inputs(batch, ("rgb",))
        pred, aux = model(o_t["rgb"], o_h["rgb"], batch["actions"].float())
        loss = recon_loss(pred, resize(o_h["rgb"], size), resize(o_t["rgb"], size), args.changed_weight) + aux
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % args.eval_every == 0:
            log.append({"step": step, **evaluate(model.eval(), val, idx, size)})
            model.train()
            print(json.dumps(log[-1]), flush=True)
            (out / "oracle_fdm.json").write_text(
                json.dumps(record, indent=1)
            )  # every eval: a stopped run keeps its record


if __name__ == "__main__":
    main()
