"""Latent labels of a LeRobot training batch, for the plugin's stage-3 latent loss (docs/lerobot.md).

`unilact finetune` reads the LAM's labels from the cache (`unilact label` ran the LAM once over
every (o_t, o_{t+H})). Inside `lerobot-train` there is no cache: the plugin asks LeRobot for every
observation at t and t+H (`observation_delta_indices` [0, H]) and `BatchLabeller` runs the same
frozen LAM on each pair as the batch arrives, with the cache's resizing and depth normalisation,
so a frame gets the label `unilact label` would give it. Nothing here imports LeRobot.

    LeRobot key                      shape, dtype                      LAM input
    observation.images.<cam>         (B, 2, 3, H, W) float in [0, 1]   rgb o_t, o_{t+H} (B, 3, S, S) in [0, 1]
    observation.images.<cam>_depth   (B, 2, 1, H, W) int16 mm, 0 = invalid   depth (B, 1, S, S) in [0, 1]
    <key>_is_pad                     (B, 2) bool                       no label where t+H is past the episode
"""

from __future__ import annotations

import numpy as np
import torch

from unilact.config import DataConfig
from unilact.data import depth as depth_norm
from unilact.data.cache import resize_nearest, resize_rgb
from unilact.data.media import mm_to_depth
from unilact.errors import ConfigError
from unilact.lerobot_batch import frames_uint8
from unilact.train.stage1 import label_offset, load_lam

PAIR = 2  # frames per observation key in a labelled batch: [o_t, o_{t+H}]


class BatchLabeller:
    """The frozen LAM of `lam_run` as a labeller of LeRobot batches.

    labeller = BatchLabeller("runs/lam")
    h = labeller.offset(fps)                            # H in frames: observation_delta_indices [0, h]
    labels, valid = labeller(batch, image_key, depth_key)   # {code: (B, N) long}, (B,) bool
    """

    def __init__(self, lam_run, device: str | torch.device = "cpu"):
        self.model, self.meta = load_lam(lam_run, device)
        self.run = lam_run
        self.data = DataConfig(**self.meta["data"])
        self.device = torch.device(device)

    def to(self, device: str | torch.device) -> BatchLabeller:
        self.device = torch.device(device)
        self.model.to(self.device)
        return self

    @property
    def needs_depth(self) -> bool:
        return "depth" in self.model.modalities

    @property
    def code_names(self) -> tuple[str, ...]:
        return self.model.code_names

    def offset(self, fps: float) -> int:
        """H in frames for a dataset recorded at `fps` (`train.stage1.label_offset`)."""
        return label_offset(self.meta, fps)

    def depth_mode(self, metric: bool) -> str:
        """The cache's normalisation: the LAM's `data.depth_norm` for this dataset (`depth.resolve_mode`)."""
        return depth_norm.resolve_mode(self.data.depth_norm, metric)

    @torch.no_grad()
    def __call__(
        self, batch: dict, image_key: str, depth_key: str | None = None, depth_metric: bool = True
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """-> ({code name: (B, N) long indices}, (B,) bool: which frames have a label). Frames whose
        t+H LeRobot padded (`<key>_is_pad`, past the episode's end) get -1, as in the cache."""
        o_t, o_h = {}, {}
        rgb = pair_of(batch, image_key)  # (B, 2, 3, H, W)
        s = self.data.resolution
        for dst, k in ((o_t, 0), (o_h, 1)):
            frames = resize_rgb(frames_uint8(rgb[:, k]), s)  # (B, S, S, 3) uint8, as the cache holds it
            dst["rgb"] = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div(255.0).to(self.device)
        valid = ~pad_of(batch, image_key)
        if self.needs_depth:
            if depth_key is None or depth_key not in batch:
                raise ConfigError(
                    f"the LAM {self.run} reads depth, and the batch has no depth feature {depth_key!r}; "
                    f"keys: {sorted(batch)}"
                )
            depth = pair_of(batch, depth_key)  # (B, 2, 1, H, W) millimetres
            mode = self.depth_mode(depth_metric)
            for dst, k in ((o_t, 0), (o_h, 1)):
                dst["depth"] = self.depth_input(depth[:, k, 0], mode).to(self.device)
            valid &= ~pad_of(batch, depth_key)
        codes = self.model.encode(o_t, o_h)
        valid = valid.to(self.device)
        labels = {c: torch.where(valid[:, None], z.long(), torch.full_like(z.long(), -1)) for c, z in codes.items()}
        return labels, valid

    def depth_input(self, depth_mm: torch.Tensor, mode: str) -> torch.Tensor:
        """(B, H, W) millimetres (LeRobot decodes the 16-bit PNG to int16) -> (B, 1, S, S) in [0, 1]:
        the cache's code (`depth.encode`, nearest resize) decoded with the LAM's invalid fill."""
        mm = (depth_mm.detach().to("cpu", torch.int32) % 65536).numpy().astype(np.uint16)  # int16 -> uint16
        d = self.data
        codes = resize_nearest(depth_norm.encode(mm_to_depth(mm), mode, d.depth_near, d.depth_far), d.resolution)
        return torch.from_numpy(depth_norm.decode(codes, d.depth_invalid_fill))[:, None]


def pair_of(batch: dict, key: str) -> torch.Tensor:
    """batch[key] as (B, 2, ...): LeRobot stacks the delta indices [0, H] on dim 1."""
    if key not in batch:
        raise ConfigError(f"the batch has no {key!r}; keys: {sorted(batch)}")
    x = batch[key]
    if x.ndim < 2 or x.shape[1] != PAIR:
        raise ConfigError(
            f"{key}: shape {tuple(x.shape)} has no (o_t, o_t+H) pair on dim 1; the latent loss needs "
            "observation_delta_indices [0, H] (UniLACTConfig sets them when latent_loss is on)"
        )
    return x


def pad_of(batch: dict, key: str) -> torch.Tensor:
    """(B,) bool: o_{t+H} of `key` is LeRobot's padding (t+H is past the episode)."""
    pad = batch.get(f"{key}_is_pad")
    b = len(batch[key])
    return torch.zeros(b, dtype=torch.bool) if pad is None else pad.reshape(b, -1)[:, -1].bool().cpu()
