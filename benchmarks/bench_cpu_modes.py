"""Can the policy train several times cheaper per sample on a CPU? (docs/policy.md)

Times one optimiser step (forward, loss, backward, clipping, AdamW) on a synthetic in-memory batch,
of `--stage` none (default: stage 3 of the no-latent policy, the pipeline's `none` row), pretrain
(stage 2 of a latent variant: the latent loss, one target per step in turn, on random codes) or
finetune (stage 3 of a latent variant: its fine-tuning targets' latent loss with the action
queries blocked from the latents as stage 3 draws it, plus the action loss), in each
execution mode below, against eager PyTorch measured in the same run. Modes are timed round-robin (every round
times each mode once), so a machine that slows down mid-run slows all of them alike; the figure
is the median over rounds, the ratio is eager's median over the mode's.

    eager           the training loop as it runs (AdamW's per-tensor loop on CPU)
    adamw-foreach   AdamW(foreach=True)
    adamw-fused     AdamW(fused=True), PyTorch's fused CPU kernel
    channels-last   model and images in channels-last memory format
    compile-encoder torch.compile of the conv front end only
    compile         torch.compile of the whole policy forward
    bf16            forward and loss under torch.autocast("cpu", bfloat16) (oneDNN's bf16 kernels
                    where the CPU has avx512_bf16 / AMX); weights and AdamW stay float32. On a CPU
                    without bf16 kernels (AVX2 only; the header says) it is emulated: 0.07-0.11x

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_cpu_modes.py [--preset cpu_long] [--rounds 5]
        [--stage none|pretrain|finetune]

A mode other than eager changes the floating-point results (the committed pipeline reproduces bit
for bit only in eager with the per-tensor AdamW); compile times are printed separately.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import torch

from unilact.config import load_config
from unilact.models.policy import policy_for_preset
from unilact.train.loop import configure_optimizer, cpu_has_bf16_kernels
from unilact.train.stage2 import pretrain_step_loss
from unilact.train.stage3 import finetune_step_loss, finetune_targets

MODES = ("eager", "adamw-foreach", "adamw-fused", "channels-last", "compile-encoder", "compile", "bf16")
STAGES = ("none", "pretrain", "finetune")
LABELS = "bench"  # the label-set name of the random codes


def build(preset: str, overrides: list[str], mode: str, batch_size: int, stage: str = "none"):
    """The step function of one mode: the same weights (seed 0) and batch for every mode."""
    cfg = load_config(preset, overrides)
    torch.manual_seed(0)
    model = policy_for_preset(cfg).train()
    opt = configure_optimizer(model, cfg.finetune, torch.device("cpu"))
    if mode.startswith("adamw-"):
        groups = [{"params": g["params"], "weight_decay": g["weight_decay"]} for g in opt.param_groups]
        opt = torch.optim.AdamW(groups, lr=cfg.finetune.lr, betas=(0.9, 0.95), **{mode.split("-")[1]: True})
    gen = torch.Generator().manual_seed(0)
    s, k = model.cfg.image_size, model.chunk
    rgb = torch.randint(0, 256, (batch_size, 3, s, s), dtype=torch.uint8, generator=gen)
    texts = ["push the puck to the goal", "reach the goal", "open the door", "press the button"] * (batch_size // 4 + 1)
    batch = {
        "rgb": rgb,
        "instruction": texts[:batch_size],
        "actions": torch.rand(batch_size, k, 4, generator=gen) * 2 - 1,
        "action_mask": torch.ones(batch_size, k, dtype=torch.bool),
        "latent_valid": torch.ones(batch_size, dtype=torch.bool),
    }
    n = model.latent.queries
    batch["targets"] = {
        f"{LABELS}/z_{c}": torch.randint(0, size, (batch_size, n), generator=gen)
        for c, size in model.latent.sizes.items()
    }
    forward = model
    if mode == "channels-last":
        model.to(memory_format=torch.channels_last)
        batch["rgb"] = rgb.contiguous(memory_format=torch.channels_last)
    elif mode == "compile-encoder":
        model.image = torch.compile(model.image)
    elif mode == "compile":
        forward = torch.compile(model)

    turn = itertools.count()
    ft_targets = finetune_targets(model) if stage == "finetune" else []  # none: actions only

    def loss_of() -> torch.Tensor:  # the step losses stage2.pretrain and stage3.finetune train on
        if stage == "pretrain":
            return pretrain_step_loss(forward, batch, next(turn), LABELS, model.targets, model.cfg.task)[0]
        return finetune_step_loss(forward, batch, next(turn), LABELS, ft_targets, model.cfg)[0]

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
            loss = loss_of()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.finetune.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cpu", help="cpu (the pipeline's sizes) or cpu_long (the BC's front-end sizes)")
    ap.add_argument("--batch-size", type=int, help="default: the preset's finetune.batch_size")
    ap.add_argument("--rounds", type=int, default=5, help="round-robin rounds (each times every mode once)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per mode and round")
    ap.add_argument(
        "--stage",
        default="none",
        choices=STAGES,
        help="none: the no-latent policy's stage 3; pretrain / finetune: a latent variant's stage 2 / 3",
    )
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    args = ap.parse_args()
    modes = args.modes.split(",")
    if "eager" not in modes or any(m not in MODES for m in modes):
        raise SystemExit(f"--modes: need eager (the baseline) and only modes of {MODES}, got {modes}")
    cfg = load_config(args.preset, args.overrides)
    b = args.batch_size or cfg.finetune.batch_size
    what = {"none": "no-latent stage 3", "pretrain": "latent stage 2", "finetune": "latent stage 3"}[args.stage]
    print(
        f"preset {args.preset}, {what}, batch {b}, {torch.get_num_threads()} torch thread(s), "
        f"torch {torch.__version__}, CPU {torch.backends.cpu.get_cpu_capability()}, "
        f"bf16 kernels {'yes' if cpu_has_bf16_kernels() else 'no (bf16 is emulated)'}"
    )
    steps, warm = {}, {}
    for m in modes:
        fn = build(args.preset, args.overrides, m, b, args.stage)
        t = time.perf_counter()
        for _ in range(3):  # warm-up; for compile modes, the compilation
            fn()
        warm[m], steps[m] = time.perf_counter() - t, fn
    times = {m: [] for m in modes}
    for _ in range(args.rounds):
        for m in modes:
            t = time.perf_counter()
            for _ in range(args.steps):
                steps[m]()
            times[m].append((time.perf_counter() - t) / args.steps)
    base = statistics.median(times["eager"])
    print(f"{'mode':16s} {'ms/step':>8s} {'samples/s':>10s} {'eager / mode':>13s} {'3 warm-up steps, s':>19s}")
    for m in modes:
        med = statistics.median(times[m])
        print(f"{m:16s} {1000 * med:8.1f} {b / med:10.0f} {base / med:13.2f} {warm[m]:19.1f}")


if __name__ == "__main__":
    main()
