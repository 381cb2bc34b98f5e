"""The UniLACT GPT policy of stages 2-3 (docs/design.md, "The paper's equations in the code").

One sample is the token sequence

    [ text (Lt) | o_t patches (V) | BOS_m  E(z_1) ... E(z_N) | action queries (k) ]
      prefix                        latent segment (N + 1)     stage 3 only

through a causal transformer. The output at BOS_m predicts z^m_1 and the output at E(z_i) predicts
z^m_{i+1}, for the target modality m the BOS asks for; the latent inputs are the LAM's unified
codes (or, for RGB-/depth-only LAMs, their own codes). Action queries read the sequence and give a
chunk of k actions through a 2-layer MLP and two heads (arm deltas, gripper logit); with
`policy.action_skip` the MLP also reads the prefix directly (a plain BC's route beside the
transformer's): its tokens flattened, or with `policy.skip_input=keypoints` the conv front end's raw
keypoint coordinates and the instruction token. A sample's
action queries can be blocked from the latent segment, which is how the policy also acts without
decoding latents; since no position embedding is global, leaving the latent segment out at
inference is exactly the blocked case.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from unilact.errors import ConfigError
from unilact.models.blocks import KVCache, Transformer, init_weights
from unilact.models.encoders import build_encoder
from unilact.models.text import TextEncoder

TARGET_CODE = {"u": "unified", "r": "rgb", "d": "depth"}
MULTI = "multi"  # the BOS of multi-task samples: every head scores every slot
# What maps the transformer to actions, for one embodiment (action size, chunk): the action queries,
# the skip route, the action MLP, the arm / gripper heads and the arm normalisation. Fine-tuning a
# policy pretrained with other actions leaves these at init (stage 2 never trains them).
ACTION_HEAD = ("action_queries", "skip_proj.", "action_mlp.", "arm_head.", "gripper_head.", "arm_mean", "arm_std")

# For each LAM mode: target modality -> the codes fed as the latent segment's inputs.
LATENT_INPUTS = {
    "unilarn": {"u": "unified", "r": "unified", "d": "unified"},
    "unified": {"u": "unified"},
    "rgb": {"r": "rgb"},
    "depth": {"d": "depth"},
    "rgb+depth": {"r": "rgb", "d": "depth"},
}


@dataclass
class LatentSpec:
    """What the stage-1 labels provide: LAM mode, N tokens, codebook size per code name."""

    mode: str
    queries: int
    sizes: dict[str, int]

    @classmethod
    def from_label_set(cls, info: dict) -> LatentSpec:
        shared, unified = info["codebook_size"], info["unified_codebook_size"]
        codes = [c.removeprefix("z_") for c in info["codes"]]
        return cls(info["mode"], info["queries"], {c: unified if c == "unified" else shared for c in codes})

    @property
    def available(self) -> list[str]:
        """Target modalities this LAM's labels can supervise, in u, r, d order."""
        return list(LATENT_INPUTS[self.mode])

    @property
    def primary(self) -> str:
        """The target decoded at inference (and `u` of the paper's losses): unified if it exists."""
        return self.available[0]

    def resolve(self, wanted: list[str], what: str) -> list[str]:
        """The requested targets this LAM supports; `u` stands for the primary latent when the LAM
        has no unified codes (an `rgb` LAM's `u` is its RGB codes)."""
        out = []
        for t in wanted:
            t = t if t in self.available or t != "u" else self.primary
            if t in self.available and t not in out:
                out.append(t)
        if wanted and not out:
            raise ConfigError(f"{what}={wanted}: a {self.mode!r} LAM only provides {self.available}")
        return out


def _visual_pool(tokens: torch.Tensor, side: int, has_cls: bool) -> torch.Tensor:
    """(B, [1 +] g*g, F) -> (B, side*side, F) by average pooling the patch grid (CLS dropped)."""
    if has_cls:
        tokens = tokens[:, 1:]
    b, n, f = tokens.shape
    g = int(round(n**0.5))
    grid = tokens.transpose(1, 2).reshape(b, f, g, g)
    return F.adaptive_avg_pool2d(grid, side).flatten(2).transpose(1, 2)


class UniLACT(nn.Module):
    """The GPT policy. `latent` is None for a policy without a latent segment (actions only)."""

    def __init__(
        self,
        cfg,
        latent: LatentSpec | None,
        action_dim: int,
        chunk: int,
        targets: list[str],
        text: TextEncoder | None = None,
        unloaded_ok: bool = False,
    ):
        super().__init__()
        self.cfg, self.latent, self.action_dim, self.chunk = cfg, latent, action_dim, chunk
        self.targets = list(targets)  # every target modality with a BOS and a head
        w = cfg.width
        self.text = text or TextEncoder.from_config(cfg, unloaded_ok)
        self.text_proj = nn.Linear(self.text.out_dim, w)
        self.text_pos = nn.Parameter(torch.zeros(1, cfg.text_tokens, w))
        self.image = build_encoder(cfg, 3, unloaded_ok)
        self.n_visual = cfg.visual_pool**2 if cfg.visual_pool else self.image.num_tokens
        self.visual_proj = nn.Linear(self.image.out_dim, w)
        self.visual_pos = nn.Parameter(torch.zeros(1, self.n_visual, w))
        if latent is not None:
            inputs = sorted({LATENT_INPUTS[latent.mode][t] for t in latent.available})
            self.code_embed = nn.ModuleDict({c: nn.Embedding(latent.sizes[c], w) for c in inputs})
            self.bos = nn.ParameterDict({t: nn.Parameter(torch.zeros(1, 1, w)) for t in [*self.targets, MULTI]})
            self.latent_pos = nn.Parameter(torch.zeros(1, latent.queries + 1, w))  # BOS, z_1 .. z_N
            self.heads = nn.ModuleDict({t: nn.Linear(w, latent.sizes[TARGET_CODE[t]]) for t in self.targets})
        self.action_queries = nn.Parameter(torch.zeros(1, chunk, w))
        self.gpt = Transformer(w, cfg.depth, cfg.heads, cfg.dropout)
        h = cfg.mlp_hidden
        # skip route: [mean text token (W) | V visual tokens (V W), or the K raw keypoints (2K) |
        # N code embeddings (N W)] -> (B, h), joined to each query; the codes part only with
        # action_context=codes (zeros when latents are hidden)
        self.plan_codes = cfg.action_context == "codes" and latent is not None
        n_view = 2 * cfg.keypoints if cfg.skip_input == "keypoints" else self.n_visual * w
        n_skip = w + n_view + (latent.queries * w if self.plan_codes else 0)
        self.skip_proj = nn.Linear(n_skip, h) if cfg.action_skip else None
        self.action_mlp = nn.Sequential(
            nn.Linear(w + (h if cfg.action_skip else 0), h), nn.GELU(), nn.Linear(h, h), nn.GELU()
        )
        self.gripper_dim = None if cfg.gripper_dim is None else cfg.gripper_dim % action_dim
        self.arm_head = nn.Linear(h, action_dim - (self.gripper_dim is not None))
        self.gripper_head = nn.Linear(h, 1) if self.gripper_dim is not None else None
        # arm-action normalisation (fit on the fine-tuning demos, saved with the model)
        self.register_buffer("arm_mean", torch.zeros(self.arm_head.out_features))
        self.register_buffer("arm_std", torch.ones(self.arm_head.out_features))
        for child in self.children():
            if not getattr(child, "frozen", False):
                child.apply(init_weights)
        for p in (self.text_pos, self.visual_pos, self.action_queries, *self._latent_params()):
            nn.init.normal_(p, std=0.02)
        # The action MLP and heads keep PyTorch's fan-in init: with GPT-2's N(0, 0.02) two stacked
        # small layers start ~1e-3 in scale and take hundreds of steps to reach unit-scale actions.
        for layer in (*self.action_mlp, self.arm_head, self.gripper_head, self.skip_proj):
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        if cfg.encoder == "conv" and cfg.conv_init == "fan_in":
            self._fan_in_front_end()

    def _fan_in_front_end(self) -> None:
        """The conv front end and visual projection at PyTorch's fan-in init, as a plain BC's conv
        stem starts (docs/policy.md: under GPT-2's N(0, 0.02) the keypoint maps start flat)."""
        for mod in self.image.modules():
            if isinstance(mod, (nn.Conv2d, nn.Linear)):
                mod.reset_parameters()
        bound = 1 / math.sqrt(2)  # nn.Linear(2, W)'s: fan-in 2
        nn.init.uniform_(self.image.kp_proj, -bound, bound)
        self.visual_proj.reset_parameters()

    def _latent_params(self):
        return [*self.bos.values(), self.latent_pos] if self.latent is not None else []

    # ---- the prefix: text + o_t

    def prefix(self, rgb: torch.Tensor, texts: list[str], feats: torch.Tensor | None = None):
        """rgb (B, 3, S, S) uint8, texts -> tokens (B, Lt + V, W), key-valid mask (B, Lt + V), and
        the raw keypoints (B, 2K) for the skip route with skip_input=keypoints (else None).
        feats: the frozen image encoder's (B, V', F) output for rgb, precomputed (then not run)."""
        words, text_mask = self.text(texts)  # (B, Lt, Dt), (B, Lt)
        if self.cfg.text_pool:  # one token: the mean over the instruction's tokens (a sentence embedding)
            words = (words * text_mask[..., None]).sum(1, keepdim=True) / text_mask.sum(1, keepdim=True)[..., None]
            text_mask = text_mask[:, :1]
        text = self.text_proj(words) + self.text_pos[:, : words.shape[1]]
        keep = text_mask.any(0)  # drop padding columns no sample uses (exact: they are never attended)
        if not keep.all():
            text, text_mask = text[:, keep], text_mask[:, keep]
        xy = None
        if self.cfg.skip_input == "keypoints":
            vis, xy = self.image(rgb.float() / 255.0, with_xy=True)  # (B, K + 1, F), (B, K, 2)
            xy = xy.flatten(1)
        else:
            vis = (
                self.image(rgb.float() / 255.0) if feats is None else feats.to(self.visual_proj.weight.dtype)
            )  # (B, V', F)
        if self.cfg.visual_pool:
            vis = _visual_pool(vis, self.cfg.visual_pool, self.image.has_cls)
        vis = self.visual_proj(vis) + self.visual_pos
        valid = torch.cat([text_mask, torch.ones(vis.shape[:2], dtype=torch.bool, device=vis.device)], dim=1)
        return torch.cat([text, vis], dim=1), valid, xy

    def skip(
        self, x: torch.Tensor, valid: torch.Tensor, xy: torch.Tensor | None = None, plan: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """Prefix tokens (B, Lt + V, W) [or, skip_input=keypoints, their text and the raw keypoints
        xy (B, 2K)] [+ the plan's code embeddings (B, N, W), action_context=codes; None = no plan,
        zeros] -> the action MLP's direct view of them (B, h), or None."""
        if self.skip_proj is None:
            return None
        n_text = x.shape[1] - self.n_visual
        m = valid[:, :n_text, None].to(x.dtype)
        text = (x[:, :n_text] * m).sum(1) / m.sum(1).clamp(min=1)  # (B, W)
        parts = [text, x[:, n_text:].flatten(1) if xy is None else xy]
        if self.plan_codes:
            parts.append(x.new_zeros(len(x), self.latent.queries * x.shape[-1]) if plan is None else plan.flatten(1))
        return F.gelu(self.skip_proj(torch.cat(parts, 1)))

    def plan(self, codes: torch.Tensor, code: str, hidden: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N) codes -> (B, N, W) embeddings for the skip route; rows of `hidden` (B,) zeroed."""
        e = self.code_embed[code](codes)
        return e if hidden is None else e * (~hidden).to(e.dtype)[:, None, None]

    def latent_tokens(self, bos: str, codes: torch.Tensor | None, code: str) -> torch.Tensor:
        """[BOS_bos, E(codes_1..codes_n)] + slot positions: (B, 1 + n, W); codes (B, n) of `code`."""
        b = 1 if codes is None else len(codes)
        x = self.bos[bos].expand(b, -1, -1)
        if codes is not None and codes.shape[1]:
            x = torch.cat([x, self.code_embed[code](codes)], dim=1)
        return x + self.latent_pos[:, : x.shape[1]]

    def start_token(self, target: str) -> str:
        """The BOS a sample asking for `target` starts with. A multi-task model was pretrained with
        its MULTI token only, so it uses that one everywhere (held-out accuracy, fine-tuning,
        decoding); the per-target tokens would be untrained there."""
        return MULTI if self.cfg.task == MULTI else target

    def input_code(self, target: str) -> str:
        mode = self.latent.mode
        return LATENT_INPUTS[mode][target if target in LATENT_INPUTS[mode] else self.latent.primary]

    # ---- training forward

    def forward(
        self,
        rgb,
        texts,
        target: str | None,
        codes_in: torch.Tensor | None,
        with_actions: bool,
        block_latents: torch.Tensor | None = None,
        feats: torch.Tensor | None = None,
        plan_source: str | None = None,
    ) -> dict:
        """One pass over a batch.

        target: the target modality to score (its head; BOS from `start_token`), or MULTI (every
            head), None = no latent segment at all.
        codes_in: (B, N) input codes (teacher forcing); with actions all N are fed, else N - 1.
        block_latents: (B,) bool, action queries of these samples cannot see the latent segment.
        feats: precomputed frozen-encoder features of rgb (see `prefix`).
        plan_source: the codes the skip route reads with action_context=codes, instead of
            policy.plan_source: `labels` feeds codes_in whatever the policy trained on (the
            oracle-plan diagnostic).
        -> logits {target: (B, N, K)}, arm (B, k, n_arm) normalised, gripper (B, k) logits."""
        x, valid, xy = self.prefix(rgb, texts, feats)
        b, n_prefix = x.shape[:2]
        plan_source = plan_source or self.cfg.plan_source
        if target is None and with_actions and self.queries_alone:
            return self.action_out(self.queries_only(b), self.skip(x, valid, xy))
        parts, n_lat, plan = [x], 0, None
        if target is not None:
            n = self.latent.queries
            fed = codes_in if with_actions else codes_in[:, : n - 1]
            code = self.input_code(self.targets[0] if target == MULTI else target)
            if with_actions and self.plan_codes and plan_source == "labels":
                plan = self.plan(codes_in, code, block_latents)
            lat = self.latent_tokens(self.start_token(target), fed, code)
            parts.append(lat)
            n_lat = lat.shape[1]
        if with_actions:
            parts.append(self.action_queries.expand(b, -1, -1))
        x_prefix, x = x, torch.cat(parts, dim=1)
        t = x.shape[1]
        mask = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()[None, None]  # (1, 1, T, T) causal
        keys = torch.cat([valid, torch.ones(b, t - n_prefix, dtype=torch.bool, device=x.device)], dim=1)
        mask = mask & keys[:, None, None, :]
        if with_actions:
            rows = torch.zeros(t, dtype=torch.bool, device=x.device)
            rows[n_prefix + n_lat :] = True
            if self.cfg.action_context != "all":  # queries see the latent segment (latents) or nothing (codes)
                cols = torch.zeros(t, dtype=torch.bool, device=x.device)
                cols[: n_prefix + (n_lat if self.cfg.action_context == "codes" else 0)] = True
                mask = mask & ~(rows[:, None] & cols[None, :])
            if n_lat and block_latents is not None:
                cols = torch.zeros(t, dtype=torch.bool, device=x.device)
                cols[n_prefix : n_prefix + n_lat] = True
                hide = rows[:, None] & cols[None, :] & block_latents.view(b, 1, 1, 1)  # (B, 1, T, T)
                mask = mask & ~hide
        h = self.gpt(x, mask=mask)
        out = {}
        if target is not None:
            slots = h[:, n_prefix : n_prefix + self.latent.queries]  # outputs at BOS, z_1 .. z_{N-1}
            heads = self.targets if target == MULTI else [target]
            out["logits"] = {m: self.heads[m](slots) for m in heads}
        if with_actions:
            if self.plan_codes and target is not None and plan_source == "predicted":
                # the codes the GPT itself predicts at each slot (teacher-forced), as at inference
                m = self.targets[0] if target == MULTI else target
                plan = self.plan(out["logits"][m].argmax(-1), code, block_latents)
            out.update(self.action_out(h[:, -self.chunk :], self.skip(x_prefix, valid, xy, plan)))
        return out

    @property
    def queries_alone(self) -> bool:
        """Without a latent segment, action queries that cannot see the prefix (action_context
        latents / codes) attend to each other only: their outputs do not depend on the input."""
        return self.cfg.action_context != "all"

    def queries_only(self, b: int) -> torch.Tensor:
        """The action queries' outputs (B, k, W) when nothing but themselves is visible to them:
        the same as the full masked pass over [prefix | queries], without the prefix's tokens in
        the transformer (a no-latent training step 1.6x faster on this CPU; benchmarks/bench_queries_alone.py)."""
        return self.gpt(self.action_queries.expand(b, -1, -1), causal=True)

    def action_out(self, h: torch.Tensor, skip: torch.Tensor | None = None) -> dict:
        """(B, k, W) action-query outputs [+ (B, h) skip features] -> arm (B, k, n_arm) normalised,
        gripper (B, k) logits."""
        if skip is not None:
            h = torch.cat([h, skip[:, None].expand(-1, h.shape[1], -1)], -1)
        f = self.action_mlp(h)
        out = {"arm": self.arm_head(f)}
        if self.gripper_head is not None:
            out["gripper"] = self.gripper_head(f)[..., 0]
        return out

    # ---- inference

    @torch.no_grad()
    def generate(self, rgb, texts, decode: bool = True, use_cache: bool = True) -> dict:
        """Greedy latent decoding (or none), then the action chunk.

        -> arm (B, k, n_arm) normalised, gripper (B, k) logits, codes (B, N) when decoded."""
        x, valid, xy = self.prefix(rgb, texts)
        b = len(x)
        queries = self.action_queries.expand(b, -1, -1)
        hide = self.chunk if self.cfg.action_context != "all" else 0  # query rows that cannot see the prefix
        if not decode or self.latent is None:  # no latent segment: the queries see the prefix, or nothing
            h = self.queries_only(b) if self.queries_alone else self._run(torch.cat([x, queries], 1), valid, None)
            return self.action_out(h[:, -self.chunk :], self.skip(x, valid, xy))
        m = self.latent.primary
        bos, code = self.start_token(m), self.input_code(m)
        cache = KVCache() if use_cache else None  # None: full recompute each step (the benchmark's baseline)
        codes = self.generate_codes(x, valid, bos, code, m, cache)
        if self.cfg.action_context == "codes":  # act from o_t, the text and the plan's codes
            skip = self.skip(x, valid, xy, self.plan(codes, code))
            return {**self.action_out(self.queries_only(b), skip), "codes": codes}
        if cache is not None:  # the last latent + the action queries in one step
            n = self.latent.queries
            step = torch.cat([self.code_embed[code](codes[:, -1:]) + self.latent_pos[:, n : n + 1], queries], 1)
        else:
            step = torch.cat([x, self.latent_tokens(bos, codes, code), queries], 1)
        h = self._run(step, valid, cache, hide)
        return {**self.action_out(h[:, -self.chunk :], self.skip(x, valid, xy)), "codes": codes}

    def generate_codes(self, x, valid, bos: str, code: str, m: str, cache: KVCache | None) -> torch.Tensor:
        """Greedy decoding of the N latent codes after the prefix x (B, L, W) -> (B, N). With a
        cache, it is left holding the prefix, BOS and z_1 .. z_{N-1} (z_N is not fed)."""
        b = len(x)
        codes = torch.zeros(b, 0, dtype=torch.long, device=x.device)
        h = self._run(torch.cat([x, self.latent_tokens(bos, None, code).expand(b, -1, -1)], 1), valid, cache)
        for i in range(1, self.latent.queries + 1):
            nxt = self.heads[m](h[:, -1]).argmax(-1, keepdim=True)  # z_i
            codes = torch.cat([codes, nxt], 1)
            if i == self.latent.queries:
                break
            if cache is not None:
                h = self._run(self.code_embed[code](nxt) + self.latent_pos[:, i : i + 1], valid, cache)
            else:
                h = self._run(torch.cat([x, self.latent_tokens(bos, codes, code)], 1), valid, None)
        return codes

    def _run(self, x: torch.Tensor, valid: torch.Tensor, cache: KVCache | None, hide_prefix: int = 0) -> torch.Tensor:
        """Causal pass over new tokens x (B, T, W) after `cache`'s; `valid` masks the text padding;
        the last `hide_prefix` new tokens (action queries) cannot see the prefix (action_context)."""
        b, t = x.shape[:2]
        past = cache.length if cache is not None else 0
        if t == 1 and bool(valid.all()) and not hide_prefix:
            return self.gpt(x, cache=cache)  # one new token, nothing to hide: no mask at all
        total = past + t
        keys = torch.ones(b, total, dtype=torch.bool, device=x.device)
        keys[:, : valid.shape[1]] = valid
        mask = torch.ones(t, total, dtype=torch.bool, device=x.device).tril(diagonal=past)[None, None]
        mask = mask & keys[:, None, None, :]
        if hide_prefix:
            mask = mask.clone()
            mask[..., t - hide_prefix :, : valid.shape[1]] = False
        return self.gpt(x, mask=mask, cache=cache)

    def actions(self, out: dict) -> torch.Tensor:
        """Model outputs -> actions (B, k, A) in the dataset's units; gripper as -1 / +1."""
        arm = out["arm"] * self.arm_std + self.arm_mean
        if self.gripper_dim is None:
            return arm
        grip = torch.where(out["gripper"] > 0, 1.0, -1.0)[..., None]
        g = self.gripper_dim
        return torch.cat([arm[..., :g], grip, arm[..., g:]], dim=-1)

    def trainable_state_dict(self) -> dict:
        """State without the frozen text / image encoders (reloaded from their own directories)."""
        skip = [f"{name}." for name, m in self.named_modules() if getattr(m, "frozen", False)]
        return {k: v for k, v in self.state_dict().items() if not any(k.startswith(s) for s in skip)}


def policy_for_preset(cfg, action_dim: int = 4, unloaded_ok: bool = True, meta: bool = False) -> UniLACT:
    """The GPT a preset describes, with random weights, over the codes its `lam.mode` LAM labels
    (benchmarks, `unilact info`). Frozen parts get random weights when their directories are unset;
    `meta` builds the GPT on the meta device (sizes only, no memory)."""
    lam = cfg.lam
    size = {"rgb": lam.codebook_size, "depth": lam.codebook_size, "unified": lam.unified_codebook_size}
    inputs = LATENT_INPUTS[lam.mode]
    codes = set(inputs.values()) | {TARGET_CODE[t] for t in inputs}
    spec = LatentSpec(lam.mode, lam.queries, {c: size[c] for c in codes})
    text = TextEncoder.from_config(cfg.policy, unloaded_ok=unloaded_ok)  # real weights load outside `meta`
    with torch.device("meta") if meta else contextlib.nullcontext():
        return UniLACT(
            cfg.policy,
            spec,
            action_dim,
            cfg.data.action_chunk,
            spec.resolve(cfg.policy.targets, "policy.targets"),
            text=text,
            unloaded_ok=unloaded_ok,
        )
