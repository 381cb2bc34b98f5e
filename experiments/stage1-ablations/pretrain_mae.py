"""Pretrain a small MAE on a dataset's cached RGB and depth frames and save it as a transformers
ViTMAE checkpoint, so `train-lam lam.encoder=mae lam.mae_dir=DIR` can use it frozen.

This is the measurement behind the cpu preset's encoder choice (experiments/stage1-ablations/README.md): a frozen small
MAE pretrained on the collected frames against the from-scratch ViT trained with the IDM.
RGB and depth frames (depth replicated to 3 channels, as the LAM feeds a shared encoder) are
mixed half and half, normalised like `MAEEncoder` does (ImageNet mean / std).

    .venv/bin/python experiments/stage1-ablations/pretrain_mae.py --cache DATA.cache --out runs/mae-small [--steps 2000]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from transformers import ViTMAEConfig, ViTMAEForPreTraining

from unilact.data import depth as depth_codes
from unilact.data.cache import FrameCache
from unilact.models.encoders import _IMAGENET_MEAN, _IMAGENET_STD


def batch(cache: FrameCache, rng: np.random.Generator, size: int) -> torch.Tensor:
    """(size, 3, S, S) normalised: half RGB frames, half depth frames replicated to 3 channels."""
    idx = np.sort(rng.choice(len(cache), size, replace=False))
    rgb = torch.from_numpy(np.asarray(cache.rgb[idx[: size // 2]])).permute(0, 3, 1, 2).float() / 255
    depth = torch.from_numpy(depth_codes.decode(np.asarray(cache.depth[idx[size // 2 :]]), 1.0))[:, None]
    x = torch.cat([rgb, depth.expand(-1, 3, -1, -1)])
    mean, std = torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", required=True, help="a `unilact cache` directory (with depth)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--depth", type=int, default=2)
    args = p.parse_args()
    cache = FrameCache(args.cache)
    size = cache.resolution
    config = ViTMAEConfig(
        image_size=size,
        patch_size=8,
        num_channels=3,
        hidden_size=args.width,
        num_hidden_layers=args.depth,
        num_attention_heads=4,
        intermediate_size=4 * args.width,
        decoder_hidden_size=64,
        decoder_num_hidden_layers=1,
        decoder_num_attention_heads=4,
        decoder_intermediate_size=256,
        mask_ratio=0.75,
        norm_pix_loss=True,
    )
    torch.manual_seed(0)
    model = ViTMAEForPreTraining(config)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.95), weight_decay=0.05)
    rng = np.random.default_rng(0)
    t0, losses = time.perf_counter(), []
    for step in (bar := tqdm(range(args.steps), desc="mae", unit="step")):
        warm = min(1.0, (step + 1) / 100)
        for g in opt.param_groups:
            g["lr"] = args.lr * warm * 0.5 * (1 + math.cos(math.pi * step / args.steps))
        loss = model(pixel_values=batch(cache, rng, args.batch_size)).loss
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        losses.append(loss.item())
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    out = Path(args.out)
    model.vit.save_pretrained(out)  # the encoder only: what MAEEncoder.load reads
    print(
        f"{out}: MAE encoder ({sum(p.numel() for p in model.vit.parameters()) / 1e6:.2f} M) after {args.steps} "
        f"steps in {time.perf_counter() - t0:.0f} s; reconstruction loss {np.mean(losses[:50]):.4f} -> "
        f"{np.mean(losses[-50:]):.4f} (normalised pixels of masked patches)"
    )


if __name__ == "__main__":
    main()
