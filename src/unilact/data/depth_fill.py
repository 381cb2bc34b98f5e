"""`unilact depth`: fill depth for an RGB-only dataset with Depth-Anything-V2 (through `transformers`).

Most of Open X-Embodiment has no depth, so the paper predicts it. The result is a new LeRobot v3.0
dataset with the source's RGB, actions, states, roles and instructions plus a depth feature.

What the depth feature holds depends on the checkpoint (its config's `depth_estimation_type`):
- "metric" checkpoints predict metres (up to the config's `max_depth`: 20 indoor, 80 outdoor);
  they are stored as such (`is_metric: True`); values beyond what millimetre PNGs hold (65.5 m)
  become 0 = invalid, like the simulator's background.
- "relative" checkpoints predict affine-invariant inverse depth (larger = nearer) with unknown
  scale and shift per image, so no metric depth can be recovered. We store a depth-*like* map:
  per frame, the disparity is min-max normalised to [0, 1] and flipped, `RELATIVE_RANGE[0] +
  (1 - d) * span`, so that larger = farther and no pixel hits 0 (= invalid). It is monotone in
  depth, not linear in it; the feature is flagged `is_metric: False` so that downstream
  normalisation uses per-frame min-max rather than a metric range.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from unilact.atomic import write_json_atomic
from unilact.data.episode import Episode, EpisodeSource
from unilact.data.lerobot import PARTIAL_MARKER
from unilact.data.lerobot_writer import Features, LeRobotWriter
from unilact.data.sources import open_dataset
from unilact.errors import ConfigError

log = logging.getLogger(__name__)

RELATIVE_RANGE = (0.1, 1.1)  # where relative depth-like values are stored ("metres" only by unit)
MAX_STORABLE_M = 65.535  # uint16 millimetres
# Keys the writer sets itself; a source episode's copies would overwrite them in meta/episodes.
_RESERVED_META = {"episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index", "slot", "stats"}
_RESERVED_META |= {"instruction", "task_name", "role"}
_RESERVED_EXTRA = {"collect", "summary"}  # would make the output pass for a `unilact collect` run


# ---------------------------------------------------------------- model


def load_depth_model(model_dir: str | Path, device: str = "cpu"):
    """-> (model, image_processor) of a local depth-estimation checkpoint, in eval mode, frozen."""
    from transformers import AutoConfig, AutoImageProcessor, AutoModelForDepthEstimation

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ConfigError(f"{model_dir}: no such model directory (a local Depth-Anything-V2 checkpoint)")
    if not (model_dir / "config.json").is_file():
        raise ConfigError(f"{model_dir}: no config.json; not a transformers checkpoint directory")
    try:
        config = AutoConfig.from_pretrained(model_dir, local_files_only=True)
        model = AutoModelForDepthEstimation.from_pretrained(model_dir, local_files_only=True)
    except (ValueError, KeyError) as e:  # transformers' "Unrecognized configuration class ..." and kin
        raise ConfigError(f"{model_dir}: not a depth-estimation model ({_first_line(e)})") from None
    except OSError as e:  # missing or unreadable weights
        raise ConfigError(f"{model_dir}: cannot load the model weights ({_first_line(e)})") from None
    try:
        processor = AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{model_dir}: cannot load the image processor ({_first_line(e)})") from None
    if config.model_type != "depth_anything":
        kind = "metric" if _is_metric(model) else "relative inverse depth"
        log.warning("%s: a %r model, not Depth-Anything; treating its output as %s", model_dir, config.model_type, kind)
    model = model.to(device=device, dtype=torch.float32).eval()
    model.requires_grad_(False)
    return model, processor


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _is_metric(model) -> bool:
    return getattr(model.config, "depth_estimation_type", "relative") == "metric"


def depth_info(model) -> dict:
    """The `info` of the depth feature a model's predictions are stored under."""
    if _is_metric(model):
        max_depth = float(getattr(model.config, "max_depth", None) or MAX_STORABLE_M)
        return {"is_metric": True, "source": "depth-anything-v2 (metric)", "max_depth_m": max_depth}
    return {"is_metric": False, "source": "depth-anything-v2 (relative)", "value_range": list(RELATIVE_RANGE)}


# ---------------------------------------------------------------- prediction


def relative_to_depth(disparity: torch.Tensor) -> torch.Tensor:
    """(B, H, W) relative inverse depth -> depth-like values in RELATIVE_RANGE, larger = farther."""
    flat = disparity.flatten(1)
    lo, hi = flat.min(1).values[:, None, None], flat.max(1).values[:, None, None]
    span = hi - lo
    # A flat prediction carries no ordering: put the whole frame at the far end.
    d = torch.where(span > 0, (disparity - lo) / span.clamp_min(torch.finfo(disparity.dtype).tiny), 0.0)
    near, far = RELATIVE_RANGE
    return near + (1.0 - d) * (far - near)


@torch.inference_mode()
def predict_depth(model, processor, rgb: np.ndarray, raw: bool = False) -> np.ndarray:
    """(B, H, W, 3) uint8 -> (B, H, W) float32 depth (metres, or relative depth-like; see module doc).

    `raw=True` returns the model's output upsampled to H x W, unconverted.
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (B, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    device = next(model.parameters()).device
    pixels = processor(images=list(rgb), return_tensors="pt")["pixel_values"]  # (B, 3, h', w')
    pred = model(pixel_values=pixels.to(device, torch.float32)).predicted_depth  # (B, h', w')
    pred = F.interpolate(pred[:, None], size=rgb.shape[1:3], mode="bicubic", align_corners=False)[:, 0]
    if not raw:
        # Bicubic can overshoot below 0, which would read as invalid depth.
        pred = pred.clamp_min(0.0) if _is_metric(model) else relative_to_depth(pred)
    return pred.float().cpu().numpy()


def predict_episode_depth(model, processor, rgb: np.ndarray, batch_size: int, bar=None) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, H, W) float32, in chunks of `batch_size` frames."""
    chunks = []
    for start in range(0, len(rgb), batch_size):
        chunks.append(predict_depth(model, processor, rgb[start : start + batch_size]))
        if bar is not None:
            bar.update(len(chunks[-1]))
    return np.concatenate(chunks)


# ---------------------------------------------------------------- dataset


def default_out(dataset: str | Path) -> Path:
    """`<dataset>-depth`, beside the source."""
    src = Path(dataset)
    return src.with_name(f"{src.name}-depth")


def _check_out(out: Path, source: Path) -> None:
    """Refuse anything but a missing or empty folder; writes nothing."""
    if out.exists() and out.resolve() == source.resolve():
        raise ConfigError(f"{out}: is the source dataset; choose another --out")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"{out}: exists and is not empty; nothing was written (choose another --out or delete it)")


def _start_out(out: Path, source: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / PARTIAL_MARKER, {"depth_fill": str(source), "started": time.time()})


def _features(src: EpisodeSource, first: Episode, info: dict) -> Features:
    rgb_key = getattr(src, "rgb_key", None) or "observation.images.image"
    camera = rgb_key.removeprefix("observation.images.")
    # Keep PNG frames lossless; a video source stays video (CRF 0: only RGB<->YUV rounding).
    rgb_format = "image" if _attr_dict(src, "features").get(rgb_key, {}).get("dtype") == "image" else "video"
    _, h, w, _ = first.rgb.shape
    state_dim = 0 if first.states is None else first.states.shape[1]
    action_dim = 0 if first.actions is None else first.actions.shape[1]
    return Features(
        camera,
        h,
        w,
        state_dim,
        action_dim,
        src.fps,
        rgb_format,
        depth=True,
        success=first.success is not None,
        depth_info=info,
    )


def _attr_dict(src: EpisodeSource, name: str) -> dict:
    """A LeRobot reader's `info` / `features` / `extra`; {} for readers without them."""
    value = getattr(src, name, None)
    return value if isinstance(value, dict) else {}


def _episode_meta(ep: Episode) -> dict:
    keep = {k: v for k, v in ep.meta.items() if k not in _RESERVED_META}
    return {**keep, "source_episode": ep.index}


def fill_depth(
    dataset: str | Path,
    model_dir: str | Path,
    out: str | Path | None = None,
    batch_size: int = 16,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Write a copy of `dataset` with predicted depth to `out` (default `<dataset>-depth`) -> summary."""
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    source = Path(dataset)
    out = default_out(source) if out is None else Path(out)
    src = open_dataset(source)
    if len(src) == 0:
        raise ConfigError(f"{source}: has no episodes")
    if getattr(src, "depth_key", None):
        log.info("%s already has depth (%s); it is replaced by the prediction", source, src.depth_key)
    # Out is checked before loading the model so that a bad --out fails fast, and created after it
    # so that a bad --model leaves nothing behind.
    _check_out(out, source)
    model, processor = load_depth_model(model_dir, device)
    info = depth_info(model)
    _start_out(out, source)

    start, frames, writer = time.perf_counter(), 0, None
    bar = tqdm(total=src.num_frames, desc="depth", unit="frame", disable=not progress, dynamic_ncols=True)
    try:
        for i in range(len(src)):
            ep = src.episode(i)
            if writer is None:
                features = _features(src, ep, info)
                # Metric: keep bicubic overshoot past max_depth, lose only what uint16 mm cannot hold.
                # Relative: any bound above RELATIVE_RANGE (float32 1.1 is a hair above 1.1).
                writer = LeRobotWriter(out, features, crf=0, depth_max_m=MAX_STORABLE_M if info["is_metric"] else 10.0)
            ep.depth = predict_episode_depth(model, processor, ep.rgb, batch_size, bar)
            writer.write_episode(i, ep, _episode_meta(ep))
            frames += len(ep)
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    summary = {
        "out": str(out),
        "episodes": len(src),
        "frames": frames,
        "seconds": round(seconds, 2),
        "frames_per_s": round(frames / seconds, 1) if seconds > 0 else None,
        "is_metric": info["is_metric"],
    }
    extra = {k: v for k, v in _attr_dict(src, "extra").items() if k not in _RESERVED_EXTRA}
    extra["depth_fill"] = {
        "source_dataset": str(source),
        "source_format": src.format,
        "model": str(model_dir),
        "model_type": model.config.model_type,
        "depth": info,
        "batch_size": batch_size,
    }
    extra["summary"] = summary
    robot_type = _attr_dict(src, "info").get("robot_type") or "unknown"
    writer.finalize(robot_type=robot_type, extra_meta=extra)
    log.info("%s: %d episodes, %d frames with depth (%s frames/s)", out, len(src), frames, summary["frames_per_s"])
    return summary
