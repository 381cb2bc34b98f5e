"""The training loop every stage shares: flat, nanoGPT-style, resumable, DDP when launched by torchrun.

A stage gives `train` a model whose `step_loss(batch)` returns (loss, logs), a Dataset, and hooks
for evaluation and saving. The loop owns: the deterministic data order (a permutation per epoch
from the seed, sharded over ranks), AdamW with warm-up + cosine decay, gradient accumulation,
clipping after backward, non-finite loss detection, bf16 autocast (a warning on a CPU that only emulates
bf16, where it is ~10x slower than fp32), metrics.jsonl +
TensorBoard, and checkpoints that resume the same run (model, optimiser, step, RNG states).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from unilact.atomic import atomic_path, remove_stale_temporaries
from unilact.config import TrainConfig
from unilact.errors import ConfigError, UnilactError

log = logging.getLogger(__name__)


class NonFiniteLoss(UnilactError):
    """A loss became NaN or inf; the run stops with the step and batch named."""


# ---------------------------------------------------------------- distributed


def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world, device) from torchrun's environment; one process when it is absent."""
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) == 1:
        return 0, 1, torch.device("cuda" if torch.cuda.is_available() else "cpu")
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    rank, world = dist.get_rank(), dist.get_world_size()
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", 0))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    return rank, world, torch.device("cpu")


def is_main() -> bool:
    return not dist.is_initialized() or dist.get_rank() == 0


# ---------------------------------------------------------------- schedule and batches


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def group_members(groups: np.ndarray) -> list[np.ndarray]:
    """(n,) group (task) of every sample -> each group's sample indices, groups in sorted order."""
    _, inverse = np.unique(groups, return_inverse=True)
    return [np.flatnonzero(inverse == k) for k in range(inverse.max() + 1)]


def balanced_order(members: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """An epoch's order of the n samples (`group_members`) in which each group (task) fills an
    equal share: each of the G groups gets n // G slots (the first n % G groups one more); a group
    with fewer samples fills them with its samples in shuffled passes (each at most once more than
    another), a larger one with a fresh random subset. The slots are then shuffled together."""
    n, g = sum(len(m) for m in members), len(members)
    out = []
    for k, m in enumerate(members):
        slots = n // g + (k < n % g)
        passes = -(-slots // len(m))
        out.append(np.concatenate([rng.permutation(m) for _ in range(passes)])[:slots])
    return rng.permutation(np.concatenate(out))


def batch_indices(
    n: int, step: int, micro: int, cfg: TrainConfig, rank: int, world: int, members: list[np.ndarray] | None = None
) -> np.ndarray:
    """This rank's sample indices for micro-batch `micro` of optimiser step `step`.

    Epoch e is a permutation of range(n) drawn from (seed, e), or with `members` (each task's
    samples, `group_members`; `finetune.task_balance`) an order of n draws in which every task has an equal share
    (`balanced_order`); the global batch of a step is the next `batch_size` entries (wrapping into
    the next epoch), split evenly over ranks."""
    size = cfg.batch_size // cfg.grad_accum
    idx: list[int] = []
    pos = step * cfg.batch_size + micro * size
    while len(idx) < size:
        epoch, offset = divmod(pos, n)
        rng = np.random.default_rng((cfg.seed, epoch))
        perm = rng.permutation(n) if members is None else balanced_order(members, rng)
        take = min(size - len(idx), n - offset)
        idx.extend(perm[offset : offset + take])
        pos += take
    return np.asarray(idx)[rank::world]


def collate(items: list[dict]) -> dict:
    """Stack tensors, keep strings as lists, recurse into dicts."""
    out = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        if isinstance(vals[0], torch.Tensor):
            out[key] = torch.stack(vals)
        elif isinstance(vals[0], dict):
            out[key] = collate(vals)
        elif isinstance(vals[0], (bool, int, float)):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out


def to_device(batch, device: torch.device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch


DECAYED_LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def decay_groups(model: nn.Module) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """(decay, no_decay) trainable parameters: only the weight matrices of Linear / Conv layers
    decay. Embeddings (code embeddings), learned positions, queries and start tokens, norms and
    biases do not: nanoGPT's "every >= 2-D tensor" rule would decay the (1, N, W) positions and
    queries too, pulling them towards zero for no reason."""
    decayed = {id(m.weight) for m in model.modules() if isinstance(m, DECAYED_LAYERS)}
    params = [p for p in model.parameters() if p.requires_grad]
    return [p for p in params if id(p) in decayed], [p for p in params if id(p) not in decayed]


def configure_optimizer(model: nn.Module, cfg: TrainConfig, device: torch.device) -> torch.optim.Optimizer:
    """AdamW with weight decay on the Linear / Conv weight matrices only (`decay_groups`)."""
    decay, no_decay = decay_groups(model)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95), fused=device.type == "cuda")


# ---------------------------------------------------------------- checkpoints


def save_training_state(path: Path, model: nn.Module, optimizer, step: int, extra: dict) -> None:
    """model (full state, buffers included: VQ usage counts), optimiser, step, RNG states; atomic."""
    state = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(),
        "extra": extra,
    }
    if torch.cuda.is_available():
        state["cuda_rng"] = torch.cuda.get_rng_state_all()
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_training_state(path: Path, model: nn.Module, optimizer) -> int:
    state = torch.load(path, map_location="cpu", weights_only=False)  # our own file, written by save_training_state
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    if "cuda_rng" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda_rng"])
    return int(state["step"])


# ---------------------------------------------------------------- run directories


def prepare_run_dir(out: Path, cfg, sections: tuple[str, ...]) -> None:
    """Create run directory `out` with its resolved config.yaml, or accept it for resuming when
    it holds a run with the same `sections`; anything else is an error that overwrites nothing."""
    import yaml

    resolved = asdict(cfg)
    config = out / "config.yaml"
    if out.exists() and any(out.iterdir()):
        if not config.is_file():
            raise ConfigError(f"{out}: exists and is not a unilact run directory; choose another --out")
        from unilact.config import with_defaults

        old = yaml.safe_load(config.read_text())
        for section in sections:  # a key added since the run was made counts at its default
            if with_defaults(type(getattr(cfg, section)), old.get(section)) != resolved.get(section):
                raise ConfigError(f"{out}: holds a run with different {section} settings; choose another --out")
        return
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(config) as tmp:
        tmp.write_text(yaml.safe_dump(resolved, sort_keys=False))


# ---------------------------------------------------------------- the loop


class MetricsLog:
    """metrics.jsonl (appended, one JSON object per line) + TensorBoard scalars, rank 0 only."""

    def __init__(self, run_dir: Path, resume_step: int):
        self.path = run_dir / "metrics.jsonl"
        self.writer = None
        if not is_main():
            return
        if self.path.exists():  # drop lines past the checkpoint we resume from: they will be redone
            lines = [
                ln for ln in self.path.read_text().splitlines() if ln and json.loads(ln).get("step", 0) <= resume_step
            ]
            self.path.write_text("".join(ln + "\n" for ln in lines))
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=resume_step + 1)
        except ImportError:  # tensorboard is optional
            log.warning("tensorboard is not installed; writing metrics.jsonl only")

    def write(self, step: int, values: dict) -> None:
        if not is_main():
            return
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **values}) + "\n")
        if self.writer:
            for k, v in values.items():
                if isinstance(v, (int, float)):
                    self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.writer:
            self.writer.close()


def cpu_has_bf16_kernels() -> bool:
    """Whether oneDNN has bf16 kernels on this CPU (x86 with AVX-512, or Arm with bf16). Without them
    bf16 autocast emulates every product: a cpu_long training step ran 10x slower than in fp32 on an
    AVX2-only EPYC (benchmarks/bench_cpu_modes.py; docs/policy.md, "bf16 on a CPU without bf16
    kernels"), where one with `avx512_bf16` ran it 1.6-1.8x faster."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN: no CPU bf16 kernels either
        return False


def warn_if_bf16_is_emulated(device: torch.device, precision: str) -> bool:
    """Log a warning (and return True) when bf16 autocast would run on a CPU without bf16 kernels."""
    if precision != "bf16" or device.type != "cpu" or cpu_has_bf16_kernels():
        return False
    log.warning(
        "precision=bf16 on a CPU without bf16 kernels (torch reports %s): autocast emulates bf16 here, "
        "about 10x slower than fp32; pass SECTION.precision=fp32 (lam_train, pretrain or finetune) unless you "
        "want bf16's numerics",
        torch.backends.cpu.get_cpu_capability(),
    )
    return True


def _finite_everywhere(loss: torch.Tensor, world: int) -> bool:
    bad = (~torch.isfinite(loss.detach())).float().reshape(1)
    if world > 1:
        dist.all_reduce(bad)
    return bad.item() == 0


def train(
    model: nn.Module,
    dataset,
    cfg: TrainConfig,
    run_dir: Path,
    step_loss: Callable[[nn.Module, dict, int], tuple[torch.Tensor, dict]],
    evaluate: Callable[[nn.Module, int], dict] | None = None,
    on_save: Callable[[nn.Module, int], None] | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    find_unused: bool = False,
) -> nn.Module:
    """Train `model` for cfg.steps optimiser steps, resuming from run_dir/checkpoints/last.pt.

    `step_loss(model, batch, step)` returns (loss, logs). `stop_after` ends the call early at that
    step (after saving), as an interruption would; the tests use it to check that resuming
    reproduces an uninterrupted run. `find_unused`: some parameters sit out some steps (the
    policy's per-target heads), which DDP must be told."""
    rank, world, device = setup_distributed()
    if cfg.batch_size % (world * cfg.grad_accum):
        raise UnilactError(
            f"train.batch_size={cfg.batch_size} is not divisible by world size {world} x grad_accum {cfg.grad_accum}"
        )
    torch.manual_seed(cfg.seed + rank)  # the model is built already; dropout / sampling differ per rank
    model.to(device)
    optimizer = configure_optimizer(model, cfg, device)
    ckpt = run_dir / "checkpoints" / "last.pt"
    if is_main():  # before this run writes anything: what a kill mid-write left of an earlier one
        remove_stale_temporaries(run_dir)
    step = load_training_state(ckpt, model, optimizer) if ckpt.is_file() else 0
    if step:
        log.info("resuming %s at step %d", run_dir, step)
    if step >= cfg.steps and on_save and is_main():  # finished: its policy files are the checkpoint's (a run
        on_save(model, step)  # checkpointed before them, killed in between, had none or the previous step's)
    ddp = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=find_unused) if world > 1 else model
    train_model = torch.compile(ddp) if cfg.compile else ddp
    metrics = MetricsLog(run_dir, step)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16")
    warn_if_bf16_is_emulated(device, cfg.precision)
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc=run_dir.name,
        unit="step",
        disable=not (progress and is_main()),
        dynamic_ncols=True,
    )
    t0, seen = time.perf_counter(), 0
    members = group_members(dataset.sample_tasks()) if cfg.task_balance else None  # each task's samples
    while step < cfg.steps:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        model.train()
        logs_acc: dict[str, float] = {}
        if hasattr(dataset, "set_epoch"):  # augmentation draws depend on the step: resumable, never repeated
            dataset.set_epoch(step)
        for micro in range(cfg.grad_accum):
            idx = batch_indices(len(dataset), step, micro, cfg, rank, world, members)
            batch = to_device(collate([dataset[int(i)] for i in idx]), device)
            with autocast:
                loss, logs = step_loss(train_model, batch, step)
            if not _finite_everywhere(loss, world):  # every rank stops, not only the one that saw it
                raise NonFiniteLoss(
                    f"{run_dir}: loss is {loss.item()} at step {step}, micro-batch {micro} (samples {idx[:8].tolist()}...)"
                )
            (loss / cfg.grad_accum).backward()
            for k, v in logs.items():
                logs_acc[k] = logs_acc.get(k, 0.0) + float(v) / cfg.grad_accum
            seen += len(idx) * world
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)  # after backward
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            rate = seen / (time.perf_counter() - t0)
            metrics.write(
                step,
                {
                    **{f"train/{k}": v for k, v in logs_acc.items()},
                    "train/lr": lr_at(step - 1, cfg),
                    "train/grad_norm": float(grad_norm),
                    "train/samples_per_s": rate,
                },
            )
            bar.set_postfix(loss=f"{logs_acc.get('loss', float('nan')):.4f}", sps=f"{rate:.0f}")
        if evaluate and (step % cfg.eval_every == 0 or step == cfg.steps):
            model.eval()
            values = evaluate(model, step)
            metrics.write(step, {f"eval/{k}": v for k, v in values.items()})
        if step % cfg.ckpt_every == 0 or step == cfg.steps or step == stop_after:
            if is_main():
                # the policy files first: a kill between the two leaves the checkpoint behind them, so
                # the resumed run redoes the steps and writes them again; the other order would leave
                # a run at its last step with the previous step's (or no) policy files
                if on_save:
                    on_save(model, step)
                save_training_state(ckpt, model, optimizer, step, {"train": asdict(cfg)})
            if world > 1:
                dist.barrier()
        if step == stop_after:
            break
    bar.close()
    metrics.close()
    return model
