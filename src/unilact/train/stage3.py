"""Stage 3: action fine-tuning of the UniLACT GPT (`unilact finetune`).

Loss = latent_weight * L_latent (the fine-tuning targets, paper: u) + arm_weight * L1(arm deltas,
normalised) + gripper_weight * BCE(gripper). With probability `policy.latent_mask_prob` a sample's
action queries cannot see the latent segment, so the policy also acts without decoding latents.
Only episodes marked `demo` are used, at most `finetune.demos_per_task` of each task's training
demos (a nested, fixed subset: `data.windows.cap_demos`). Three starting points:

- `--init RUN2`: a stage-2 run (its LAM labels, heads and weights);
- `--lam RUN`: from scratch, with the latent loss on that LAM's labels;
- neither: from scratch without a latent segment (actions only).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from unilact.config import Config, PolicyConfig, require_same
from unilact.data.cache import build_cache, content_fingerprint
from unilact.data.camera import training_camera
from unilact.data.windows import demos_per_task
from unilact.errors import ConfigError, UnilactError
from unilact.models.policy import ACTION_HEAD, TARGET_CODE, LatentSpec, UniLACT
from unilact.train.loop import collate, is_main, prepare_run_dir, to_device, train
from unilact.train.stage2 import (
    core,
    eval_batches,
    labelled_cache,
    latent_loss,
    load_weights,
    policy_data,
    read_policy_meta,
    save_policy,
)

log = logging.getLogger(__name__)
MIN_STD = 1e-3  # arm dims that never move are scaled by this, not by ~0


def arm_stats(cache, episodes: list[int], gripper_dim: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Mean / std of the arm action dims over the given episodes' frames."""
    acts = np.concatenate(
        [cache.actions[e["start"] : e["start"] + e["length"]] for e in (cache.episodes[i] for i in episodes)]
    )
    if gripper_dim is not None:
        acts = np.delete(acts, gripper_dim % acts.shape[1], axis=1)
    return acts.mean(0), np.maximum(acts.std(0), MIN_STD)


def split_actions(model: UniLACT, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(B, k, A) dataset actions -> normalised arm (B, k, n_arm), gripper labels in {0, 1} or None."""
    g = model.gripper_dim
    if g is None:
        return (actions - model.arm_mean) / model.arm_std, None
    arm = torch.cat([actions[..., :g], actions[..., g + 1 :]], dim=-1)
    return (arm - model.arm_mean) / model.arm_std, (actions[..., g] > 0).float()


def action_loss(model, out: dict, batch: dict) -> tuple[torch.Tensor, dict]:
    """Masked L1 on the normalised arm deltas and BCE on the gripper.

    Both are averaged over every action slot of the batch (B x k), padded ones counting as zero, not
    over the valid ones: a fixed denominator keeps the DDP average of per-rank losses (and the sum
    over accumulated micro-batches) equal to the loss of one process over the global batch."""
    m, cfg = core(model), core(model).cfg
    arm_y, grip_y = split_actions(m, batch["actions"])
    mask = batch["action_mask"].float()  # (B, k)
    l1 = ((out["arm"] - arm_y).abs().mean(-1) * mask).mean()
    loss, logs = cfg.arm_weight * l1, {"l1_arm": l1.item()}
    if grip_y is not None:
        bce = (F.binary_cross_entropy_with_logits(out["gripper"], grip_y, reduction="none") * mask).mean()
        loss = loss + cfg.gripper_weight * bce
        logs["bce_gripper"] = bce.item()
    return loss, logs


@torch.no_grad()
def action_metrics(model, dataset, idx: np.ndarray, label_set: str | None, batch_size: int = 64) -> dict:
    """Held-out demos: L1 of the arm actions in dataset units and gripper accuracy, acting with
    decoded latents and without; plus teacher-forced latent accuracy of the fine-tuning targets."""
    m = core(model)
    targets = finetune_targets(m) if label_set is not None else []
    sums: dict[str, float] = {}
    count = 0.0
    labelled = 0
    for batch in eval_batches(m, dataset, idx, batch_size):
        n_lab = int(batch["latent_valid"].sum())
        labelled += n_lab
        for t in targets:  # over every labelled sample, with or without actions
            _, logs, _ = latent_loss(m, batch, label_set, t)
            sums[f"acc_{t}"] = sums.get(f"acc_{t}", 0.0) + logs[f"acc_{t}"] * n_lab
        mask = batch["action_mask"]
        n = mask.sum().item()
        if n == 0:
            continue
        for mode, decode in (("decode", True), ("skip", False)):
            if mode == "decode" and m.latent is None:
                continue
            pred = m.actions(m.generate(batch["rgb"], batch["instruction"], decode=decode))
            err = (pred - batch["actions"]).abs()
            g = m.gripper_dim
            arm_err = torch.cat([err[..., :g], err[..., g + 1 :]], -1) if g is not None else err
            sums[f"l1_arm_{mode}"] = sums.get(f"l1_arm_{mode}", 0.0) + arm_err.mean(-1)[mask].sum().item()
            if g is not None:
                right = (pred[..., g] > 0) == (batch["actions"][..., g] > 0)
                sums[f"gripper_acc_{mode}"] = sums.get(f"gripper_acc_{mode}", 0.0) + right[mask].sum().item()
        count += n
    return {k: v / (max(labelled, 1) if k.startswith("acc_") else max(count, 1.0)) for k, v in sums.items()}


def check_held_out_unseen(val_eps: list[int], lam_run, init, dataset: str | Path | None = None) -> None:
    """Stage 3's held-out demos must be held out of the LAM's and the --init run's training too
    (one split per dataset, `data.holdout`); runs made before that split existed may not be. A run
    trained on another dataset (`dataset` given; by content, `stage2.same_dataset`) saw none of
    these episodes, whatever their numbers."""
    from unilact.train.stage2 import same_dataset

    for what, run in (("LAM", lam_run), ("--init", init)):
        meta = Path(run) / "config.json" if run else None
        if meta is None or not meta.is_file():
            continue
        info = json.loads(meta.read_text())
        if dataset is not None and not same_dataset(info, dataset):
            continue
        seen = sorted(set(val_eps) & set(info.get("train_episodes", [])))
        if seen:
            raise UnilactError(
                f"{meta}: the {what} run trained on episodes {seen[:8]} that stage 3 holds out; "
                "it predates the one split per dataset (data.holdout, data.split_seed): retrain it"
            )


def new_action_head(init_meta: dict, model: UniLACT) -> bool:
    """Whether `model` acts in another action space than the --init run (`init_meta`, its config.json):
    another action size or chunk, or another gripper dimension (None: none, every dimension
    continuous). Its action head is then learned in fine-tuning (`ACTION_HEAD`), so the gripper is a
    fine-tuning setting (`FINETUNE_ONLY`)."""
    g = init_meta["policy"].get("gripper_dim", -1)
    init_gripper = None if g is None else g % init_meta["action_dim"]
    return (init_meta["action_dim"], init_meta["chunk"], init_gripper) != (
        model.action_dim,
        model.chunk,
        model.gripper_dim,
    )


def finetune_targets(model: UniLACT) -> list[str]:
    return model.latent.resolve(model.cfg.finetune_targets, "policy.finetune_targets") if model.latent else []


def finetune(
    dataset: str | Path,
    out: str | Path,
    cfg: Config,
    init: str | Path | None = None,
    lam_run: str | Path | None = None,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Stage 3 into run directory `out` (resumed when it holds a checkpoint) -> out."""
    out = Path(out)
    init_meta = read_policy_meta(init) if init else None
    if init_meta is not None:
        if lam_run and Path(lam_run).resolve() != Path(init_meta["lam"]):
            raise ConfigError(
                f"--lam {lam_run} differs from the LAM the --init run was pretrained on ({init_meta['lam']})"
            )
        lam_run = init_meta["lam"]
        pretrained = PolicyConfig(**init_meta["policy"])
        require_same(
            "policy",
            cfg.policy,
            pretrained,
            [k for k in dataclasses.asdict(pretrained) if k not in FINETUNE_ONLY],
            f"the architecture comes from the --init run {init}; only {', '.join(sorted(FINETUNE_ONLY))} "
            "may change in fine-tuning",
        )
        keep = {k: v for k, v in dataclasses.asdict(cfg.policy).items() if k in FINETUNE_ONLY}
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(pretrained, **keep))
    if lam_run is not None:
        cache, label_set = labelled_cache(lam_run, dataset, progress, cfg)
        spec = LatentSpec.from_label_set(cache.label_set(label_set))
    else:
        cache = build_cache(dataset, None, cfg.data, progress=progress and is_main())
        label_set, spec = None, None
    labels = [f"{label_set}/z_{c}" for c in spec.sizes] if spec else []
    train_set, val_set, train_eps, val_eps, eval_idx = policy_data(
        cache, cfg, "finetune", ("demo",), labels, require_labels=False
    )
    check_held_out_unseen(val_eps, lam_run, init, dataset)
    if not any(cache.episodes[i]["has_actions"] for i in train_eps):
        raise UnilactError(f"{dataset}: the demo episodes carry no actions; nothing to fine-tune on")
    if is_main():  # after every check against the dataset: a refused run leaves no run folder behind
        prepare_run_dir(out, cfg, ("policy", "finetune", "data"))
    torch.manual_seed(cfg.finetune.seed)
    wanted = spec.resolve(cfg.policy.finetune_targets, "policy.finetune_targets") if spec else []
    # heads: the --init run's, plus any fine-tuning target it was not pretrained on (fresh head)
    targets = list(init_meta["targets"]) if init_meta is not None else []
    targets += [t for t in wanted if t not in targets]
    model = UniLACT(
        cfg.policy, spec, cache.actions.shape[1], cfg.data.action_chunk, targets or ([spec.primary] if spec else [])
    )
    if init_meta is not None:
        leave_out = ()
        if new_action_head(init_meta, model):
            leave_out = ACTION_HEAD  # another embodiment: its head is learned here, the rest comes from stage 2
            log.info(
                "action head left at init (%s): the --init run acts in %d dims x %d steps (gripper dim %s), "
                "this dataset in %d x %d (gripper dim %s)",
                ", ".join(k.rstrip(".") for k in ACTION_HEAD),
                init_meta["action_dim"],
                init_meta["chunk"],
                init_meta["policy"].get("gripper_dim", -1),
                model.action_dim,
                model.chunk,
                model.cfg.gripper_dim,
            )
        missing = load_weights(model, init, strict=False, leave_out=leave_out)
        log.info("initialised from %s (%d tensors left at init: %s)", init, len(missing), missing[:4])
    mean, std = arm_stats(cache, train_eps, model.gripper_dim)
    model.arm_mean.copy_(torch.from_numpy(mean))
    model.arm_std.copy_(torch.from_numpy(std))
    ft_targets = finetune_targets(model)
    meta = {
        "stage": "finetune",
        "lam": str(Path(lam_run).resolve()) if lam_run else None,
        "label_set": label_set,
        "init": str(Path(init).resolve()) if init else None,
        "dataset": str(Path(dataset).resolve()),
        "dataset_fingerprint": content_fingerprint(dataset),
        "camera": training_camera(dataset),
        "data": dataclasses.asdict(cfg.data),
        "resolution": cache.resolution,
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "train_samples": len(train_set),
        "demos_per_task_cap": cfg.finetune.demos_per_task,
        "demos_per_task": demos_per_task(cache, train_eps),
        "tasks": cfg.finetune.tasks,
        "preset": cfg.preset,
        "seed": cfg.finetune.seed,
    }

    def step_loss(m, batch, step):
        return finetune_step_loss(m, batch, step, label_set, ft_targets, cfg.policy)

    train(
        model,
        train_set,
        cfg.finetune,
        out,
        step_loss,
        evaluate=lambda m, step: action_metrics(m, val_set, eval_idx, label_set),
        on_save=lambda m, step: save_policy(m, out, {**meta, "step": step}),
        progress=progress,
        stop_after=stop_after,
        find_unused=True,
    )
    if is_main() and stop_after is None:
        from unilact.eval.policy_report import majority_accuracy, write_policy_report

        base = {t: majority_accuracy(val_set, f"{label_set}/z_{TARGET_CODE[t]}") for t in ft_targets}
        report_meta = {**meta, "step": cfg.finetune.steps, "mean_action_l1": mean_action_l1(model, val_set, eval_idx)}
        write_policy_report(out, "Stage 3: action fine-tuning", report_meta, base)
    return out


def finetune_step_loss(
    m, batch: dict, step: int, label_set: str | None, targets: list[str], policy: PolicyConfig
) -> tuple[torch.Tensor, dict]:
    """Stage 3's loss of one step: latent_weight x the latent loss of one fine-tuning target (in
    turn; some samples' action queries blocked from the latents) + the action loss; with no
    `targets` (the no-latent policy), the action loss alone. `m` may be DDP-wrapped or compiled."""
    if targets:
        block = latent_block(batch, policy.latent_mask_prob)
        target = targets[step % len(targets)]
        lat, logs, out = latent_loss(m, batch, label_set, target, with_actions=True, block_latents=block)
    else:
        out, lat, logs = m(batch["rgb"], batch["instruction"], None, None, True), 0.0, {}
    act, act_logs = action_loss(m, out, batch)
    loss = policy.latent_weight * lat + act
    return loss, {"loss": loss.item(), **logs, **act_logs}


def latent_block(batch: dict, p: float) -> torch.Tensor:
    """(B,) bool: samples whose action queries cannot see the latent segment. Drawn with
    probability `p` (`policy.latent_mask_prob`), and always the frames without latent labels (the
    last H of a demo), which so train the actions as a policy acting without latents does."""
    drawn = torch.rand(len(batch["rgb"]), device=batch["rgb"].device) < p
    return drawn | ~batch["latent_valid"]


def mean_action_l1(model: UniLACT, dataset, idx: np.ndarray) -> float:
    """Held-out arm L1 of always predicting the training-mean arm action (the floor to beat)."""
    batch = to_device(collate([dataset[int(i)] for i in idx]), model.arm_std.device)
    arm, _ = split_actions(model, batch["actions"])
    arm = arm * model.arm_std  # normalised -> dataset units, centred on the mean
    return float(arm.abs().mean(-1)[batch["action_mask"]].mean())


# Policy settings a fine-tuning run may change on top of its --init run (the rest is the architecture).
# gripper_dim belongs to the action head, which stage 2 never trains: another one learns a new head.
FINETUNE_ONLY = {
    "plan_source",
    "finetune_targets",
    "latent_mask_prob",
    "arm_weight",
    "gripper_weight",
    "latent_weight",
    "dropout",
    "gripper_dim",
}
