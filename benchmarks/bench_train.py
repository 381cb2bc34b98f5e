"""Training throughput of the three stages (cpu preset) and model FLOP utilisation (MFU).

One step = forward + backward + gradient clipping + AdamW step, as `unilact.train.loop.train` does
it, on a synthetic batch of the right shapes held in memory (no data loading), at the preset's
sizes: stage 1 is UniLARN on (o_t, o_{t+H}) RGB + depth pairs; stages 2-3 are the UniLACT GPT
(text features memoised, as in training, where instructions repeat) with the latent loss
(stage 2, targets u, r, d in turn) or latent + action loss (stage 3, latents blocked with p = 0.5).

MFU = (model FLOPs of one step x steps/s) / peak. Model FLOPs are counted with
torch.utils.flop_counter.FlopCounterMode over one forward + backward (matmuls, convolutions and
attention; elementwise ops, the optimiser and the frozen text encoder are not model FLOPs); the
peak is this machine's dense fp32 matmul rate, measured in the same run with the same threads
(best of several large square `torch.mm`s, before and after the stages). A torch.profiler table
of the slowest GPT stage's top ops shows where the time goes.

    .venv/bin/python benchmarks/bench_train.py [--threads 2] [--batch-size 64] [--steps 10]
    .venv/bin/python benchmarks/bench_train.py --feature-cache [paper] --batch-size 4 --steps 3

`--feature-cache` times stages 1-2 of a frozen-encoder preset (the paper's MAE ViT-L/16, random
weights) twice in the same run: running the frozen encoder on every batch, and reading its
precomputed float16 features as `data.feature_cache` does (the feature tensors are built once
from the same batch).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from torch.profiler import ProfilerActivity, record_function
from torch.profiler import profile as torch_profile
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from unilact.config import DEFAULT_SEEN_TASKS, TrainConfig, load_config
from unilact.models.policy import UniLACT, policy_for_preset
from unilact.models.unilarn import UniLARN
from unilact.sim.instructions import training_instructions
from unilact.train.loop import configure_optimizer
from unilact.train.stage1 import lam_step_loss, pair_inputs
from unilact.train.stage2 import latent_loss
from unilact.train.stage3 import action_loss

LABELS = "bench"  # label-set name of the synthetic latent targets
TARGETS = ("u", "r", "d")


@dataclass
class Stage:
    """A model, one synthetic batch, and `loss(model, batch, step)` of one training step."""

    name: str
    model: nn.Module
    batch: dict
    loss: Callable[[nn.Module, dict, int], torch.Tensor]


# ---------------------------------------------------------------- the stages


def stage1(preset: str, b: int, overrides: tuple[str, ...] = ()) -> Stage:
    cfg = load_config(preset, list(overrides))
    torch.manual_seed(0)
    model = UniLARN(cfg.lam, unloaded_ok=True)  # a frozen MAE gets random weights when lam.mae_dir is unset
    s = cfg.data.resolution
    batch = {"rgb": torch.randint(0, 256, (b, 2, 3, s, s), dtype=torch.uint8), "depth": torch.rand(b, 2, 1, s, s)}
    return Stage("stage1 UniLARN", model, batch, lambda m, x, step: lam_step_loss(m, x, step)[0])


def policy(preset: str, overrides: tuple[str, ...] = ()) -> UniLACT:
    """The GPT policy of `preset` (random weights, the preset's frozen text encoder), train mode."""
    torch.manual_seed(0)
    return policy_for_preset(load_config(preset, list(overrides))).train()


def memoise_random_text(text, sentences, n_tokens: int = 12) -> None:
    """Random (n_tokens, D) features per sentence for a text encoder without a tokenizer (the
    paper preset's unloaded T5-base): as in training, where instructions repeat and their features
    are memoised, the text model itself never runs. Call after the last `.to(device)`."""
    if text.tokenizer is None:
        n = min(n_tokens, text.max_tokens)
        for s in sentences:
            text._memo.setdefault(s, torch.randn(n, text.out_dim, device=text.device))


def policy_batch(model: UniLACT, b: int) -> dict:
    """o_t, Meta-World instructions (memoised text features), latent targets, 4-dim action chunks."""
    s, n, k = model.cfg.image_size, model.latent.queries, model.chunk
    sentences = [t for task in DEFAULT_SEEN_TASKS for t in training_instructions(task)]
    instructions = [sentences[i % len(sentences)] for i in range(b)]
    memoise_random_text(model.text, instructions)
    return {
        "rgb": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8),
        "instruction": instructions,
        "targets": {f"{LABELS}/z_{c}": torch.randint(0, size, (b, n)) for c, size in model.latent.sizes.items()},
        "actions": torch.rand(b, k, 4) * 2 - 1,
        "action_mask": torch.ones(b, k, dtype=torch.bool),
    }


def stage2(preset: str, b: int, overrides: tuple[str, ...] = ()) -> Stage:
    model = policy(preset, overrides)

    def loss(m, x, step):
        return latent_loss(m, x, LABELS, TARGETS[step % len(TARGETS)])[0]

    return Stage("stage2 GPT latent", model, policy_batch(model, b), loss)


def stage3(preset: str, b: int, overrides: tuple[str, ...] = ()) -> Stage:
    model = policy(preset, overrides)

    def loss(m, x, step):
        block = torch.rand(len(x["rgb"]), device=x["rgb"].device) < 0.5
        lat, _, out = latent_loss(m, x, LABELS, "u", with_actions=True, block_latents=block)
        return lat + action_loss(m, out, x)[0]

    return Stage("stage3 GPT actions", model, policy_batch(model, b), loss)


def with_features(stage: Stage) -> Stage:
    """The same stage reading precomputed frozen-encoder features (float16, as the feature cache
    stores them) instead of running the encoder: what `data.feature_cache` does in training."""
    m, batch = stage.model, dict(stage.batch)
    with torch.no_grad():
        if isinstance(m, UniLARN):
            o_t, o_h = pair_inputs(batch, m.modalities)
            for mod in m.modalities:
                f = m.idm[mod].encoder(torch.cat([o_t[mod], o_h[mod]]))  # (2B, L, F)
                batch[f"feat_{mod}"] = torch.stack(f.chunk(2), dim=1).half()  # (B, 2, L, F)
        else:
            batch["feat_rgb"] = m.image(batch["rgb"].float() / 255.0).half()  # (B, L, F)
    return Stage(stage.name + " +cache", m, batch, stage.loss)


def feature_cache_rows(preset: str, b: int, steps: int) -> list[tuple[dict, dict]]:
    """(encoder every step, cached features) for stages 1 and 2 of a frozen-encoder preset."""
    cfg = load_config(preset)
    if cfg.lam.encoder != "mae" or cfg.policy.encoder != "mae":
        raise SystemExit(f"--feature-cache: preset {preset!r} has no frozen image encoder (encoder: mae)")
    rows = []
    # Stage 2 with the packaged MiniLM text encoder: an unloaded T5 has no tokenizer, and text
    # features are memoised in training anyway, so the text encoder does not enter the comparison.
    for plain in (stage1(preset, b), stage2(preset, b, ("policy.text_encoder=minilm",))):
        rows.append((bench(plain, steps, 1, 1), bench(with_features(plain), steps, 1, 1)))
    return rows


# ---------------------------------------------------------------- measuring


# CPU scaled_dot_product_attention dispatches to these, which FlopCounterMode does not know.
CPU_ATTENTION_FLOPS = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: lambda q, k, v, *a, out_shape=None, **kw: (
        sdpa_flop_count(q, k, v)
    ),
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: lambda g, q, k, v, *a, out_shape=None, **kw: (
        sdpa_backward_flop_count(g, q, k, v)
    ),
}


CPU = torch.device("cpu")


def autocast(device: torch.device, precision: str):
    """bf16 autocast as the training loop uses it (`*.precision=bf16`), or nothing for fp32."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def sync(device: torch.device) -> None:
    """Wait for queued kernels, so that a wall-clock interval covers the work (CUDA is asynchronous)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_step(stage: Stage, opt: torch.optim.Optimizer, step: int, precision: str = "fp32") -> torch.Tensor:
    """One optimiser step as the training loop takes it (-> the detached loss); the phases are
    labelled for the profiler."""
    device = next(stage.model.parameters()).device
    with record_function("phase: forward"), autocast(device, precision):
        loss = stage.loss(stage.model, stage.batch, step)
    with record_function("phase: backward"):
        loss.backward()
    with record_function("phase: clip + AdamW"):
        torch.nn.utils.clip_grad_norm_(stage.model.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
    return loss.detach()


def model_flops(stage: Stage, steps: int, precision: str = "fp32") -> float:
    """Mean FLOPs of forward + backward over `steps` steps (stage 2 cycles its targets)."""
    device = next(stage.model.parameters()).device
    counter = FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION_FLOPS)
    with counter:
        for step in range(steps):
            with autocast(device, precision):
                loss = stage.loss(stage.model, stage.batch, step)
            loss.backward()
    stage.model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / steps


def matmul_peak(
    n: int = 2048, reps: int = 5, dtype: torch.dtype = torch.float32, device: torch.device = CPU, per_rep: int = 1
) -> float:
    """Best dense matmul rate (FLOP/s) over `reps` timings of `per_rep` n x n x n products."""
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    torch.mm(a, b)  # warm-up
    sync(device)
    best = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(per_rep):
            torch.mm(a, b)
        sync(device)
        best = max(best, per_rep * 2 * n**3 / (time.perf_counter() - t0))
    return best


def bench(
    stage: Stage,
    steps: int,
    warmup: int = 3,
    flop_steps: int = 3,
    precision: str = "fp32",
    deadline: float | None = None,
) -> dict:
    """Median step time, samples/s and model FLOPs of `stage` on the device its model is on.
    `deadline` (a time.perf_counter() value) ends the timed steps early, after at least one."""
    device = next(stage.model.parameters()).device
    opt = configure_optimizer(stage.model, TrainConfig(), device)  # fused AdamW on CUDA, as in training
    for step in range(warmup):  # k-means codebook init, text memo, allocator
        train_step(stage, opt, step, precision)
    sync(device)
    flops = model_flops(stage, flop_steps, precision)
    times = []
    for step in range(steps):
        t0 = time.perf_counter()
        loss = train_step(stage, opt, warmup + step, precision)
        sync(device)
        times.append(time.perf_counter() - t0)
        if deadline is not None and time.perf_counter() > deadline:
            break
    dt = statistics.median(times)  # the machine is shared: the median resists other jobs' bursts
    trainable = sum(p.numel() for p in stage.model.parameters() if p.requires_grad)
    return {
        "name": stage.name,
        "params_M": trainable / 1e6,
        "step_ms": dt * 1e3,
        "steps_timed": len(times),
        "samples_s": len(stage.batch["rgb"]) / dt,
        "gflop": flops / 1e9,
        "flops_s": flops / dt,
        "fused_adamw": bool(opt.defaults.get("fused")),
        "last_loss": float(loss),
    }


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_scaled_dot_product_flash_attention")


def profile(stage: Stage, flops: float, steps: int = 3, top: int = 12) -> str:
    """torch.profiler over `steps` training steps: time per phase, the matmul share (and the rate
    the matmuls themselves reach, from `flops` per step), and the top ops by self CPU time."""
    opt = configure_optimizer(stage.model, TrainConfig(), torch.device("cpu"))
    for step in range(2):
        train_step(stage, opt, step)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for step in range(steps):
            train_step(stage, opt, step)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)  # us
    phases = {e.key: e.cpu_time_total for e in events if e.key.startswith("phase: ")}
    matmul = sum(e.self_cpu_time_total for e in events if e.key.startswith(MATMUL_OPS))
    lines = [
        "  ".join(f"{k.removeprefix('phase: ')} {v / steps / 1e3:.0f} ms" for k, v in phases.items()) + " per step",
        f"matmul + attention kernels: {matmul / total:.0%} of CPU time, running at "
        f"{flops * steps / (matmul / 1e6) / 1e9:.1f} GFLOP/s; the rest is elementwise / memory-bound work",
    ]
    table = events.table(sort_by="self_cpu_time_total", row_limit=top, max_name_column_width=44)
    return "\n".join(lines) + "\n" + table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument(
        "--threads",
        type=int,
        default=torch.get_num_threads(),
        help="intra-op threads (default: all); on a machine other jobs share, 1 avoids waiting on descheduled threads",
    )
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=10, help="timed steps per stage (after 3 warm-up steps)")
    p.add_argument("--no-profile", action="store_true", help="skip the torch.profiler table")
    p.add_argument(
        "--feature-cache",
        metavar="PRESET",
        nargs="?",
        const="paper",
        help="instead: stages 1-2 of a frozen-encoder preset (default paper) with the frozen encoder "
        "run every step vs reading cached features (ratio)",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.feature_cache:
        print_feature_cache(args.feature_cache, args.batch_size, args.steps)
        return
    peak = matmul_peak()
    rows = [bench(make(args.preset, args.batch_size), args.steps) for make in (stage1, stage2, stage3)]
    peak = max(peak, matmul_peak())  # again after the stages: the machine is shared, keep the best
    print(
        f"training steps, preset {args.preset}, batch {args.batch_size}, {torch.get_num_threads()} threads, "
        f"median of {args.steps} steps; dense fp32 matmul peak {peak / 1e9:.1f} GFLOP/s (2048^3 torch.mm, best)"
    )
    print(
        f"{'stage':20s} {'trainable':>10s} {'step ms':>8s} {'samples/s':>10s} {'GFLOP/step':>11s} "
        f"{'GFLOP/s':>8s} {'MFU':>6s}"
    )
    for r in rows:
        print(
            f"{r['name']:20s} {r['params_M']:9.2f}M {r['step_ms']:8.1f} {r['samples_s']:10.1f} {r['gflop']:11.2f} "
            f"{r['flops_s'] / 1e9:8.1f} {r['flops_s'] / peak:6.1%}"
        )
    print("target: MFU >= 40% for the GPT stages at batch 64 (or the profile below explaining the gap)")
    if not args.no_profile:
        worst = min(rows[1:], key=lambda r: r["flops_s"])
        make = stage2 if worst["name"].startswith("stage2") else stage3
        print(f"\nwhere {worst['name']}'s time goes (torch.profiler, 3 steps, top ops by self CPU time)")
        print(profile(make(args.preset, args.batch_size), worst["gflop"] * 1e9))


def print_feature_cache(preset: str, b: int, steps: int) -> None:
    rows = feature_cache_rows(preset, b, steps)
    print(
        f"frozen-encoder feature cache, preset {preset}, batch {b}, {torch.get_num_threads()} threads, "
        f"median of {steps} steps, both variants in this run"
    )
    print(
        f"{'stage':16s} {'encoder ms':>11s} {'cached ms':>10s} {'ratio':>6s} {'GFLOP enc':>10s} "
        f"{'GFLOP cached':>13s} {'FLOP ratio':>10s}"
    )
    for full, cached in rows:
        print(
            f"{full['name']:16s} {full['step_ms']:11.0f} {cached['step_ms']:10.0f} "
            f"{full['step_ms'] / cached['step_ms']:5.2f}x {full['gflop']:10.1f} {cached['gflop']:13.1f} "
            f"{full['gflop'] / cached['gflop']:9.2f}x"
        )
    print(
        "target: >= 3x faster stage-1 steps with the cache. The FLOP ratio is the ceiling: the frozen "
        "encoder's forward is all the cache removes; the trainable parts still run forward + backward"
    )


if __name__ == "__main__":
    main()
