"""Stage 1: train UniLARN on (o_t, o_{t+H}) pairs (`unilact train-lam`) and label a dataset with
the frozen model (`unilact label`)."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch
import yaml
from safetensors.torch import load_file, save_file

from unilact.config import Config, LAMConfig
from unilact.data.cache import FrameCache, build_cache, default_cache_dir
from unilact.data.lerobot import atomic_path, write_json_atomic
from unilact.data.windows import PairWindows, split_episodes
from unilact.errors import ConfigError, UnilactError
from unilact.models.unilarn import UniLARN
from unilact.train.loop import collate, is_main, setup_distributed, train

log = logging.getLogger(__name__)
EVAL_PAIRS = 512


def pair_inputs(batch: dict, modalities) -> tuple[dict, dict]:
    """Window batch -> ({m: o_t}, {m: o_{t+H}}), images float in [0, 1]."""
    o_t, o_h = {}, {}
    if "rgb" in modalities:
        rgb = batch["rgb"].float() / 255.0  # (B, 2, 3, S, S)
        o_t["rgb"], o_h["rgb"] = rgb[:, 0], rgb[:, 1]
    if "depth" in modalities:
        if "depth" not in batch:
            raise UnilactError("this LAM mode needs depth, and the dataset's cache has none (see `unilact depth`)")
        o_t["depth"], o_h["depth"] = batch["depth"][:, 0], batch["depth"][:, 1]
    return o_t, o_h


def lam_step_loss(model, batch: dict) -> tuple[torch.Tensor, dict]:
    core = model.module if hasattr(model, "module") else model
    o_t, o_h = pair_inputs(batch, core.modalities)
    out = model(o_t, o_h)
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
    from unilact.eval.lam_quality import latent_metrics, write_lam_report

    out = Path(out)
    _, world, _ = setup_distributed()
    if is_main():  # one rank checks the run directory and builds the cache; the others then open it
        _check_run_dir(out, cfg)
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
    train_eps, val_eps = split_episodes(cache, cfg.lam_train.holdout, seed=cfg.lam_train.seed)
    train_set = PairWindows(cache, h, episodes=train_eps, shift=cfg.data.augment_shift, seed=cfg.lam_train.seed,
                            invalid_fill=cfg.data.depth_invalid_fill)  # fmt: skip
    val_set = PairWindows(cache, h, episodes=val_eps or train_eps, invalid_fill=cfg.data.depth_invalid_fill)
    if len(train_set) == 0:
        raise UnilactError(f"{dataset}: no (o_t, o_t+H) pairs with H={h}; episodes are too short")
    torch.manual_seed(cfg.lam_train.seed)
    model = UniLARN(cfg.lam, distributed=world > 1)
    meta = {"frame_offset": h, "fps": cache.fps, "dataset": str(dataset), "cache": str(cache.path),
            "data": dataclasses.asdict(cfg.data), "train_episodes": train_eps, "val_episodes": val_eps}  # fmt: skip
    eval_idx = np.linspace(0, len(val_set) - 1, min(EVAL_PAIRS, len(val_set))).astype(int)

    def evaluate(m, step):
        return latent_metrics(m, val_set, eval_idx)

    train(model, train_set, cfg.lam_train, out, lam_step_loss, evaluate=evaluate,
          on_save=lambda m, step: save_lam(m, out, {**meta, "step": step}), progress=progress,
          stop_after=stop_after)  # fmt: skip
    if is_main() and stop_after is None:
        write_lam_report(model.eval(), out, train_set, val_set, eval_idx, meta)
    return out


def _check_run_dir(out: Path, cfg: Config) -> None:
    resolved = yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False)
    config = out / "config.yaml"
    if out.exists() and any(out.iterdir()):
        if not config.is_file():
            raise ConfigError(f"{out}: exists and is not a unilact run directory; choose another --out")
        old = yaml.safe_load(config.read_text())
        for section in ("lam", "lam_train", "data"):
            if old.get(section) != dataclasses.asdict(cfg).get(section):
                raise ConfigError(f"{out}: holds a run with different {section} settings; choose another --out")
        return
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(config) as tmp:
        tmp.write_text(resolved)


# ---------------------------------------------------------------- labelling


@torch.no_grad()
def label_dataset(lam_run: str | Path, dataset: str | Path, batch_size: int = 64, progress: bool = True) -> FrameCache:
    """Run the frozen LAM once over every (t, t+H) of `dataset`; store z_<code> labels in its cache."""
    from tqdm import tqdm

    from unilact.config import DataConfig

    model, meta = load_lam(lam_run)
    cache = build_cache(dataset, None, DataConfig(**meta["data"]), progress=progress)
    h = meta["frame_offset"] if cache.fps == meta["fps"] else DataConfig(**meta["data"]).offset_frames(cache.fps)
    pairs = PairWindows(cache, h, invalid_fill=meta["data"]["depth_invalid_fill"])
    labels = {name: np.full((len(cache), model.cfg.queries), -1, np.int16) for name in model.code_names}
    for start in tqdm(range(0, len(pairs), batch_size), desc="label", unit="batch", disable=not progress):
        idx = range(start, min(start + batch_size, len(pairs)))
        batch = collate([pairs[i] for i in idx])
        codes = model.encode(*pair_inputs(batch, model.modalities))
        frames = pairs.index[start : start + len(idx)]
        for name, c in codes.items():
            labels[name][frames] = c.numpy()
    info = {"lam": str(lam_run), "mode": model.cfg.mode, "frame_offset": h, "queries": model.cfg.queries,
            "codebook_size": model.cfg.codebook_size, "unified_codebook_size": model.cfg.unified_codebook_size}  # fmt: skip
    for name, arr in labels.items():
        cache.write_labels(f"z_{name}", arr, info)
    return FrameCache(cache.path)
