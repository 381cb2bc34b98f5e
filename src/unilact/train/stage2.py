"""Stage 2: latent pretraining of the UniLACT GPT (`unilact pretrain`), plus what stages 2 and 3
share: building the policy from labels, saving / loading it, latent losses and accuracy."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from unilact.atomic import atomic_path, write_json_atomic
from unilact.config import Config, DataConfig, PolicyConfig, require_same
from unilact.data.cache import FrameCache, build_cache, content_fingerprint, default_cache_dir
from unilact.data.camera import training_camera
from unilact.data.windows import PolicyWindows, cap_demos, keep_tasks, split_episodes
from unilact.errors import ConfigError, UnilactError
from unilact.models.policy import LATENT_INPUTS, MULTI, TARGET_CODE, LatentSpec, UniLACT
from unilact.train.loop import collate, is_main, prepare_run_dir, setup_distributed, to_device, train

log = logging.getLogger(__name__)


def core(model):
    return model.module if hasattr(model, "module") else model


# ---------------------------------------------------------------- labels -> targets


def label_names(spec: LatentSpec, label_set: str) -> list[str]:
    """Every label array a policy on `spec` reads: input codes and target codes."""
    return [f"{label_set}/z_{c}" for c in spec.sizes]


def batch_codes(batch: dict, label_set: str, code: str) -> torch.Tensor:
    return batch["targets"][f"{label_set}/z_{code}"]


def latent_loss(
    model,
    batch: dict,
    label_set: str,
    target: str,
    with_actions: bool = False,
    block_latents: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict, dict]:
    """Cross-entropy of the target tokens (teacher forced on the input codes) -> (loss, logs, out).

    Samples without labels (stage 3 keeps the last H frames of a demo, which have none: code -1)
    add nothing to the loss and are fed code 0 as input; their action queries must be blocked from
    the latents (stage 3 does so). The mean is over every target token of the batch, labelled or
    not: a fixed denominator, as in `action_loss`; with every sample labelled it is the plain mean."""
    m = core(model)
    code_in = m.input_code(m.targets[0] if target == MULTI else target)
    codes_in = batch_codes(batch, label_set, code_in).clamp(min=0)
    out = model(
        batch["rgb"], batch["instruction"], target, codes_in, with_actions, block_latents, batch.get("feat_rgb")
    )
    loss, logs = 0.0, {}
    for t, logits in out["logits"].items():
        y = batch_codes(batch, label_set, TARGET_CODE[t])  # (B, N), -1 = no label
        ce = F.cross_entropy(logits.flatten(0, 1), y.flatten(), ignore_index=-1, reduction="sum") / y.numel()
        loss = loss + ce
        labelled = y >= 0
        logs[f"ce_{t}"] = ce.item()
        logs[f"acc_{t}"] = ((logits.argmax(-1) == y) & labelled).sum().item() / max(1, labelled.sum().item())
    return loss, logs, out


def eval_batches(model, dataset, idx: np.ndarray, batch_size: int = 64):
    """Collated batches of dataset[idx] on the model's device, each sample loaded once."""
    device = next(core(model).parameters()).device
    for start in range(0, len(idx), batch_size):
        yield to_device(collate([dataset[int(i)] for i in idx[start : start + batch_size]]), device)


@torch.no_grad()
def latent_accuracy(model, dataset, idx: np.ndarray, label_set: str, batch_size: int = 64) -> dict:
    """Held-out teacher-forced top-1 accuracy and cross-entropy per target modality."""
    m = core(model)
    sums: dict[str, float] = {}
    for batch in eval_batches(m, dataset, idx, batch_size):
        for t in m.targets:
            _, logs, _ = latent_loss(m, batch, label_set, t)
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v * len(batch["rgb"])
    return {k: v / len(idx) for k, v in sums.items()}


# ---------------------------------------------------------------- saving and loading


def save_policy(model: UniLACT, run: Path, meta: dict) -> None:
    """model.safetensors (frozen text / image encoders left out) + config.json, atomically."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.trainable_state_dict().items()}
    with atomic_path(run / "model.safetensors") as tmp:
        save_file(state, str(tmp))
    latent = dataclasses.asdict(model.latent) if model.latent is not None else None
    write_json_atomic(
        run / "config.json",
        {
            "type": "unilact_policy",
            "policy": dataclasses.asdict(model.cfg),
            "latent": latent,
            "action_dim": model.action_dim,
            "chunk": model.chunk,
            "targets": model.targets,
            **meta,
        },
    )


def read_policy_meta(run: str | Path) -> dict:
    run = Path(run)
    if not (run / "config.json").is_file() or not (run / "model.safetensors").is_file():
        raise ConfigError(f"{run}: not a trained policy (config.json / model.safetensors missing)")
    meta = json.loads((run / "config.json").read_text())
    if meta.get("type") != "unilact_policy":
        raise ConfigError(f"{run / 'config.json'}: type {meta.get('type')!r} is not 'unilact_policy'")
    return meta


def build_policy(meta: dict, policy_cfg: PolicyConfig | None = None, targets: list[str] | None = None) -> UniLACT:
    """A policy of the shape `meta` (a config.json) describes; `policy_cfg` / `targets` override."""
    cfg = policy_cfg or PolicyConfig(**meta["policy"])
    latent = LatentSpec(**meta["latent"]) if meta["latent"] else None
    return UniLACT(cfg, latent, meta["action_dim"], meta["chunk"], targets or meta["targets"])


def load_weights(model: UniLACT, run: str | Path, strict: bool = True, leave_out: tuple[str, ...] = ()) -> list[str]:
    """Load run's model.safetensors into `model` -> keys of `model` it did not provide. Keys
    starting with one of `leave_out` are not loaded (e.g. `ACTION_HEAD` for another embodiment)."""
    path = Path(run) / "model.safetensors"
    state = {k: v for k, v in load_file(str(path)).items() if not k.startswith(leave_out)}
    own = model.trainable_state_dict()
    unexpected = [k for k in state if k not in own]
    bad = [k for k in state if k in own and state[k].shape != own[k].shape]
    missing = [k for k in own if k not in state]
    if unexpected or bad or (strict and missing):
        raise ConfigError(
            f"{path}: does not fit this policy (missing {missing[:4]}, unexpected {unexpected[:4]}, "
            f"wrong shape {bad[:4]})"
        )
    model.load_state_dict(state, strict=False)
    return missing


def load_policy(run: str | Path, device: str = "cpu") -> tuple[UniLACT, dict]:
    meta = read_policy_meta(run)
    model = build_policy(meta)
    load_weights(model, run)
    return model.to(device).eval(), meta


# ---------------------------------------------------------------- training


def policy_data(
    cache: FrameCache,
    cfg: Config,
    section: str,
    roles,
    labels: list[str],
    features: dict | None = None,
    require_labels: bool = True,
):
    """(train windows, held-out windows, train episodes, held-out episodes, evaluation indices)
    over the dataset's one split (`data.holdout`); with `features` (precomputed frozen-encoder
    rows) the training and held-out windows carry them, unshifted; `require_labels=False` keeps the frames
    without latent labels (stage 3: every variant gets action supervision on the same frames)."""
    tcfg = getattr(cfg, section)  # a demo budget outside stage 3 is refused by pretrain() itself
    train_eps, val_eps = split_episodes(cache, cfg.data.holdout, seed=cfg.data.split_seed, roles=roles)
    train_eps = cap_demos(cache, train_eps, tcfg.demos_per_task, seed=cfg.data.split_seed)  # held-out: unchanged
    train_eps, val_eps = (keep_tasks(cache, eps, tcfg.tasks) for eps in (train_eps, val_eps))
    if not train_eps:
        raise UnilactError(f"{cache.path}: no episodes with role {'/'.join(roles)} for {section}")
    train_set = PolicyWindows(
        cache,
        cfg.data.action_chunk,
        roles=roles,
        episodes=train_eps,
        labels=labels,
        shift=0 if features else cfg.data.augment_shift,
        seed=tcfg.seed,
        features=features,
        require_labels=require_labels,
    )
    val_set = PolicyWindows(
        cache,
        cfg.data.action_chunk,
        roles=roles,
        episodes=val_eps or train_eps,
        labels=labels,
        features=features,
        require_labels=require_labels,
    )
    if len(val_set) == 0:  # every held-out episode too short for a labelled frame: as if none were held out
        log.warning(
            "the held-out episodes %s have no labelled frames; %s evaluates on training frames", val_eps, section
        )
        val_set = PolicyWindows(
            cache,
            cfg.data.action_chunk,
            roles=roles,
            episodes=train_eps,
            labels=labels,
            features=features,
            require_labels=require_labels,
        )
    if len(train_set) == 0:
        raise UnilactError(f"{cache.path}: no labelled frames for {section}; run `unilact label` first")
    idx = np.linspace(0, len(val_set) - 1, min(tcfg.eval_samples, len(val_set))).astype(int)
    return train_set, val_set, train_eps, val_eps, idx


def policy_features(cache: FrameCache, model: UniLACT, cfg: Config, progress: bool) -> dict | None:
    """{"rgb": cached frozen-encoder features} for stage 2 (`data.feature_cache`), else None."""
    if cfg.policy.encoder != "mae" or not cfg.data.feature_cache:
        return None
    from unilact.data.features import shared_features

    log.info("stage 2 reads precomputed %s features (no random-shift augmentation)", cfg.policy.mae_dir)
    return shared_features(
        cache, model.image, cfg.policy.mae_dir, ["rgb"], progress=progress, device=setup_distributed()[2]
    )


def same_dataset(info: dict, dataset: str | Path) -> bool:
    """Whether the run whose config.json is `info` was trained on `dataset`, by content
    (`cache.content_fingerprint`: a copy or a move of the data is the same dataset). A run that
    recorded no fingerprint is compared by the content of the dataset its `dataset` names; one with
    no `dataset`, or whose dataset is gone, counts as trained on this one: its held-out checks apply."""
    from unilact.data.cache import content_fingerprint

    mine = content_fingerprint(dataset)
    if info.get("dataset_fingerprint"):
        return info["dataset_fingerprint"] == mine
    theirs = Path(info["dataset"]) if info.get("dataset") else None
    if theirs is None or not theirs.is_dir() or theirs.resolve() == Path(dataset).resolve():
        return True
    return content_fingerprint(theirs) == mine


def lam_data(cfg: Config, lam_run: str | Path, dataset: str | Path) -> DataConfig | None:
    """The data settings `dataset` is cached and labelled with for the LAM `lam_run`: None for the
    LAM's own (its own dataset), else those of the run's own camera keys.

    On the LAM's own dataset, the LAM's: every `DataConfig.LAM_KEYS` of the run must equal them,
    since stages 2-3 read the cache and labels the LAM made. On another dataset (a LAM trained on
    OXE labelling CALVIN) the frames must reach the LAM as its own did (`DataConfig.LAM_FRAME_KEYS`:
    resolution, depth normalisation), while the camera keys, the split and H in frames are the
    dataset's own; H is checked against the LAM's once the dataset's fps is known (`check_offset`)."""
    path = Path(lam_run) / "config.json"
    if not path.is_file():
        raise ConfigError(f"{lam_run}: not a trained LAM (config.json missing); run `unilact train-lam`")
    meta = json.loads(path.read_text())
    used = DataConfig(**meta["data"])
    if same_dataset(meta, dataset):
        require_same(
            "data",
            cfg.data,
            used,
            DataConfig.LAM_KEYS,
            f"stages 2-3 read the cache and labels of the LAM run {lam_run}, made with its data settings; "
            "use those, or train a LAM with these",
        )
        return None
    require_same(
        "data",
        cfg.data,
        used,
        DataConfig.LAM_FRAME_KEYS,
        f"the LAM run {lam_run} was trained on {meta.get('dataset')} with these frame settings, and "
        f"labels {dataset} only with the same ones",
    )
    return dataclasses.replace(used, rgb_key=cfg.data.rgb_key, depth_key=cfg.data.depth_key)


def check_offset(cfg: Config, lam_run: str | Path, fps: float) -> None:
    """The run's H at this dataset's `fps` must be the H the LAM labels it at (`label_offset`): the
    latent tokens describe the motion over that span."""
    from unilact.train.stage1 import label_offset

    meta = json.loads((Path(lam_run) / "config.json").read_text())
    want, used = cfg.data.offset_frames(fps), label_offset(meta, fps)
    if want != used:
        lam = meta["data"]
        span = (
            f"frame_offset_s={lam['frame_offset_s']}"
            if lam.get("frame_offset_s")
            else f"frame_offset={lam['frame_offset']}"
        )
        raise ConfigError(
            f"data.frame_offset={cfg.data.frame_offset}, frame_offset_s={cfg.data.frame_offset_s} give "
            f"H = {want} frames at this dataset's {fps:g} fps, but the LAM run {lam_run} ({span}, "
            f"trained at {meta['fps']:g} fps) labels it at H = {used}; set H to {used} frames"
        )


def labelled_cache(lam_run: str | Path, dataset: str | Path, progress: bool, cfg: Config) -> tuple[FrameCache, str]:
    """Rank 0 makes sure the dataset carries this LAM's labels; the other ranks then open it."""
    from unilact.train.stage1 import default_label_set, ensure_labels

    data = lam_data(cfg, lam_run, dataset)
    _, world, _ = setup_distributed()
    if is_main():
        if data is not None:  # another dataset: cached at its own keys first, its fps checked before labelling
            check_offset(cfg, lam_run, build_cache(dataset, None, data, progress=progress).fps)
        cache, name = ensure_labels(lam_run, dataset, progress=progress, data=data)
    if world > 1:
        torch.distributed.barrier()
    if not is_main():
        cache, name = FrameCache(default_cache_dir(dataset)), default_label_set(lam_run)
    return cache, name


def pretrain_step_loss(
    m, batch: dict, step: int, label_set: str, targets: list[str], task: str
) -> tuple[torch.Tensor, dict]:
    """Stage 2's loss of one step: the latent loss of one target in turn, or of the shared `multi`
    start token when `task` is multi. `m` may be DDP-wrapped or compiled."""
    target = MULTI if task == MULTI else targets[step % len(targets)]
    loss, logs, _ = latent_loss(m, batch, label_set, target)
    return loss, {"loss": loss.item(), **logs}


def pretrain(
    lam_run: str | Path,
    dataset: str | Path,
    out: str | Path,
    cfg: Config,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Stage 2 into run directory `out` (resumed when it holds a checkpoint) -> out."""
    out = Path(out)
    cfg.pretrain.refuse_demo_budget("pretrain")
    cache, label_set = labelled_cache(lam_run, dataset, progress, cfg)
    spec = LatentSpec.from_label_set(cache.label_set(label_set))
    targets = spec.resolve(cfg.policy.targets, "policy.targets")
    if cfg.policy.task == MULTI and len({LATENT_INPUTS[spec.mode][t] for t in targets}) > 1:
        raise ConfigError(f"policy.task='multi' needs one input code for all targets; a {spec.mode!r} LAM has several")
    log.info("stage 2: %s LAM, targets %s (%s-task)", spec.mode, targets, cfg.policy.task)
    labels = label_names(spec, label_set)
    torch.manual_seed(cfg.pretrain.seed)
    model = UniLACT(cfg.policy, spec, cache.actions.shape[1], cfg.data.action_chunk, targets)
    features = policy_features(cache, model, cfg, progress)
    train_set, val_set, train_eps, val_eps, eval_idx = policy_data(
        cache, cfg, "pretrain", ("video", "demo"), labels, features
    )
    if is_main():  # after every check against the LAM and the dataset: a refused run leaves no run folder behind
        prepare_run_dir(out, cfg, ("policy", "pretrain", "data"))
    meta = {
        "stage": "pretrain",
        "lam": str(Path(lam_run).resolve()),
        "label_set": label_set,
        "dataset": str(Path(dataset).resolve()),
        "dataset_fingerprint": content_fingerprint(dataset),
        "camera": training_camera(dataset),
        "data": dataclasses.asdict(cfg.data),
        "resolution": cache.resolution,
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "preset": cfg.preset,
        "seed": cfg.pretrain.seed,
    }

    def step_loss(m, batch, step):
        return pretrain_step_loss(m, batch, step, label_set, targets, cfg.policy.task)

    train(
        model,
        train_set,
        cfg.pretrain,
        out,
        step_loss,
        evaluate=lambda m, step: latent_accuracy(m, val_set, eval_idx, label_set),
        on_save=lambda m, step: save_policy(m, out, {**meta, "step": step}),
        progress=progress,
        stop_after=stop_after,
        find_unused=True,
    )
    if is_main() and stop_after is None:
        from unilact.eval.policy_report import majority_accuracy, write_policy_report

        base = {t: majority_accuracy(val_set, f"{label_set}/z_{TARGET_CODE[t]}") for t in targets}
        write_policy_report(out, "Stage 2: latent pretraining", {**meta, "step": cfg.pretrain.steps}, base)
    return out
