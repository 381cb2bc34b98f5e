"""Per-step latency of the policy at batch 1: decoding N latents with a KV cache vs recomputing the
whole sequence at every token (same model, same inputs, interleaved in one run), and acting
without latents.

One "step" is one `generate` call = what `Policy.act` does per control step: encode o_t, run the
prefix, decode N latent tokens greedily, read the k action queries. The instruction's text features
are memoised (as they are at inference, where the instruction is fixed per episode), so the text
encoder is not part of a step. Weights are random (sizes are what matter for latency); the paper
preset's frozen MAE ViT-L and T5-base are built with random weights as well.

    .venv/bin/python benchmarks/bench_inference.py [--presets cpu,paper] [--reps 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_train import CPU, autocast, sync

from unilact.config import load_config
from unilact.models.blocks import count_parameters
from unilact.models.policy import UniLACT, policy_for_preset

PAPER_TRAINABLE_M = 89.8
INSTRUCTION = "open the drawer"


def build(preset: str, overrides: tuple[str, ...] = (), device: torch.device = CPU) -> UniLACT:
    cfg = load_config(preset, list(overrides))
    torch.manual_seed(0)
    with torch.device(device):  # built where it runs (a ViT-L initialises in seconds on a GPU, not minutes)
        model = policy_for_preset(cfg).to(device).eval()
    n_text = min(12, cfg.policy.text_tokens)  # a typical instruction's token count
    model.text._memo[INSTRUCTION] = torch.randn(n_text, model.text.out_dim, device=device)
    return model


def time_call(fn, reps: int, device: torch.device = CPU) -> list[float]:
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


@torch.no_grad()
def bench(
    preset: str, reps: int, overrides: tuple[str, ...] = (), device: torch.device = CPU, precision: str = "fp32"
) -> dict:
    """Median ms per `generate` at batch 1 (KV cache, recompute, no latents) under `precision`."""
    model = build(preset, overrides, device)
    size = model.cfg.image_size
    rgb = torch.randint(0, 256, (1, 3, size, size), dtype=torch.uint8, device=device)

    def call(**kw):
        with autocast(device, precision):
            return model.generate(rgb, [INSTRUCTION], **kw)

    calls = {
        "kv_cache": lambda: call(decode=True, use_cache=True),
        "recompute": lambda: call(decode=True, use_cache=False),
        "skip_latents": lambda: call(decode=False),
    }
    for fn in calls.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(reps):  # interleaved, so drifts of this shared machine hit all three alike
        for k, fn in calls.items():
            times[k] += time_call(fn, 1, device)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "preset": preset,
        "precision": precision,
        # the same greedy codes both ways (in bf16, rounding may flip a near-tie of random weights)
        "codes_equal": bool(torch.equal(calls["kv_cache"]()["codes"], calls["recompute"]()["codes"])),
        "trainable_M": count_parameters(model) / 1e6,
        "frozen_M": (count_parameters(model, trainable_only=False) - count_parameters(model)) / 1e6,
        "tokens": model.cfg.text_tokens + model.n_visual + model.latent.queries + 1 + model.chunk,
        "N": model.latent.queries,
        **{f"{k}_ms": v for k, v in med.items()},
        "speedup": med["recompute"] / med["kv_cache"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--presets", default="cpu,paper")
    p.add_argument("--reps", type=int, default=30)
    p.add_argument("--threads", type=int, default=1, help="batch-1 steps are many small ops: 1 thread is fastest here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"policy step latency at batch 1, {torch.get_num_threads()} threads, median of {args.reps} (ms)")
    print(
        f"{'preset':8s} {'trainable':>10s} {'N':>3s} {'KV cache':>9s} {'recompute':>10s} {'ratio':>6s} {'no latents':>11s}"
    )
    for preset in args.presets.split(","):
        r = bench(preset, args.reps if preset == "cpu" else max(3, args.reps // 10))
        assert r["codes_equal"], "KV-cache decoding gave other codes than recomputing"
        print(
            f"{r['preset']:8s} {r['trainable_M']:9.2f}M {r['N']:3d} {r['kv_cache_ms']:9.1f} {r['recompute_ms']:10.1f} "
            f"{r['speedup']:5.2f}x {r['skip_latents_ms']:11.1f}"
        )
        if preset == "paper":
            print(
                f"         paper preset: {r['trainable_M']:.1f} M trainable (the paper: {PAPER_TRAINABLE_M} M), "
                f"{r['frozen_M']:.1f} M frozen (MAE ViT-L/16 + T5-base encoder)"
            )
    print("targets: KV cache >= 2x faster than recompute at N = 8; cpu preset step <= 30 ms")


if __name__ == "__main__":
    main()
