"""Image encoders: (B, C, S, S) in [0, 1] -> patch features (B, L, F).

- `PatchViT`: a small ViT trained from scratch (the cpu preset).
- `MAEEncoder`: a frozen MAE ViT loaded with transformers from a local directory (the paper's
  MAE ViT-L/16). Depth is replicated to 3 channels for it, as the official code does.
- `ConvKeypoints`: a conv stem with a spatial softmax (the policy's cpu front end): one token per
  learned keypoint, so a few-pixel object keeps its exact position (docs/policy.md).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from unilact.errors import ConfigError
from unilact.models.blocks import Transformer

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    """Non-overlapping patches -> tokens with learned positions: (B, C, S, S) -> (B, L, width)."""

    def __init__(self, image_size: int, patch: int, in_chans: int, width: int):
        super().__init__()
        self.patch, self.grid = patch, image_size // patch
        self.proj = nn.Conv2d(in_chans, width, patch, stride=patch)
        self.pos = nn.Parameter(torch.randn(1, self.grid**2, width) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2) + self.pos


class PatchViT(nn.Module):
    """Small ViT encoder: patch tokens through a few transformer blocks (no CLS token)."""

    frozen = False

    def __init__(self, image_size: int, patch: int, in_chans: int, width: int, depth: int, heads: int):
        super().__init__()
        self.image_size, self.out_dim = image_size, width
        self.embed = PatchEmbed(image_size, patch, in_chans, width)
        self.num_tokens, self.has_cls = self.embed.grid**2, False
        self.transformer = Transformer(width, depth, heads)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        return self.transformer(self.embed((x - 0.5) / 0.5))  # (B, L, width)


class MAEEncoder(nn.Module):
    """Frozen transformers `ViTMAEModel` at mask ratio 0 with an identity 'shuffle', so the
    patch tokens stay in raster order: (B, C, S, S) -> (B, 1 + L, hidden) (CLS first)."""

    frozen = True

    def __init__(self, model, in_chans: int = 3):
        super().__init__()
        self.model = model.requires_grad_(False).eval()  # a transformers ViTMAEModel
        cfg = model.config
        self.image_size, self.out_dim, self.in_chans = cfg.image_size, cfg.hidden_size, in_chans
        self.num_patches = (cfg.image_size // cfg.patch_size) ** 2
        self.num_tokens, self.has_cls = 1 + self.num_patches, True
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def load(cls, model_dir: str | Path, in_chans: int = 3) -> MAEEncoder:
        from transformers import ViTMAEModel

        path = Path(model_dir)
        if not (path / "config.json").is_file():
            raise ConfigError(f"lam.mae_dir={str(path)!r}: no config.json there (a local ViTMAE checkpoint is needed)")
        return cls(ViTMAEModel.from_pretrained(path, local_files_only=True, mask_ratio=0.0), in_chans)

    @classmethod
    def vit_large_unloaded(cls, in_chans: int = 3) -> MAEEncoder:
        """MAE ViT-L/16 @ 224 with random weights: only to count parameters (`unilact info`)."""
        from transformers import ViTMAEConfig, ViTMAEModel

        config = ViTMAEConfig(
            hidden_size=1024,
            num_hidden_layers=24,
            num_attention_heads=16,
            intermediate_size=4096,
            image_size=224,
            patch_size=16,
            mask_ratio=0.0,
        )
        return cls(ViTMAEModel(config), in_chans)

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # frozen: never dropout
        return self

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] == 1:
            x = x.expand(-1, 3, -1, -1)
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        noise = torch.arange(self.num_patches, device=x.device, dtype=torch.float32).expand(len(x), -1)
        return self.model(pixel_values=x, noise=noise).last_hidden_state


class SpatialSoftmax(nn.Module):
    """(B, K, h, w) maps -> (B, K, 2) expected (x, y) in [-1, 1] under each map's softmax."""

    def __init__(self):
        super().__init__()
        self.log_temp = nn.Parameter(torch.zeros(()))  # learned sharpness, starts at temperature 1

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        b, k, h, w = maps.shape
        attn = (maps.flatten(2) / self.log_temp.exp()).softmax(-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        return torch.stack([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=-1)


class ConvKeypoints(nn.Module):
    """Conv stem + spatial softmax: (B, 3, S, S) in [0, 1] -> (B, K + 1, width) tokens.

    Token k is keypoint k's (x, y) through its own linear map (a keypoint's identity is which map it
    came from); the last token is the globally pooled feature map (what is in view, e.g. whether a
    drawer is open). Strides 2, 1, 2, 1: the keypoint maps are S/4 wide, so at 64 px a keypoint moves
    in 1/16 of the frame steps before the softmax interpolates between them. The first conv is
    `first_kernel` wide, the others 3."""

    frozen = False
    has_cls = False

    def __init__(self, image_size: int, channels: list[int], keypoints: int, width: int, first_kernel: int = 5):
        super().__init__()
        self.image_size, self.out_dim, self.num_tokens = image_size, width, keypoints + 1
        layers, c_in = [], 3
        for i, c in enumerate(channels):
            k, stride = (first_kernel, 2) if i == 0 else (3, 2 if i % 2 == 0 else 1)
            layers += [nn.Conv2d(c_in, c, k, stride=stride, padding=k // 2), nn.GroupNorm(min(8, c), c), nn.ReLU()]
            c_in = c
        self.stem = nn.Sequential(*layers)
        self.to_maps = nn.Conv2d(c_in, keypoints, 1)
        self.softmax = SpatialSoftmax()
        self.kp_proj = nn.Parameter(torch.randn(keypoints, 2, width) * 0.02)  # (K, 2, width)
        self.kp_bias = nn.Parameter(torch.zeros(keypoints, width))
        self.pool_proj = nn.Linear(c_in, width)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, S', S') in [0, 1] -> the stem's feature maps (B, C, S/4, S/4); to_maps of them are
        the keypoint maps' logits."""
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        return self.stem((x - 0.5) / 0.5)

    def forward(self, x: torch.Tensor, with_xy: bool = False):
        """-> tokens (B, K + 1, width) [, the raw keypoints (B, K, 2) with `with_xy`]."""
        f = self.features(x)  # (B, C, S/4, S/4)
        xy = self.softmax(self.to_maps(f))  # (B, K, 2)
        kp = torch.einsum("bkc,kcw->bkw", xy, self.kp_proj) + self.kp_bias  # (B, K, width)
        pooled = self.pool_proj(f.mean((2, 3)))[:, None]  # (B, 1, width)
        tokens = torch.cat([kp, pooled], dim=1)
        return (tokens, xy) if with_xy else tokens


def build_encoder(cfg, in_chans: int, unloaded_ok: bool = False) -> nn.Module:
    """The image encoder `cfg` (a LAMConfig-like object) asks for; `unloaded_ok` lets `unilact info`
    size the paper preset without weights."""
    if cfg.encoder == "mae":
        if cfg.mae_dir:
            return MAEEncoder.load(cfg.mae_dir, in_chans)
        if unloaded_ok:
            return MAEEncoder.vit_large_unloaded(in_chans)
        raise ConfigError("lam.encoder='mae' needs lam.mae_dir (a local ViTMAE checkpoint directory)")
    if cfg.encoder == "conv":  # the policy only (PolicyConfig allows it, LAMConfig does not)
        return ConvKeypoints(
            cfg.image_size, list(cfg.conv_channels), cfg.keypoints, cfg.enc_width, cfg.conv_first_kernel
        )
    return PatchViT(cfg.image_size, cfg.patch, in_chans, cfg.enc_width, cfg.enc_depth, cfg.enc_heads)
