"""The inference API: a trained policy acting from one RGB frame and an instruction.

    policy = Policy.from_pretrained("runs/finetune")
    policy.reset()                                   # at the start of every episode
    chunk = policy.act(rgb, "open the drawer")       # rgb (H, W, 3) uint8 -> (k, action_dim)
    chunks = policy.act(rgbs, instructions)          # (B, H, W, 3), list of B strings -> (B, k, action_dim)

Frames are resized exactly as the training cache resized them. `decode=True` (the default when the
policy has latents) decodes the N latent tokens greedily with a KV cache before reading the action
queries; `decode=False` skips them (the action queries were trained to act without them too).
Depth is never needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from unilact.data.cache import resize_rgb
from unilact.data.camera import training_camera
from unilact.errors import UnilactError


def policy_camera(meta: dict) -> dict | None:
    """The camera of a policy's training frames: its config.json's `camera`, or for a policy trained
    before it was recorded, that of its dataset when still there (`training_camera`); else None."""
    if meta.get("camera"):
        return meta["camera"]
    return training_camera(meta["dataset"]) if meta.get("dataset") else None


class Policy:
    def __init__(
        self,
        model,
        meta: dict,
        device: str | torch.device = "cpu",
        decode: bool | None = None,
        run: str | Path | None = None,
    ):
        self.model = model.to(device).eval()
        self.meta, self.device = meta, torch.device(device)
        self.run = Path(run).resolve() if run is not None else None  # the run directory it was loaded from
        self.resolution = int(meta["resolution"])  # of the training cache: every frame is resized to it
        self.camera = policy_camera(meta)  # {"name", "resolution"} its training frames were rendered from
        self.decode = (model.latent is not None) if decode is None else decode
        self.chunk, self.action_dim = model.chunk, model.action_dim

    @classmethod
    def from_pretrained(cls, run: str | Path, device: str = "cpu", decode: bool | None = None) -> Policy:
        from unilact.train.stage2 import load_policy

        model, meta = load_policy(run, device)
        return cls(model, meta, device, decode, run)

    def reset(self) -> None:
        """Start of an episode. The policy keeps no state between calls (each act re-plans from
        the current frame), so this only exists for loops that expect it."""

    @torch.no_grad()
    def act(self, rgb: np.ndarray, instruction: str | list[str], decode: bool | None = None) -> np.ndarray:
        single = rgb.ndim == 3
        frames = rgb[None] if single else rgb
        texts = [instruction] * len(frames) if isinstance(instruction, str) else list(instruction)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise UnilactError(f"act: rgb must be (H, W, 3) or (B, H, W, 3) uint8, got {frames.dtype} {frames.shape}")
        if len(texts) != len(frames):
            raise UnilactError(f"act: {len(frames)} frames but {len(texts)} instructions")
        x = torch.from_numpy(np.ascontiguousarray(resize_rgb(frames, self.resolution).transpose(0, 3, 1, 2)))
        out = self.model.generate(x.to(self.device), texts, decode=self.decode if decode is None else decode)
        actions = self.model.actions(out).float().cpu().numpy()  # (B, k, A)
        return actions[0] if single else actions
