"""Where does transfer to a video-only task break: in the latents, or in the action route?

A fine-tuned latent policy acts from the latents it generates. On windows no stage trained on —
its own held-out demos (seen tasks) and the held-out video of the tasks that have video only
(unseen; their simulated episodes carry the expert's actions, which no stage reads) — this
measures the arm L1 in the dataset's units and the gripper accuracy of its action chunk when its
action queries read:

- `generated`: the latents it decodes greedily from o_t and the instruction (how it acts);
- `oracle`: the LAM's labels of the window (o_t, o_{t+H}), fed in: the right plan;
- `blocked`: no latents (the queries cannot see the latent segment);
- `mean_action`: always the training-mean arm action (the floor to beat).

Unseen `oracle` error near the seen tasks' says the action route turns the right latents into the
right actions, so a transfer that fails is failed by the latents the GPT generates (compare
`eval/latent_transfer.py`); unseen `oracle` error as high as `blocked` says the action route does
not use the plan for a task it has no demos of.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from unilact.errors import UnilactError
from unilact.eval.latent_transfer import load_diagnostics, per_group, save_diagnostic, task_split

MODES = ("generated", "oracle", "blocked", "mean_action")


def _errors(m, batch: dict, pred: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per action slot (B, k): arm L1 (mean over the arm's dims) and gripper right (bool) or None."""
    err = (pred - batch["actions"]).abs()
    g = m.gripper_dim
    arm = torch.cat([err[..., :g], err[..., g + 1 :]], -1) if g is not None else err
    right = (pred[..., g] > 0) == (batch["actions"][..., g] > 0) if g is not None else None
    return arm.mean(-1), right


@torch.no_grad()
def route_errors(model, windows, label_set: str, max_windows: int = 512, batch_size: int = 64) -> dict:
    """{mode: {"l1_arm", "gripper_acc"}} over up to `max_windows` evenly spaced windows with actions
    (every window of `windows` has its labels), plus "windows" and "slots" counted."""
    from unilact.train.stage2 import eval_batches

    m = model
    target = m.latent.primary
    code_in = f"{label_set}/z_{m.input_code(target)}"
    idx = np.linspace(0, len(windows) - 1, min(max_windows, len(windows))).astype(int)
    sums = {k: [0.0, 0.0] for k in MODES}  # [arm L1 sum, gripper right sum] over action slots
    slots = 0
    for batch in eval_batches(m, windows, idx, batch_size):
        mask = batch["action_mask"]  # (B, k)
        if not mask.any():
            continue
        rgb, texts = batch["rgb"], batch["instruction"]
        mean = {
            "arm": m.arm_mean.new_zeros(*mask.shape, m.arm_mean.numel()),  # normalised 0 = the mean arm action
            "gripper": m.arm_mean.new_zeros(mask.shape),
        }  # (its gripper accuracy is not reported)
        outs = {
            "generated": m.generate(rgb, texts, decode=True),
            # the LAM's labels on the skip route too, whichever codes it was trained to read there
            "oracle": m(rgb, texts, target, batch["targets"][code_in].clamp(min=0), True, plan_source="labels"),
            "blocked": m.generate(rgb, texts, decode=False),
            "mean_action": mean,
        }
        for mode, out in outs.items():
            arm, right = _errors(m, batch, m.actions(out))
            sums[mode][0] += arm[mask].sum().item()
            if right is not None:
                sums[mode][1] += right[mask].sum().item()
        slots += int(mask.sum())
    result = {"windows": len(idx), "slots": slots}
    for mode, (l1, right) in sums.items():
        result[mode] = {"l1_arm": l1 / max(slots, 1)}
        if m.gripper_dim is not None and mode != "mean_action":
            result[mode]["gripper_acc"] = right / max(slots, 1)
    return result


def oracle_plan(finetune_run: str | Path, max_windows: int = 512, batch_size: int = 64, progress: bool = False) -> dict:
    """The diagnostic of one fine-tuned latent policy -> {"seen": {...}, "unseen": {...}, ...}: seen
    = its held-out demos, unseen = the held-out episodes of the video-only tasks in the split of its
    fine-tuning dataset (`data.holdout`, `data.split_seed` of its run; the --init run may have
    pretrained on another dataset), None where a group has no held-out episodes."""
    from unilact.config import DataConfig
    from unilact.data.cache import FrameCache, default_cache_dir
    from unilact.data.windows import split_episodes
    from unilact.train.stage1 import ensure_labels
    from unilact.train.stage2 import load_policy

    model, meta = load_policy(finetune_run)
    if meta.get("stage") != "finetune" or model.latent is None or not meta.get("lam"):
        raise UnilactError(f"{finetune_run}: not a fine-tuned latent policy (`unilact finetune` with a LAM)")
    cache_dir, label_set = default_cache_dir(meta["dataset"]), meta.get("label_set")
    cache = FrameCache(cache_dir) if cache_dir.is_dir() else None
    if cache is None or label_set is None or cache.label_set(label_set) is None:  # the labels fine-tuning read
        cache, label_set = ensure_labels(meta["lam"], meta["dataset"], progress=progress)
    names = [f"{label_set}/z_{c}" for c in model.latent.sizes]
    data = DataConfig(**meta["data"])
    _, held_out = split_episodes(cache, data.holdout, seed=data.split_seed)
    groups = {
        "seen": task_split(cache.episodes, list(meta["val_episodes"]))["seen"],
        "unseen": task_split(cache.episodes, held_out)["unseen"],
    }
    groups = {g: [i for i in ids if cache.episodes[i]["has_actions"]] for g, ids in groups.items()}
    out = {"run": str(Path(finetune_run)), "target": model.latent.primary, "label_set": label_set}
    return {
        **out,
        **per_group(
            cache, meta["chunk"], groups, names, lambda w: route_errors(model, w, label_set, max_windows, batch_size)
        ),
    }


# ---------------------------------------------------------------- in the study's results folder


def export_oracle_plan(finetune_run: str | Path, results: Path, name: str) -> Path:
    """The diagnostic of one cell's policy, written to results/oracle-plan/<name>.json."""
    return save_diagnostic(results, "oracle-plan", name, oracle_plan(finetune_run))


def load_oracle_plans(results: Path) -> dict[str, dict]:
    """{cell name: diagnostic} of every results/oracle-plan/<name>.json."""
    return load_diagnostics(results, "oracle-plan")


def oracle_plan_markdown(plans: dict[str, dict]) -> list[str]:
    """The study report's section: per latent cell, held-out arm L1 acting from generated latents,
    from the LAM's labels (the oracle plan), without latents, and of the mean action."""
    lines = [
        "## With the right latents fed in, does the policy act right on a video-only task?",
        "",
        "Arm L1 (dataset units, lower is better) of each fine-tuned latent policy's action chunk on held-out "
        "windows with the expert's actions: its own held-out demos (seen tasks) and the held-out video of the "
        "video-only tasks (unseen; no stage trained on their actions). Generated: the latents it decodes, as "
        "it acts; oracle plan: the LAM's labels of (o_t, o_{t+H}) fed in; blocked: no latents; mean action: "
        "the training-mean arm action. Unseen oracle error near seen means the action route can use a right "
        "plan, so what fails is the generated latents; unseen oracle as high as blocked means it cannot.",
        "",
    ]
    if not plans:
        return [*lines, "No fine-tuned latent policy has been measured yet.", ""]
    lines += [
        "| cell | held-out | windows | generated | oracle plan | blocked | mean action |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, p in plans.items():
        for group in ("seen", "unseen"):
            g = p.get(group)
            cells = " | ".join(f"{g[k]['l1_arm']:.4f}" for k in MODES) if g else "– | – | – | –"
            lines.append(f"| {name} | {group} tasks | {g['windows'] if g else 0} | {cells} |")
    return [*lines, ""]
