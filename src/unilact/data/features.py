"""Frozen-encoder feature cache: a frozen image encoder's outputs for every cached frame, once.

When the image encoder is frozen (`encoder: mae`, the paper preset), stages 1 and 2 would run it
on every frame of every batch, yet its output for a frame never changes. `ensure_features` runs
it once over the cache and stores

    <cache>/features/<encoder>-<hash>/rgb.npy      (N, L, F) float16, memory-mapped
                                       depth.npy    the same for depth (LAM modes that use it)
                                       set.json     written last: encoder fingerprint, shapes

The windows then hand the training step these rows instead of pixels for the encoder (the
decoders still get pixels). Features are of the *unshifted* frames, so the stages that use them
train without random-shift augmentation. The set name hashes the encoder directory; its
fingerprint (config + weights size / mtime) and the cache's source fingerprint decide whether a
stored set is still valid, so a changed encoder or dataset is recomputed, never silently reused.
Size: MAE ViT-L/16 at 224 px is 197 x 1024 values per frame, ~0.4 MB in float16.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from unilact.atomic import write_json_atomic
from unilact.data import depth as depth_norm
from unilact.data.cache import FrameCache
from unilact.errors import DatasetError

log = logging.getLogger(__name__)
DTYPE = np.float16


def encoder_fingerprint(encoder_dir: str | Path) -> dict:
    """What identifies a frozen encoder checkpoint: its resolved path, config and weight files."""
    path = Path(encoder_dir).resolve()
    weights = sorted(p for p in path.iterdir() if p.suffix in (".safetensors", ".bin"))
    return {
        "encoder": str(path),
        "config": json.loads((path / "config.json").read_text()),
        "weights": {p.name: [p.stat().st_size, p.stat().st_mtime_ns] for p in weights},
    }


def feature_set_name(encoder_dir: str | Path) -> str:
    """`<dir name>-<6-hex hash of its path>`, e.g. `mae-vit-large-3f2a1c`."""
    path = Path(encoder_dir).resolve()
    return f"{path.name}-{hashlib.sha1(str(path).encode()).hexdigest()[:6]}"


def load_features(cache: FrameCache, encoder_dir: str | Path, modalities) -> dict[str, np.ndarray] | None:
    """The stored features {modality: (N, L, F) memmap} if complete and current, else None."""
    root = cache.path / "features" / feature_set_name(encoder_dir)
    info = root / "set.json"
    if not info.is_file():
        return None
    meta = json.loads(info.read_text())
    current = meta.get("fingerprint") == cache.manifest["source_fingerprint"] and meta.get(
        "encoder_fingerprint"
    ) == encoder_fingerprint(encoder_dir)
    if not current or not set(modalities) <= set(meta["modalities"]):
        return None
    return {m: np.load(root / f"{m}.npy", mmap_mode="r") for m in modalities}


@torch.no_grad()
def ensure_features(
    cache: FrameCache,
    encoder: torch.nn.Module,
    encoder_dir: str | Path,
    modalities,
    invalid_fill: float = 1.0,
    batch_size: int = 32,
    progress: bool = True,
    device: torch.device | None = None,
) -> dict[str, np.ndarray]:
    """{modality: (N, L, F) float16 memmap} of `encoder` over every frame of `cache` (computed now
    for the modalities missing or stale; `encoder` must be the frozen model `encoder_dir` holds)."""
    modalities = list(modalities)
    have = load_features(cache, encoder_dir, modalities)
    if have is not None:
        return have
    if "depth" in modalities and cache.depth is None:
        raise DatasetError(f"{cache.path}: depth features asked for, but the cache has no depth")
    n = len(cache)
    if n == 0:
        raise DatasetError(f"{cache.path}: the cache holds no frames to compute features of")
    name = feature_set_name(encoder_dir)
    root, tmp = cache.path / "features" / name, cache.path / "features" / f"{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if device is not None:
        encoder.to(device)  # the training device: a GPU box computes the features on its GPU
    device = next(encoder.parameters()).device
    encoder.eval()
    for m in modalities:
        out = None
        bar = tqdm(range(0, n, batch_size), desc=f"features {m}", unit="batch", disable=not progress)
        for start in bar:
            x = frames_for_encoder(cache, m, slice(start, min(start + batch_size, n)), invalid_fill)
            f = encoder(x.to(device)).float().cpu().numpy()  # (b, L, F)
            if out is None:
                out = np.lib.format.open_memmap(tmp / f"{m}.npy", mode="w+", dtype=DTYPE, shape=(n, *f.shape[1:]))
            out[start : start + len(f)] = f
        out.flush()
        del out
    write_json_atomic(
        tmp / "set.json",
        {
            "modalities": modalities,
            "dtype": np.dtype(DTYPE).name,
            "fingerprint": cache.manifest["source_fingerprint"],
            "encoder_fingerprint": encoder_fingerprint(encoder_dir),
        },
    )
    shutil.rmtree(root, ignore_errors=True)
    tmp.rename(root)  # the set appears complete or not at all
    log.info("frozen-encoder features of %d frames -> %s", n, root)
    return load_features(cache, encoder_dir, modalities)


def shared_features(
    cache: FrameCache,
    encoder: torch.nn.Module,
    encoder_dir: str | Path,
    modalities,
    invalid_fill: float = 1.0,
    progress: bool = True,
    device: torch.device | None = None,
) -> dict[str, np.ndarray]:
    """`ensure_features` on rank 0 (on `device`) while the other ranks of a distributed run wait;
    then every rank opens the same memory-mapped set."""
    dist = torch.distributed.is_available() and torch.distributed.is_initialized()
    rank0 = not dist or torch.distributed.get_rank() == 0
    if rank0:
        feats = ensure_features(cache, encoder, encoder_dir, modalities, invalid_fill, progress=progress, device=device)
    if dist:
        torch.distributed.barrier()
    if not rank0:
        feats = load_features(cache, encoder_dir, modalities)
    if feats is None:
        raise DatasetError(f"{cache.path}: frozen-encoder features of {encoder_dir} missing after computing them")
    return feats


def frames_for_encoder(cache: FrameCache, modality: str, rows: slice, invalid_fill: float) -> torch.Tensor:
    """Cached frames as the windows give them to the encoder: RGB (b, 3, S, S) or depth (b, 1, S, S)
    float in [0, 1]."""
    if modality == "rgb":
        return torch.from_numpy(np.ascontiguousarray(cache.rgb[rows].transpose(0, 3, 1, 2))).float() / 255.0
    codes = np.asarray(cache.depth[rows])[:, None]
    return torch.from_numpy(depth_norm.decode(codes, invalid_fill))
