"""UniLARN, the latent action model of stage 1 (docs/design.md, "The paper's equations in the code").

    z~m = IDM_m(o_t^m, o_{t+H}^m)                  (B, N, D) continuous, m in {rgb, depth}
    z^m = VQ(z~m; C^s)                              one codebook shared by RGB and depth
    z^u = VQ(W_f [C^s[z^r]; C^s[z^d]]; C^u)         per-token fusion, then the unified codebook
    ô^m_{t+H} = FDM_m(o_t^m, z^u)                   reconstruction loss per modality

The ablation modes change only which codebooks exist and what conditions the decoders:
`unified` fuses the continuous latents (no modality-specific codes), `rgb` / `depth` are a single
LAM, `rgb+depth` two independent LAMs with their own codebooks.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from vector_quantize_pytorch import FSQ, VectorQuantize

from unilact.errors import UnilactError
from unilact.models.blocks import Transformer, init_weights
from unilact.models.encoders import PatchEmbed, build_encoder

CHANNELS = {"rgb": 3, "depth": 1}


def _freeze_keys(module: nn.Module) -> set[str]:
    return {f"{name}." for name, m in module.named_modules(remove_duplicate=False) if getattr(m, "frozen", False)}


class IDM(nn.Module):
    """Inverse dynamics: (o_t, o_{t+H}) -> N continuous latent tokens (B, N, code_dim)."""

    def __init__(self, cfg, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder
        self.proj_in = nn.Linear(self.encoder.out_dim, cfg.width)
        self.queries = nn.Parameter(torch.randn(1, cfg.queries, cfg.width) * 0.02)
        self.frame = nn.Parameter(torch.randn(2, 1, cfg.width) * 0.02)  # which of the two frames
        self.transformer = Transformer(cfg.width, cfg.idm_depth, cfg.heads)
        self.proj_out = nn.Linear(cfg.width, cfg.code_dim)

    def forward(self, o_t: torch.Tensor, o_h: torch.Tensor, feats: torch.Tensor | None = None) -> torch.Tensor:
        """feats: the frozen encoder's (2B, L, F) outputs for [o_t; o_h], precomputed (then the
        encoder is not run)."""
        b = len(o_t)
        if feats is None:
            feats = self.encoder(torch.cat([o_t, o_h]))
        feats = self.proj_in(feats.to(self.proj_in.weight.dtype))  # (2B, L, W)
        f_t, f_h = feats[:b] + self.frame[0], feats[b:] + self.frame[1]
        x = torch.cat([self.queries.expand(b, -1, -1), f_t, f_h], dim=1)  # (B, N + 2L, W)
        n = self.queries.shape[1]
        return self.proj_out(self.transformer(x)[:, :n])  # (B, N, D)


class FDM(nn.Module):
    """Forward dynamics: (o_t, latent tokens) -> ô_{t+H} = o_t + Δ, at the model's image size.

    Latents enter as extra tokens beside the patches of o_t (the official code instead adds one
    projected vector to every patch); the output layer starts at zero, so an untrained FDM copies
    o_t and any improvement over that baseline comes from the latent."""

    def __init__(self, cfg, modality: str):
        super().__init__()
        self.size, self.patch, self.chans = cfg.image_size, cfg.fdm_patch, CHANNELS[modality]
        self.embed = PatchEmbed(cfg.image_size, cfg.fdm_patch, self.chans, cfg.fdm_width)
        self.latent_in = nn.Linear(cfg.code_dim, cfg.fdm_width)
        self.latent_pos = nn.Parameter(torch.randn(1, cfg.queries, cfg.fdm_width) * 0.02)
        self.transformer = Transformer(cfg.fdm_width, cfg.fdm_depth, cfg.fdm_heads)
        self.head = nn.Linear(cfg.fdm_width, cfg.fdm_patch**2 * self.chans)

    def forward(self, o_t: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        o_t = resize(o_t, self.size)
        n = latents.shape[1]
        x = torch.cat([self.latent_in(latents) + self.latent_pos[:, :n], self.embed((o_t - 0.5) / 0.5)], dim=1)
        delta = self.head(self.transformer(x)[:, n:])  # (B, L, p*p*C)
        g, p = self.size // self.patch, self.patch
        delta = (
            delta.view(-1, g, g, p, p, self.chans)
            .permute(0, 5, 1, 3, 2, 4)
            .reshape(-1, self.chans, self.size, self.size)
        )
        return o_t + delta


def resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size:
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)


RGB_ONLY_DIVERSITY = 0.003  # measured in docs/stage1.md


def diversity_weight(cfg) -> float:
    """lam.vq_diversity, or by mode when unset: on where RGB alone feeds a codebook (`rgb`,
    `rgb+depth`), whose usage collapsed without it; off for `depth`, `unified`, `unilarn`, which
    kept >= 50% usage without it (and `unilarn` lost usage with it)."""
    if cfg.vq_diversity is not None:
        return cfg.vq_diversity
    return RGB_ONLY_DIVERSITY if cfg.mode in ("rgb", "rgb+depth") else 0.0


class FSQCodebook(nn.Module):
    """Finite scalar quantisation (vector-quantize-pytorch's FSQ) behind VectorQuantize's calls:
    (B, N, D) -> (quantised (B, N, D), indices (B, N), zero loss); `get_codes_from_indices`.

    z~ is first standardised per dimension over the batch (BatchNorm without affine; running
    statistics at eval): an untrained IDM's outputs share one offset and differ by little, and
    FSQ's fixed grid would round them all to one code, which no gradient then separates."""

    def __init__(self, dim: int, levels: list[int]):
        super().__init__()
        self.norm = nn.BatchNorm1d(dim, affine=False)
        self.fsq = FSQ(levels=list(levels), dim=dim)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, idx = self.fsq(self.norm(z.flatten(0, 1)).view_as(z))
        return q, idx.long(), torch.zeros(1, device=z.device)

    def get_codes_from_indices(self, idx: torch.Tensor) -> torch.Tensor:
        return self.fsq.indices_to_codes(idx.long())


def _vq(cfg, codebook_size: int, distributed: bool) -> VectorQuantize | FSQCodebook:
    """The quantiser of a codebook of `codebook_size` codes (`lam.quantiser`)."""
    if cfg.quantiser == "fsq":
        return FSQCodebook(cfg.code_dim, cfg.fsq_levels)
    return VectorQuantize(
        dim=cfg.code_dim,
        codebook_size=codebook_size,
        codebook_dim=cfg.vq_lookup_dim or None,
        codebook_diversity_loss_weight=diversity_weight(cfg),
        decay=cfg.vq_decay,
        ema_update=cfg.vq_ema,
        learnable_codebook=not cfg.vq_ema,
        commitment_weight=cfg.commitment,
        kmeans_init=cfg.vq_kmeans_init,
        kmeans_iters=10,
        dead_code_threshold_ratio=cfg.vq_dead_code_ratio,
        use_cosine_sim=cfg.vq_cosine,
        rotation_trick=cfg.vq_estimator == "rotation",  # the library's default is True; the paper's is STE
        sync_codebook=distributed,  # all-reduce usage so every rank restarts the same codes
    )


def pair_inputs(batch: dict, modalities) -> tuple[dict, dict]:
    """A batch of stage-1 pair windows (`data.windows.PairWindows`) -> UniLARN's inputs
    ({m: o_t}, {m: o_{t+H}}) for `modalities`, images float in [0, 1]."""
    o_t, o_h = {}, {}
    if "rgb" in modalities:
        rgb = batch["rgb"].float() / 255.0  # (B, 2, 3, S, S)
        o_t["rgb"], o_h["rgb"] = rgb[:, 0], rgb[:, 1]
    if "depth" in modalities:
        if "depth" not in batch:
            raise UnilactError("this LAM mode needs depth, and the dataset's cache has none (see `unilact depth`)")
        o_t["depth"], o_h["depth"] = batch["depth"][:, 0], batch["depth"][:, 1]
    return o_t, o_h


CHANGED = 0.02  # a pixel changes between o_t and o_{t+H} when a channel moves by more than this


def changed_mask(o_t: torch.Tensor, o_h: torch.Tensor) -> torch.Tensor:
    """(B, C, S, S) frames -> (B, 1, S, S) float: 1 where any channel moves by more than CHANGED."""
    return ((o_h - o_t).abs() > CHANGED).any(dim=1, keepdim=True).float()


def recon_loss(pred: torch.Tensor, target: torch.Tensor, o_t: torch.Tensor, changed_weight: float) -> torch.Tensor:
    """MSE with the pixels that change between o_t and o_{t+H} weighted 1 + changed_weight (the rest
    1), normalised by the total weight: the arm is a few percent of a frame, and a plain MSE is
    dominated by the background that the decoder copies from o_t."""
    w = 1.0 + changed_weight * changed_mask(o_t, target)
    return (((pred - target) ** 2).mean(dim=1, keepdim=True) * w).sum() / w.sum()


class UniLARN(nn.Module):
    """The stage-1 model in any of its modes; `forward` returns losses, reconstructions and codes."""

    def __init__(self, cfg, distributed: bool = False, unloaded_ok: bool = False):
        super().__init__()
        self.cfg = cfg
        self.modalities = cfg.modalities
        # A frozen pretrained encoder is shared by RGB and depth (depth replicated to 3 channels), as
        # in the official code; a from-scratch ViT is one per modality (1 input channel for depth).
        shared = build_encoder(cfg, 3, unloaded_ok) if cfg.encoder == "mae" else None
        self.idm = nn.ModuleDict(
            {m: IDM(cfg, shared or build_encoder(cfg, CHANNELS[m], unloaded_ok)) for m in self.modalities}
        )
        self.fdm = nn.ModuleDict({m: FDM(cfg, m) for m in self.modalities})
        for module in (*self.idm.values(), *self.fdm.values()):  # leave pretrained encoders as loaded
            for child in module.children():
                if not getattr(child, "frozen", False):
                    child.apply(init_weights)
        for fdm in self.fdm.values():  # start as the copy-o_t baseline (see FDM)
            nn.init.zeros_(fdm.head.weight)
            nn.init.zeros_(fdm.head.bias)
        if cfg.mode in ("unilarn", "rgb", "depth"):
            self.shared_codebook = _vq(cfg, cfg.codebook_size, distributed)
        if cfg.mode == "rgb+depth":
            self.codebooks = nn.ModuleDict({m: _vq(cfg, cfg.codebook_size, distributed) for m in self.modalities})
        if cfg.mode in ("unilarn", "unified"):
            self.fuse = nn.Linear(2 * cfg.code_dim, cfg.code_dim)  # W_f
            self.unified_codebook = _vq(cfg, cfg.unified_codebook_size, distributed)

    @property
    def code_names(self) -> tuple[str, ...]:
        """Which latent codes this mode produces (and `unilact label` stores)."""
        return {
            "unilarn": ("rgb", "depth", "unified"),
            "unified": ("unified",),
            "rgb": ("rgb",),
            "depth": ("depth",),
            "rgb+depth": ("rgb", "depth"),
        }[self.cfg.mode]

    def quantise(self, o_t: dict, o_h: dict, feats: dict | None = None) -> tuple[dict, dict, torch.Tensor]:
        """-> (decoder conditioning per modality (B, N, D), code indices per name (B, N), VQ loss).
        feats: {modality: (2B, L, F)} precomputed frozen-encoder outputs of [o_t; o_h], if any."""
        feats = feats or {}
        z = {m: self.idm[m](o_t[m], o_h[m], feats.get(m)) for m in self.modalities}  # (B, N, D) each
        mode, n = self.cfg.mode, self.cfg.queries
        codes, cond = {}, {}
        vq_loss = torch.zeros((), device=next(iter(z.values())).device)
        if mode in ("unilarn", "rgb", "depth"):
            # One call for both modalities, so the shared codebook sees one EMA update per step.
            q, idx, loss = self.shared_codebook(torch.cat([z[m] for m in self.modalities], dim=1))
            vq_loss = vq_loss + loss.sum()
            for k, m in enumerate(self.modalities):
                codes[m] = idx[:, k * n : (k + 1) * n]
                cond[m] = q[:, k * n : (k + 1) * n]
        elif mode == "rgb+depth":
            for m in self.modalities:
                cond[m], codes[m], loss = self.codebooks[m](z[m])
                vq_loss = vq_loss + loss.sum()
        if mode in ("unilarn", "unified"):
            parts = [cond[m] for m in self.modalities] if mode == "unilarn" else [z[m] for m in self.modalities]
            q_u, codes["unified"], loss = self.unified_codebook(self.fuse(torch.cat(parts, dim=-1)))
            vq_loss = vq_loss + loss.sum()
            cond = {m: q_u for m in self.modalities}
        return cond, codes, vq_loss

    def forward(self, o_t: dict, o_h: dict, feats: dict | None = None) -> dict:
        """o_t / o_h: {modality: (B, C, S, S) in [0, 1]} -> losses, reconstructions, codes."""
        cond, codes, vq_loss = self.quantise(o_t, o_h, feats)
        out = {"codes": codes, "vq_loss": vq_loss, "recon": {}, "mse": {}}
        loss = vq_loss
        for m in self.modalities:
            pred = self.fdm[m](o_t[m], cond[m])
            target = resize(o_h[m], self.cfg.image_size)
            out["recon"][m] = pred
            out["mse"][m] = F.mse_loss(pred, target)
            loss = loss + (
                recon_loss(pred, target, resize(o_t[m], self.cfg.image_size), self.cfg.changed_weight)
                if self.cfg.changed_weight
                else out["mse"][m]
            )
        out["loss"] = loss
        return out

    @torch.no_grad()
    def encode(self, o_t: dict, o_h: dict) -> dict:
        """Code indices {name: (B, N)} for labelling; no codebook updates (eval mode)."""
        return self.quantise(o_t, o_h)[1]

    def trainable_state_dict(self) -> dict:
        """State dict without frozen encoders (they are reloaded from their own directory)."""
        skip = _freeze_keys(self)
        return {k: v for k, v in self.state_dict().items() if not any(k.startswith(s) for s in skip)}
