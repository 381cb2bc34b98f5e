"""Stage 1: train UniLARN on (o_t, o_{t+H}) pairs (`unilact train-lam`) and label a dataset with
the frozen model (`unilact label`)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from unilact.atomic import atomic_path, write_json_atomic
from unilact.config import Config, DataConfig, LAMConfig
from unilact.data.cache import FrameCache, build_cache, content_fingerprint, default_cache_dir
from unilact.data.windows import PairWindows, split_episodes
from unilact.errors import ConfigError, UnilactError
from unilact.eval.lam_quality import latent_metrics, pair_features, write_lam_report
from unilact.models.unilarn import UniLARN, pair_inputs
from unilact.train.loop import collate, is_main, prepare_run_dir, setup_distributed, train

log = logging.getLogger(__name__)
PROBE_MAX = 4000  # training windows the end-of-run latent probe fits on, at most


def lam_step_loss(model, batch: dict, step: int) -> tuple[torch.Tensor, dict]:
    core = model.module if hasattr(model, "module") else model
    o_t, o_h = pair_inputs(batch, core.modalities)
    out = model(o_t, o_h, pair_features(batch))
    logs = {"loss": out["loss"].item(), "vq": out["vq_loss"].item()}
    logs |= {f"mse_{m}": v.item() for m, v in out["mse"].items()}
    return out["loss"], logs


# ---------------------------------------------------------------- saving and loading


def save_lam(model: UniLARN, run: Path, meta: dict) -> None:
    """model.safetensors (frozen encoders left out) + config.json, each written atomically."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.trainable_state_dict().items()}
    with atomic_path(run / "model.safetensors") as tmp:
        save_file(state, str(tmp))
    write_json_atomic(run / "config.json", {"type": "unilarn", "lam": dataclasses.asdict(model.cfg), **meta})


def load_lam(run: str | Path, device: str = "cpu") -> tuple[UniLARN, dict]:
    """A trained LAM in eval mode (frozen encoders reloaded from their own directories)."""
    run = Path(run)
    if not (run / "config.json").is_file() or not (run / "model.safetensors").is_file():
        raise ConfigError(
            f"{run}: not a trained LAM (config.json / model.safetensors missing); run `unilact train-lam`"
        )
    meta = json.loads((run / "config.json").read_text())
    if meta.get("type") != "unilarn":
        raise ConfigError(f"{run / 'config.json'}: type {meta.get('type')!r} is not 'unilarn'")
    model = UniLARN(LAMConfig(**meta["lam"]))
    missing, unexpected = model.load_state_dict(load_file(str(run / "model.safetensors")), strict=False)
    frozen = set(model.state_dict()) - set(model.trainable_state_dict())
    if unexpected or set(missing) - frozen:
        raise ConfigError(
            f"{run / 'model.safetensors'}: does not match its config (missing {sorted(set(missing) - frozen)[:5]}, unexpected {unexpected[:5]})"
        )
    return model.to(device).eval(), meta


# ---------------------------------------------------------------- training


def train_lam(
    dataset: str | Path, out: str | Path, cfg: Config, progress: bool = True, stop_after: int | None = None
) -> Path:
    """Train stage 1 into run directory `out` (resumed when it holds a checkpoint) -> out."""
    out = Path(out)
    cfg.lam_train.refuse_demo_budget("lam_train")
    _, world, _ = setup_distributed()
    if is_main():  # one rank checks the run directory and builds the cache; the others then open it
        prepare_run_dir(out, cfg, ("lam", "lam_train", "data"))
        cache = build_cache(dataset, None, cfg.data, progress=progress)
    if world > 1:
        torch.distributed.barrier()
    if not is_main():
        cache = FrameCache(default_cache_dir(dataset))
    h = cfg.data.offset_frames(cache.fps)
    if cfg.lam.image_size > cache.resolution:
        log.warning(
            "lam.image_size=%d is above the cache's %d px; frames are upsampled", cfg.lam.image_size, cache.resolution
        )
    train_eps, val_eps = split_episodes(cache, cfg.data.holdout, seed=cfg.data.split_seed)
    torch.manual_seed(cfg.lam_train.seed)
    model = UniLARN(cfg.lam, distributed=world > 1)
    features = lam_features(cache, model, cfg, progress)
    train_set, val_set = pair_sets(cache, h, train_eps, val_eps, cfg.data, features, cfg.lam_train.seed)
    if len(train_set) == 0:
        raise UnilactError(f"{dataset}: no (o_t, o_t+H) pairs with H={h}; episodes are too short")
    meta = {
        "frame_offset": h,
        "fps": cache.fps,
        "dataset": str(Path(dataset).resolve()),
        "dataset_fingerprint": content_fingerprint(dataset),
        "cache": str(cache.path),
        "data": dataclasses.asdict(cfg.data),
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "preset": cfg.preset,
        "seed": cfg.lam_train.seed,
    }
    eval_idx = np.linspace(0, len(val_set) - 1, min(cfg.lam_train.eval_samples, len(val_set))).astype(int)

    def evaluate(m, step):
        return latent_metrics(m, val_set, eval_idx)

    train(
        model,
        train_set,
        cfg.lam_train,
        out,
        lam_step_loss,
        evaluate=evaluate,
        on_save=lambda m, step: save_lam(m, out, {**meta, "step": step}),
        progress=progress,
        stop_after=stop_after,
    )
    if is_main() and stop_after is None:
        probe_set = pair_sets(cache, h, train_eps, val_eps, cfg.data, features, cfg.lam_train.seed, augment=False)[0]
        write_lam_report(
            model.eval(),
            out,
            probe_set,
            val_set,
            eval_idx,
            meta,
            probe_max=min(PROBE_MAX, 8 * cfg.lam_train.eval_samples),
        )
    return out


def pair_sets(
    cache: FrameCache,
    h: int,
    train_eps: list,
    val_eps: list,
    data: DataConfig,
    features: dict | None,
    seed: int,
    augment: bool = True,
) -> tuple[PairWindows, PairWindows]:
    """(training, held-out) (o_t, o_t+H) windows; the training ones random-shifted (`data.augment_shift`)
    when `augment` and no frozen features are read; the held-out ones fall back to the training
    episodes when none is held out or every held-out episode is shorter than H."""
    shift = data.augment_shift if augment and not features else 0
    train_set = PairWindows(
        cache, h, episodes=train_eps, shift=shift, seed=seed, invalid_fill=data.depth_invalid_fill, features=features
    )
    val_set = PairWindows(
        cache, h, episodes=val_eps or train_eps, invalid_fill=data.depth_invalid_fill, features=features
    )
    if len(val_set) == 0:
        log.warning(
            "the held-out episodes %s have no (o_t, o_t+H) pairs at H=%d; stage 1 evaluates on training pairs",
            val_eps,
            h,
        )
        val_set = PairWindows(cache, h, episodes=train_eps, invalid_fill=data.depth_invalid_fill, features=features)
    return train_set, val_set


def report_lam(run: str | Path, progress: bool = True) -> Path:
    """Rewrite a trained LAM's lam_report.md / lam_quality.json and plots from its weights, on the
    dataset, episodes, H and evaluation pairs it trained with -> the report's path."""
    run = Path(run)
    model, meta = load_lam(run)
    cfg = _run_config(run)
    data = DataConfig(**meta["data"])
    cache = build_cache(meta["dataset"], None, data, progress=progress)
    features = lam_features(cache, model, cfg, progress)
    train_set, val_set = pair_sets(
        cache,
        meta["frame_offset"],
        meta["train_episodes"],
        meta["val_episodes"],
        data,
        features,
        meta["seed"],
        augment=False,
    )
    n = min(cfg.lam_train.eval_samples, len(val_set))
    eval_idx = np.linspace(0, len(val_set) - 1, n).astype(int)
    return write_lam_report(
        model, run, train_set, val_set, eval_idx, meta, probe_max=min(PROBE_MAX, 8 * cfg.lam_train.eval_samples)
    )


def _run_config(run: Path) -> Config:
    """The Config a run directory was trained with (its config.yaml)."""
    from unilact.config import load_config

    path = run / "config.yaml"
    if not path.is_file():
        raise ConfigError(f"{path}: missing; `unilact lam-report` needs the run's own settings")
    return load_config(path)


def lam_features(cache: FrameCache, model: UniLARN, cfg: Config, progress: bool) -> dict | None:
    """The frozen encoder's cached features for training (`data.feature_cache`), else None."""
    if cfg.lam.encoder != "mae" or not cfg.data.feature_cache:
        return None
    from unilact.data.features import shared_features

    encoder = model.idm[model.modalities[0]].encoder  # one frozen MAE for RGB and depth
    log.info("stage 1 reads precomputed %s features (no random-shift augmentation)", cfg.lam.mae_dir)
    return shared_features(
        cache,
        encoder,
        cfg.lam.mae_dir,
        model.modalities,
        cfg.data.depth_invalid_fill,
        progress,
        device=setup_distributed()[2],
    )


# ---------------------------------------------------------------- labelling


def lam_fingerprint(lam_run: str | Path) -> dict:
    """Which trained LAM this is: its resolved path and the size / mtime of its weights."""
    run = Path(lam_run).resolve()
    st = (run / "model.safetensors").stat()
    return {"lam": str(run), "weights_size": st.st_size, "weights_mtime_ns": st.st_mtime_ns}


def default_label_set(lam_run: str | Path) -> str:
    """Label-set name for a LAM run: its directory name plus a short hash of its full path, so two
    LAMs never overwrite each other's labels in one cache (`lam-rgb-3f2a1c`)."""
    run = Path(lam_run).resolve()
    return f"{run.name}-{hashlib.sha1(str(run).encode()).hexdigest()[:6]}"


def ensure_labels(
    lam_run: str | Path, dataset: str | Path, progress: bool = True, data: DataConfig | None = None
) -> tuple[FrameCache, str]:
    """The dataset's cache with up-to-date labels of `lam_run` (labelled now if missing or stale).
    `data`: the settings to label it with (default: the LAM's own, for its own dataset; another
    dataset's are `stage2.lam_data`'s)."""
    name = default_label_set(lam_run)
    cache = FrameCache(default_cache_dir(dataset)) if default_cache_dir(dataset).is_dir() else None
    if cache is not None:
        info = cache.label_set(name)
        fresh = info and info.get("fingerprint") == cache.manifest["source_fingerprint"]
        if fresh and info.get("lam_fingerprint") == lam_fingerprint(lam_run):
            return cache, name
    return label_dataset(lam_run, dataset, progress=progress, data=data), name


def label_offset(meta: dict, fps: float) -> int:
    """H in frames at which the LAM whose config.json is `meta` labels a dataset recorded at `fps`:
    the H it trained at on a dataset of its own fps, else its `data` settings' H at this fps (in
    seconds, converted, when it set frame_offset_s: how a LAM's H carries across frame rates)."""
    return meta["frame_offset"] if fps == meta["fps"] else DataConfig(**meta["data"]).offset_frames(fps)


@torch.no_grad()
def label_dataset(
    lam_run: str | Path,
    dataset: str | Path,
    batch_size: int = 64,
    progress: bool = True,
    label_set: str | None = None,
    data: DataConfig | None = None,
) -> FrameCache:
    """Run the frozen LAM once over every (t, t+H) of `dataset` (H: `label_offset`); store its
    z_<code> labels in the cache as label set `label_set` (default: `default_label_set(lam_run)`).
    `data`: the settings to cache the dataset with (default: the LAM's own). With `data.feature_cache`
    the frozen encoder's rows are read from the cache when it holds them (stage 1 computed them)."""
    from tqdm import tqdm

    model, meta = load_lam(lam_run)
    name = label_set or default_label_set(lam_run)
    data = data or DataConfig(**meta["data"])
    cache = build_cache(dataset, None, data, progress=progress)
    h = label_offset(meta, cache.fps)
    feats = None
    if model.cfg.encoder == "mae" and data.feature_cache:  # the frozen encoder's rows, where the cache holds them
        from unilact.data.features import load_features

        feats = load_features(cache, model.cfg.mae_dir, model.modalities)
    pairs = PairWindows(cache, h, invalid_fill=meta["data"]["depth_invalid_fill"], features=feats)
    labels = {code: np.full((len(cache), model.cfg.queries), -1, np.int16) for code in model.code_names}
    for start in tqdm(range(0, len(pairs), batch_size), desc="label", unit="batch", disable=not progress):
        idx = range(start, min(start + batch_size, len(pairs)))
        batch = collate([pairs[i] for i in idx])
        _, codes, _ = model.quantise(*pair_inputs(batch, model.modalities), pair_features(batch))
        frames = pairs.index[start : start + len(idx)]
        for code, c in codes.items():
            labels[code][frames] = c.numpy()
    info = {
        "lam": str(Path(lam_run).resolve()),
        "mode": model.cfg.mode,
        "frame_offset": h,
        "queries": model.cfg.queries,
        "codebook_size": model.cfg.codebook_size,
        "unified_codebook_size": model.cfg.unified_codebook_size,
    }
    set_json = cache.path / "labels" / name / "set.json"
    set_json.unlink(missing_ok=True)  # incomplete until every array is written
    for code, arr in labels.items():
        cache.write_labels(f"{name}/z_{code}", arr, info)
    write_json_atomic(
        set_json,
        {
            **info,
            "codes": [f"z_{c}" for c in model.code_names],
            "lam_fingerprint": lam_fingerprint(lam_run),
            "fingerprint": cache.manifest["source_fingerprint"],
        },
    )
    return FrameCache(cache.path)
