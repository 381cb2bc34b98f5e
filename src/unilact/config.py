"""Typed configs: dataclasses with defaults, YAML presets in `configs/`, dotted overrides.

A preset is a YAML mapping of sections to fields (`collect: {episodes_per_task: 5}`); it may name
another preset to start from with `extends: NAME`. Overrides are `section.field=value`, the value
parsed as YAML. Unknown keys and values of the wrong type are a `ConfigError` naming the key, the
source and, for a misspelling, the nearest valid key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from unilact.errors import ConfigError, did_you_mean

# The MT10 split used by default (docs/dataset-format.md, "Seen / unseen protocol"): demos of these tasks feed stage 3; the other
# tasks appear only as action-free video. drawer-close and window-close are the reverse motions of
# seen tasks; peg-insert-side needs a grasp like pick-place, so every unseen task has a related seen one.
DEFAULT_SEEN_TASKS = [
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "button-press-topdown-v3",
    "window-open-v3",
]


@dataclass
class CollectConfig:
    """Scripted-expert demonstrations in Meta-World (`unilact collect`).

    What is recorded:
        tasks: task names, `mt10`, or both (`[mt10, hammer-v3]`).
        episodes_per_task: successful episodes to keep per task.
        camera: `near` (the cpu preset) or `workspace` (our free cameras, docs/camera.md) or a
            built-in Meta-World camera.
        resolution: square frame size in pixels, 16-1024.
        max_steps: step limit of one attempt; an attempt that has not succeeded by then is dropped.
        post_success_steps: expert steps still recorded after the success flag first rises, so the
            end state is in the data.
        action_noise_std: std of Gaussian noise added to the expert's action (then clipped to
            [-1, 1]); the noisy action is the one executed and recorded.
        max_attempts: attempts (fresh layouts) per episode slot before giving it up.
        seed: base seed; every layout seed is derived from (seed, task, slot, attempt).
    Action-free video (`video` episodes; demos stay the expert's):
        video_behaviour: `expert` (the scripted expert, as the demos) or `play` (the expert with
            play-like perturbations, `sim/play.py`: motions the current frame does not decide).
        play_noise_std / play_noise_steps: std (action units) and correlation time (steps) of the
            Ornstein-Uhlenbeck noise on the arm.
        play_detour_rate / play_pause_rate: per-step chance of starting a detour to a random waypoint
            within play_detour_m metres of the hand, or a pause; play_detour_steps: [min, max]
            length of a detour (a pause lasts half as long); play_grip_switch: chance that a detour
            sets the gripper open or closed at random (else the expert keeps it).
    Seen / unseen protocol:
        seen_tasks: tasks whose episodes may be action-labelled demos; all others are video only.
        demo_fraction: fraction of a seen task's episodes marked `demo` (the rest are `video`).
        demo_fraction_by_task: per-task override of demo_fraction (any task, seen or not).
    Storage:
        rgb_format: `video` (mp4, H.264 4:4:4) or `image` (PNG embedded in the data parquet).
        video_crf: H.264 constant rate factor; 0 (default) is lossless in YUV 4:4:4, so frames come
            back within 2/255 of what was rendered (the RGB<->YUV rounding), at ~5% of raw size.
        depth_max_m: depth beyond this (the background reads ~80 m) is stored as 0 = invalid.
        workers: processes that collect in parallel.
    """

    tasks: list[str] = field(default_factory=lambda: ["mt10"])
    episodes_per_task: int = 20
    camera: str = "workspace"
    resolution: int = 128
    max_steps: int = 250
    post_success_steps: int = 5
    action_noise_std: float = 0.0
    max_attempts: int = 5
    seed: int = 0
    video_behaviour: str = "expert"
    play_noise_std: float = 0.1
    play_noise_steps: int = 15
    play_detour_rate: float = 0.015
    play_pause_rate: float = 0.005
    play_detour_m: float = 0.15
    play_detour_steps: list[int] = field(default_factory=lambda: [6, 20])
    play_grip_switch: float = 0.25
    seen_tasks: list[str] = field(default_factory=lambda: list(DEFAULT_SEEN_TASKS))
    demo_fraction: float = 0.5
    demo_fraction_by_task: dict[str, float] = field(default_factory=dict)
    rgb_format: str = "video"
    video_crf: int = 0
    depth_max_m: float = 10.0
    workers: int = 1

    def __post_init__(self):
        if not 16 <= self.resolution <= 1024:
            raise ConfigError(f"collect.resolution={self.resolution} is outside 16-1024")
        if self.episodes_per_task < 1:
            raise ConfigError(f"collect.episodes_per_task={self.episodes_per_task} must be >= 1")
        if self.max_steps < 1 or self.max_attempts < 1 or self.workers < 1:
            raise ConfigError(
                f"collect.max_steps={self.max_steps}, max_attempts={self.max_attempts} and "
                f"workers={self.workers} must all be >= 1"
            )
        if self.max_steps + self.post_success_steps > 500:  # Meta-World's own episode cap
            raise ConfigError(
                f"collect.max_steps + post_success_steps = {self.max_steps + self.post_success_steps} "
                "exceeds Meta-World's 500-step episode cap"
            )
        if self.post_success_steps < 0 or self.action_noise_std < 0:
            raise ConfigError(
                f"collect.post_success_steps={self.post_success_steps} and "
                f"action_noise_std={self.action_noise_std} must be >= 0"
            )
        fractions = {"demo_fraction": self.demo_fraction, **self.demo_fraction_by_task}
        for key, value in fractions.items():
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"collect.{key}={value} must be within [0, 1]")
        if self.video_behaviour not in ("expert", "play"):
            raise ConfigError(f"collect.video_behaviour={self.video_behaviour!r} must be 'expert' or 'play'")
        lo_hi = self.play_detour_steps
        if len(lo_hi) != 2 or not 1 <= lo_hi[0] <= lo_hi[1]:
            raise ConfigError(f"collect.play_detour_steps={lo_hi} must be [min, max] with 1 <= min <= max")
        rates = (
            self.play_noise_std,
            self.play_detour_rate,
            self.play_pause_rate,
            self.play_detour_m,
            self.play_grip_switch,
        )
        if min(rates) < 0 or self.play_detour_rate + self.play_pause_rate > 1 or self.play_noise_steps < 1:
            raise ConfigError(
                f"collect.play_noise_std, play_detour_rate, play_pause_rate, play_detour_m, play_grip_switch must be >= 0 (rates "
                f"summing to <= 1) and play_noise_steps >= 1; got {rates} and {self.play_noise_steps}"
            )
        if self.rgb_format not in ("video", "image"):
            raise ConfigError(f"collect.rgb_format={self.rgb_format!r} must be 'video' or 'image'")
        if not 0 <= self.video_crf <= 51:
            raise ConfigError(f"collect.video_crf={self.video_crf} must be within 0-51")
        if self.depth_max_m <= 0 or self.depth_max_m > 65.535:
            raise ConfigError(f"collect.depth_max_m={self.depth_max_m} must be within (0, 65.535] (uint16 mm)")


@dataclass
class DataConfig:
    """How a dataset is read, cached and cut into training windows (`unilact cache`, all stages).

    Reading:
        rgb_key / depth_key: camera features to use (None: the dataset's first RGB / depth camera).
    Cache (decoded once, memory-mapped):
        resolution: square training resolution; frames are resized to it (RGB antialiased,
            depth nearest-neighbour so no depth is invented at object edges).
        depth_norm: `clip` (metric clip to [depth_near, depth_far] -> [0, 1]), `minmax` (per frame,
            the official code's choice) or `auto`: clip for metric depth, minmax for depth a model
            predicted up to scale (datasets flagged `is_metric: false`).
        depth_near / depth_far: the clip range in metres.
        depth_invalid_fill: value given to invalid depth (0 / NaN) after normalisation; 1 = far.
    Windows:
        frame_offset: H, frames between o_t and o_{t+H} (stage 1 pairs, latent labels).
        frame_offset_s: H in seconds instead (converted with the dataset's fps); overrides frame_offset.
        action_chunk: actions per policy sample (stage 3), padded with a mask at episode ends.
        augment_shift: random-shift augmentation in pixels (0 = off), the same for RGB and depth
            and for both frames of a pair.
    Split (one per dataset, used by every stage):
        holdout: fraction of each task's demo episodes, and of its video episodes, held out from
            training by all stages: stage 1 and 2 validate on them, stage 3's held-out demos are
            among them, so no stage trains on an episode another stage holds out.
        split_seed: seed of that split (independent of the training seeds).
    Frozen encoders:
        feature_cache: when the image encoder is frozen (`encoder: mae`), stages 1 and 2 compute
            its features once into the cache and read them instead of running it every step
            (`unilact.data.features`); those stages then train without augment_shift.
    """

    rgb_key: str | None = None
    depth_key: str | None = None
    resolution: int = 128
    depth_norm: str = "auto"
    depth_near: float = 0.2
    depth_far: float = 3.0
    depth_invalid_fill: float = 1.0
    frame_offset: int = 5
    frame_offset_s: float | None = None
    action_chunk: int = 5
    augment_shift: int = 4
    holdout: float = 0.15
    split_seed: int = 0
    feature_cache: bool = True

    def __post_init__(self):
        if not 16 <= self.resolution <= 1024:
            raise ConfigError(f"data.resolution={self.resolution} is outside 16-1024")
        if self.depth_norm not in ("auto", "clip", "minmax"):
            raise ConfigError(f"data.depth_norm={self.depth_norm!r} must be 'auto', 'clip' or 'minmax'")
        if not 0 <= self.depth_near < self.depth_far:
            raise ConfigError(f"data.depth_near={self.depth_near} must be >= 0 and < depth_far={self.depth_far}")
        if not 0.0 <= self.depth_invalid_fill <= 1.0:
            raise ConfigError(f"data.depth_invalid_fill={self.depth_invalid_fill} must be within [0, 1]")
        if self.frame_offset < 1 or (self.frame_offset_s is not None and self.frame_offset_s <= 0):
            raise ConfigError(
                f"data.frame_offset={self.frame_offset} must be >= 1 and frame_offset_s={self.frame_offset_s} > 0"
            )
        if not 0 <= self.holdout < 1:
            raise ConfigError(f"data.holdout={self.holdout} must be in [0, 1)")
        if self.action_chunk < 1 or self.augment_shift < 0:
            raise ConfigError(
                f"data.action_chunk={self.action_chunk} must be >= 1 and augment_shift={self.augment_shift} >= 0"
            )

    # What a LAM fixes for stages 2-3 on its own dataset: the cache its labels sit in, the H they were
    # made at, the split.
    LAM_KEYS = (
        "rgb_key",
        "depth_key",
        "resolution",
        "depth_norm",
        "depth_near",
        "depth_far",
        "depth_invalid_fill",
        "frame_offset",
        "frame_offset_s",
        "holdout",
        "split_seed",
    )
    # What it fixes on another dataset (pretrained on OXE, fine-tuned on CALVIN): how the frames reach
    # it. Camera keys, split and H in frames belong to each dataset; H must span what the LAM's does.
    LAM_FRAME_KEYS = ("resolution", "depth_norm", "depth_near", "depth_far", "depth_invalid_fill")

    def offset_frames(self, fps: float) -> int:
        """H in frames for a dataset recorded at `fps`."""
        if self.frame_offset_s is None:
            return self.frame_offset
        return max(1, round(self.frame_offset_s * fps))


LAM_MODES = ("unilarn", "unified", "rgb", "depth", "rgb+depth")
VQ_ESTIMATORS = ("ste", "rotation")


@dataclass
class LAMConfig:
    """Stage 1, UniLARN (`unilact train-lam`); docs/design.md and docs/stage1.md.

    Structure:
        mode: `unilarn` (unified + modality-specific codes: the method), `unified` (one joint
            latent, UniSkill-style), `rgb` (Moto-style RGB-only LAM), `depth`, `rgb+depth` (two
            independent LAMs with their own codebooks).
        queries: N, latent tokens per transition.
        code_dim / codebook_size: the shared codebook C^s (RGB and depth); unified_codebook_size: C^u.
    Image encoder (one per modality):
        encoder: `vit` (a small ViT trained from scratch with the IDM; the cpu preset) or `mae`
            (frozen MAE ViT from `mae_dir`, loaded with transformers; the paper preset).
        mae_dir: local directory of a ViTMAE checkpoint (config.json + weights).
        image_size: frames are resized to this before the encoder (224 for MAE).
        patch, enc_width, enc_depth, enc_heads: the `vit` encoder.
    IDM / FDM:
        width, idm_depth, heads: the spatio-temporal IDM transformer.
        fdm_width, fdm_depth, fdm_heads, fdm_patch: the per-modality forward-dynamics decoders.
    Quantiser:
        quantiser: `vq` (a learned codebook, the paper's; the settings below) or `fsq` (finite
            scalar quantisation, vector-quantize-pytorch's FSQ: each token projected to
            len(fsq_levels) bounded scalars rounded to a fixed grid, after a batch standardisation;
            no codebook to collapse);
        fsq_levels: the grid's levels per scalar; their product is the number of codes and must
            equal codebook_size (and unified_codebook_size, where the mode has a unified codebook).
    Vector quantisation (`quantiser: vq`; vector-quantize-pytorch; measured in docs/stage1.md):
        vq_ema: EMA codebook updates (True) or codebooks learned by the optimiser (False);
        vq_decay: EMA decay of the codebooks; vq_kmeans_init: k-means init on the first batch;
        vq_dead_code_ratio: codes whose EMA usage falls below this fraction of the mean are
            restarted from current encoder outputs, all run long (synchronised across ranks);
        vq_cosine: cosine-similarity lookup; vq_lookup_dim: look codes up in a projected space of
            this many dims (0 = code_dim; the low-dim lookup of ViT-VQGAN); vq_diversity: weight of
            vector-quantize-pytorch's codebook-diversity (batch entropy) loss; None = by mode: 0.003
            where RGB alone feeds a codebook (`rgb`, `rgb+depth`), else 0 (docs/stage1.md); commitment:
            commitment-loss weight.
        vq_estimator: how the reconstruction gradient crosses the quantiser to the IDM: `ste`
            (the straight-through estimator, z~ + sg(q - z~): the paper's and VQ-VAE's; default)
            or `rotation` (vector-quantize-pytorch's own default, the rotation trick of Fifty et al.
            2024, which rotates z~ onto its code so the gradient also carries the angle between
            them). Measured against each other in docs/stage1.md.
    Reconstruction loss:
        changed_weight: extra weight of the pixels that change between o_t and o_{t+H} in the
            decoders' MSE (0 = the paper's plain MSE; `models/unilarn.py:recon_loss`).
    """

    mode: str = "unilarn"
    queries: int = 8
    code_dim: int = 32
    codebook_size: int = 128
    unified_codebook_size: int = 128
    encoder: str = "vit"
    mae_dir: str | None = None
    image_size: int = 64
    patch: int = 8
    enc_width: int = 128
    enc_depth: int = 2
    enc_heads: int = 4
    width: int = 128
    idm_depth: int = 2
    heads: int = 4
    fdm_width: int = 128
    fdm_depth: int = 2
    fdm_heads: int = 4
    fdm_patch: int = 8
    quantiser: str = "vq"
    fsq_levels: list[int] = field(default_factory=lambda: [8, 4, 4])
    vq_ema: bool = True
    vq_decay: float = 0.8
    vq_kmeans_init: bool = True
    vq_dead_code_ratio: float = 0.2
    vq_cosine: bool = False
    vq_lookup_dim: int = 0
    vq_diversity: float | None = None
    commitment: float = 0.25
    vq_estimator: str = "ste"
    changed_weight: float = 0.0

    def __post_init__(self):
        if self.mode not in LAM_MODES:
            raise ConfigError(f"lam.mode={self.mode!r} is not one of {', '.join(LAM_MODES)}")
        if self.encoder not in ("vit", "mae"):
            raise ConfigError(f"lam.encoder={self.encoder!r} must be 'vit' or 'mae'")
        if self.vq_estimator not in VQ_ESTIMATORS:
            raise ConfigError(f"lam.vq_estimator={self.vq_estimator!r} must be one of {', '.join(VQ_ESTIMATORS)}")
        for name in ("patch", "fdm_patch"):
            if self.image_size % getattr(self, name):
                raise ConfigError(
                    f"lam.image_size={self.image_size} is not a multiple of lam.{name}={getattr(self, name)}"
                )
        for w, h, name in (
            (self.width, self.heads, "width"),
            (self.enc_width, self.enc_heads, "enc_width"),
            (self.fdm_width, self.fdm_heads, "fdm_width"),
        ):
            if w % h:
                raise ConfigError(f"lam.{name}={w} is not divisible by its heads={h}")
        if self.quantiser not in ("vq", "fsq"):
            raise ConfigError(f"lam.quantiser={self.quantiser!r} must be 'vq' or 'fsq'")
        if self.quantiser == "fsq":
            grid = math.prod(self.fsq_levels)
            if min(self.fsq_levels, default=0) < 2:
                raise ConfigError(f"lam.fsq_levels={self.fsq_levels} must be a non-empty list of levels >= 2")
            sizes = {"codebook_size": self.codebook_size}
            if self.mode in ("unilarn", "unified"):
                sizes["unified_codebook_size"] = self.unified_codebook_size
            bad = {k: v for k, v in sizes.items() if v != grid}
            if bad:
                raise ConfigError(
                    f"lam.fsq_levels={self.fsq_levels} make {grid} codes; lam.{', lam.'.join(bad)} "
                    f"= {', '.join(map(str, bad.values()))} must equal it"
                )
        if self.changed_weight < 0:
            raise ConfigError(f"lam.changed_weight={self.changed_weight} must be >= 0")
        if not 0 <= self.vq_dead_code_ratio < 1 or not 0 < self.vq_decay < 1:
            raise ConfigError(
                f"lam.vq_dead_code_ratio={self.vq_dead_code_ratio} must be in [0, 1) and vq_decay={self.vq_decay} in (0, 1)"
            )

    @property
    def modalities(self) -> tuple[str, ...]:
        return {"rgb": ("rgb",), "depth": ("depth",)}.get(self.mode, ("rgb", "depth"))


@dataclass
class TrainConfig:
    """One training stage's loop (shared by stages 1-3).

    steps: optimiser steps; batch_size: the global batch (split over ranks); grad_accum: micro
    batches per step; lr / weight_decay / warmup_steps: AdamW with linear warm-up then cosine
    decay to lr * min_lr_ratio; grad_clip: max global grad norm (applied after backward);
    eval_every / ckpt_every / log_every: in steps; eval_samples: held-out windows each evaluation
    reads (stage 1: pairs, and its end-of-run latent probe fits on up to 8x as many training
    windows, at most 4000), fewer to make a quick check's evaluations cheap; seed;
    precision: `fp32` or `bf16` (autocast;
    on a GPU, or a CPU with bf16 kernels: 1.6x samples/s on an EPYC with avx512_bf16, 10x slower on an
    AVX2-only one, which the loop warns of; docs/policy.md);
    compile: torch.compile. (The held-out episodes are the dataset's, `data.holdout`.)
    demos_per_task (stage 3 only, `finetune.demos_per_task`): keep at most this many training demo
    episodes per seen task (None: all); the kept ones are the first of one fixed order per task
    drawn from data.split_seed, so a smaller budget's demos are a subset of a larger one's and every
    variant and seed gets the same ones; held-out episodes never change (`data.windows.cap_demos`).
    Stages 1-2 refuse it: they train on every non-held-out episode without actions.
    tasks (stage 3 only, `finetune.tasks`): fine-tune on the demos of these tasks only (training
    and held-out; names as the dataset stores them, e.g. [push-v3]); None: every task's demos.
    task_balance (stage 3 only, `finetune.task_balance`): draw every task's frames equally often
    (an epoch gives each task an equal share of its draws) instead of every frame once per epoch,
    which gives a task the share of the frames its episodes' lengths give it.
    """

    steps: int = 2000
    batch_size: int = 32
    grad_accum: int = 1
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    eval_every: int = 250
    ckpt_every: int = 250
    log_every: int = 25
    eval_samples: int = 512
    seed: int = 0
    precision: str = "fp32"
    compile: bool = False
    demos_per_task: int | None = None
    tasks: list[str] | None = None
    task_balance: bool = False

    def __post_init__(self):
        if self.tasks is not None and not self.tasks:
            raise ConfigError("tasks=[] keeps no demos; use null for every task's demos")
        if self.demos_per_task is not None and self.demos_per_task < 1:
            raise ConfigError(f"demos_per_task={self.demos_per_task} must be >= 1 (or null: every training demo)")
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum < 1 or self.eval_samples < 1:
            raise ConfigError(
                f"train.steps={self.steps}, batch_size={self.batch_size}, grad_accum={self.grad_accum}, "
                f"eval_samples={self.eval_samples} must be >= 1"
            )
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError(f"train.precision={self.precision!r} must be 'fp32' or 'bf16'")

    def refuse_demo_budget(self, section: str) -> None:
        """Stages 1-2 train on every non-held-out episode without actions: a demo budget is stage 3's."""
        if self.demos_per_task is not None:
            raise ConfigError(
                f"{section}.demos_per_task={self.demos_per_task}: stage {'1' if section == 'lam_train' else '2'} "
                "trains on every non-held-out episode (video and demo, no actions); the demo budget "
                "is a fine-tuning key, finetune.demos_per_task"
            )
        if self.tasks is not None:
            raise ConfigError(
                f"{section}.tasks={self.tasks}: stages 1-2 train on every task's non-held-out "
                "episodes; choosing the demos' tasks is a fine-tuning key, finetune.tasks"
            )
        if self.task_balance:
            raise ConfigError(
                f"{section}.task_balance=true: stages 1-2 draw every non-held-out frame once per "
                "epoch; balancing the demos' tasks is a fine-tuning key, finetune.task_balance"
            )


TARGETS = ("u", "r", "d")  # latent target modalities of stages 2-3: unified, RGB, depth


@dataclass
class PolicyConfig:
    """Stages 2-3, the UniLACT GPT policy (`unilact pretrain`, `unilact finetune`); docs/design.md and docs/stage23.md.

    Inputs:
        text_encoder: `minilm` (the packaged all-MiniLM-L6-v2, or a BERT-like checkpoint in
            text_dir; the cpu preset) or `t5` (a T5 encoder from text_dir; the paper's T5-base).
        text_dir: local transformers checkpoint directory of the frozen text encoder.
        text_tokens: instruction tokens kept (longer instructions are truncated).
        text_pool: feed the instruction as one token, the mean of its tokens' features (MiniLM is a
            mean-pooled sentence encoder); False = every token (the paper's T5 sequence).
        encoder, mae_dir, image_size, patch, enc_width, enc_depth, enc_heads: the image encoder of
            o_t (RGB only), as in `lam` (`vit`: trained with the policy; `mae`: frozen, local dir).
        visual_pool: average-pool the encoder's patch grid to this side (0 = keep every patch; `vit`
            and `mae` only).
        conv_channels, keypoints: the `conv` encoder (a conv stem with a spatial softmax, one token
            per keypoint plus one pooled token; docs/policy.md): channels of its conv layers
            (strides 2, 1, 2, 1, ...) and the number of keypoint maps. Its tokens are enc_width wide.
        conv_first_kernel: the `conv` encoder's first kernel (later ones are 3 x 3).
        conv_init: `gpt2` (the `conv` encoder and visual projection at N(0, 0.02) like the rest of
            the GPT) or `fan_in` (PyTorch's default init for them, as a plain BC's conv stem);
            docs/policy.md.
    GPT:
        width, depth, heads, dropout: the causal transformer (paper: GPT-2 12 x 768 x 12).
    Latent pretraining (stage 2):
        task: `single` (each batch asks for one target modality, chosen round-robin by step) or
            `multi` (three heads predict every target at every slot, losses summed).
        targets: target modalities of stage 2 among u (unified), r (RGB), d (depth); the LAM's mode
            decides which exist (`rgb` LAM: r only; `unified`: u only; `rgb+depth`: r and d, each
            fed by its own codes).
    Action fine-tuning (stage 3):
        finetune_targets: latent targets kept during fine-tuning (paper: u; [] = actions only).
        latent_mask_prob: probability that a sample's action queries cannot see the latent tokens,
            so the policy can also act without decoding latents (Moto: 0.5).
        action_skip: the action MLP also reads the prefix directly (the plain BC's route): the
            encoded visual tokens, flattened, and the mean instruction token go through one linear
            layer to a vector joined to every action query's output (docs/policy.md). False = the
            action queries' outputs only (the paper's head).
        skip_input: what of o_t the skip route reads: `tokens` (the encoder's tokens as the
            transformer gets them, flattened) or `keypoints` (the `conv` encoder's raw (x, y)
            keypoints, as a plain BC's MLP reads them; docs/policy.md).
        action_context: what the action queries attend to: `all` (text, o_t and the latents; the
            paper), `latents` (the latent segment only: o_t and the text reach the actions through
            the skip route alone, so a policy without latents is exactly a plain BC) or `codes`
            (nothing: the decoded latent codes' embeddings join the skip route instead, so the
            actions read o_t, the text and the plan's codes, never the transformer's hidden
            states). `latents` and `codes` need action_skip; docs/policy.md.
        plan_source: with `codes`, which codes the action head is trained on: `labels` (the LAM's
            codes of the true o_t+H) or `predicted` (the GPT's own argmax at each slot, teacher-forced
            — what it will see at inference); `predicted` with another action_context is an error.
        mlp_hidden: hidden width of the 2-layer action MLP; gripper_dim: index of the binary
            gripper action (-1 = last; None = no gripper).
    Loss weights (stage 3: latent_weight · L_latent + arm_weight · L1 + gripper_weight · BCE):
        latent_weight: of the latent cross-entropy, which is a mean over the N target tokens (and the
            batch): the paper's equation sums over the N tokens, so its L_latent is N times ours and
            latent_weight = 1.0 is the official code's convention (a per-token mean), not the
            equation's (which would be latent_weight = N).
        arm_weight / gripper_weight: of the L1 on the standardised arm deltas and the gripper BCE.
            The paper's action loss is unweighted (both 1.0, as the paper presets set); the default
            gripper_weight 0.1 is ours, the cpu presets' choice.
    """

    text_encoder: str = "minilm"
    text_dir: str | None = None
    text_tokens: int = 16
    text_pool: bool = False
    encoder: str = "vit"
    mae_dir: str | None = None
    image_size: int = 64
    patch: int = 8
    enc_width: int = 128
    enc_depth: int = 2
    enc_heads: int = 4
    visual_pool: int = 0
    conv_channels: list[int] = field(default_factory=lambda: [32, 64, 64, 128])
    keypoints: int = 32
    conv_first_kernel: int = 5
    conv_init: str = "gpt2"
    width: int = 256
    depth: int = 4
    heads: int = 4
    dropout: float = 0.1
    task: str = "single"
    targets: list[str] = field(default_factory=lambda: ["u", "r", "d"])
    finetune_targets: list[str] = field(default_factory=lambda: ["u"])
    latent_mask_prob: float = 0.5
    action_skip: bool = False
    skip_input: str = "tokens"
    action_context: str = "all"
    plan_source: str = "labels"
    mlp_hidden: int = 256
    gripper_dim: int | None = -1
    arm_weight: float = 1.0
    gripper_weight: float = 0.1
    latent_weight: float = 1.0

    def __post_init__(self):
        if self.text_encoder not in ("minilm", "t5"):
            raise ConfigError(f"policy.text_encoder={self.text_encoder!r} must be 'minilm' or 't5'")
        if self.encoder not in ("vit", "mae", "conv"):
            raise ConfigError(f"policy.encoder={self.encoder!r} must be 'vit', 'mae' or 'conv'")
        if self.encoder == "conv" and self.visual_pool:
            raise ConfigError(
                f"policy.visual_pool={self.visual_pool} pools a patch grid; the 'conv' encoder has keypoint "
                "tokens (set policy.visual_pool=0)"
            )
        if self.encoder == "conv" and (not self.conv_channels or self.keypoints < 1):
            raise ConfigError(
                f"policy.conv_channels={self.conv_channels} / keypoints={self.keypoints}: need at least one "
                "conv layer and one keypoint"
            )
        if self.conv_init not in ("gpt2", "fan_in") or self.conv_first_kernel not in (1, 3, 5, 7):
            raise ConfigError(
                f"policy.conv_init={self.conv_init!r} must be 'gpt2' or 'fan_in' and "
                f"policy.conv_first_kernel={self.conv_first_kernel} one of 1, 3, 5, 7"
            )
        if self.image_size % self.patch:
            raise ConfigError(f"policy.image_size={self.image_size} is not a multiple of policy.patch={self.patch}")
        for w, h, name in ((self.width, self.heads, "width"), (self.enc_width, self.enc_heads, "enc_width")):
            if w % h:
                raise ConfigError(f"policy.{name}={w} is not divisible by its heads={h}")
        if self.task not in ("single", "multi"):
            raise ConfigError(f"policy.task={self.task!r} must be 'single' or 'multi'")
        for key in ("targets", "finetune_targets"):
            bad = [t for t in getattr(self, key) if t not in TARGETS]
            if bad:
                raise ConfigError(f"policy.{key}={getattr(self, key)}: {bad} not among u, r, d")
        if not self.targets:
            raise ConfigError("policy.targets is empty; stage 2 needs at least one target modality")
        if self.action_context not in ("all", "latents", "codes"):
            raise ConfigError(f"policy.action_context={self.action_context!r} must be 'all', 'latents' or 'codes'")
        if self.skip_input not in ("tokens", "keypoints"):
            raise ConfigError(f"policy.skip_input={self.skip_input!r} must be 'tokens' or 'keypoints'")
        if self.skip_input == "keypoints" and (self.encoder != "conv" or not self.action_skip):
            raise ConfigError(
                f"policy.skip_input='keypoints' reads the conv encoder's keypoints on the skip route; it "
                f"needs policy.encoder='conv' (is {self.encoder!r}) and policy.action_skip=true"
            )
        if self.plan_source not in ("labels", "predicted"):
            raise ConfigError(f"policy.plan_source={self.plan_source!r} must be 'labels' or 'predicted'")
        if self.plan_source != "labels" and self.action_context != "codes":
            raise ConfigError(
                f"policy.plan_source={self.plan_source!r} chooses the codes the action head reads with "
                f"action_context='codes'; with action_context={self.action_context!r} the head reads "
                "no codes, so it cannot apply (leave it at 'labels')"
            )
        if self.action_context != "all" and not self.action_skip:
            raise ConfigError(
                f"policy.action_context={self.action_context!r} hides o_t and the text from the action queries; "
                "it needs policy.action_skip=true to see them at all"
            )
        if not 0.0 <= self.latent_mask_prob <= 1.0 or not 0.0 <= self.dropout < 1.0:
            raise ConfigError(
                f"policy.latent_mask_prob={self.latent_mask_prob} must be in [0, 1] and dropout={self.dropout} in [0, 1)"
            )


# The settings that make a policy's action head: what `policy_head_line` reports.
HEAD_KEYS = (
    "action_skip",
    "skip_input",
    "action_context",
    "plan_source",
    "latent_weight",
    "arm_weight",
    "gripper_weight",
)


def policy_head_line(policy: dict) -> str:
    """One line saying which action head a policy has, from its `policy` settings (a PolicyConfig's
    fields; keys it lacks count at their defaults): the paper's or the cpu presets' skip route, what
    the action queries attend to, and the stage-3 loss weights."""
    p = {**{k: getattr(PolicyConfig, k) for k in HEAD_KEYS}, **policy}
    if p["action_skip"]:
        reads = "the conv encoder's raw keypoints" if p["skip_input"] == "keypoints" else "o_t's tokens"
        head = f"the cpu presets' skip route (policy.action_skip: the action MLP also reads {reads} and the text)"
    else:
        head = "the paper's (the action MLP reads the action queries alone)"
    context = {
        "all": "the text, o_t and the latents, as in the paper",
        "latents": "the latent segment only",
        "codes": f"nothing, the plan's codes ({p['plan_source']}) joining the skip route",
    }[p["action_context"]]
    return (
        f"Policy head: {head}; action queries attend to {context} (policy.action_context={p['action_context']}); "
        f"stage-3 loss {p['latent_weight']:g} · L_latent + {p['arm_weight']:g} · L1(arm) + "
        f"{p['gripper_weight']:g} · BCE(gripper) (policy.latent_weight, arm_weight, gripper_weight)."
    )


@dataclass
class EvalConfig:
    """Closed-loop Meta-World evaluation (`unilact eval`) and what the pipeline runs.

    tasks: tasks to roll out (`mt10`, names, or both); episodes: per task, on layout seeds
    disjoint from every collection seed (50: what reported numbers use, docs/eval.md);
    pipeline_episodes: episodes per task of `unilact pipeline` / `ablate` evaluations (None:
    `episodes`), fewer to fit a time budget, and said so in their reports; max_steps: step limit of an episode (the collector's
    limit, so every task is solvable in it); execute: actions of each chunk executed before
    re-planning (None = the whole chunk); num_envs: envs of one task stepped in lockstep with one
    batched policy call; videos_per_task: rollout videos kept; instructions: `train` (the
    paraphrase used in the data) or `held_out` (paraphrases never seen in training); decode:
    decode latents before acting (False: skip them); seed: base seed of the evaluation layouts.
    baselines (pipeline only): extra policies trained and evaluated beside UniLACT on the same data
    and seeds: `rgb` (a Moto-style RGB-only LAM, pretrained and fine-tuned the same way), `none`
    (fine-tuned from scratch without latents for pretrain.steps + finetune.steps: the same total
    optimiser steps) and `none-ft` (the same for finetune.steps only: the same action-supervised
    steps as the pretrained variants). Both `none` rows because the held-out action error is still
    falling at these budgets, so either choice alone favours one side (docs/policy.md).
    pipeline_parallel (pipeline only): every LAM is trained first, one after the other at every
    thread; then the baselines' policy stages run in a second process (one torch thread) beside
    UniLACT's own, the foreground on the other cores. On 2 cores this gains on the policy stages
    (two 1-thread fine-tunings do ~1.4x the work of one 2-thread one) but would lose on the LAM
    trainings, which use both threads fully (side by side they took 2.0-2.4x as long;
    docs/results/README.md).
    """

    tasks: list[str] = field(default_factory=lambda: ["mt10"])
    episodes: int = 50
    pipeline_episodes: int | None = None
    max_steps: int = 250
    execute: int | None = None
    num_envs: int = 1
    videos_per_task: int = 2
    instructions: str = "train"
    decode: bool = True
    seed: int = 0
    baselines: list[str] = field(default_factory=lambda: ["rgb", "none", "none-ft"])
    pipeline_parallel: bool = True

    @property
    def comparison_episodes(self) -> int:
        """Episodes per task of the pipeline's and ablate's evaluations."""
        return self.pipeline_episodes or self.episodes

    def __post_init__(self):
        if self.episodes < 1 or self.max_steps < 1 or self.num_envs < 1 or (self.pipeline_episodes or 1) < 1:
            raise ConfigError(
                f"eval.episodes={self.episodes}, pipeline_episodes={self.pipeline_episodes}, max_steps={self.max_steps}, "
                f"num_envs={self.num_envs} must be >= 1"
            )
        if self.instructions not in ("train", "held_out"):
            raise ConfigError(f"eval.instructions={self.instructions!r} must be 'train' or 'held_out'")
        bad = [b for b in self.baselines if b not in ("rgb", "none", "none-ft")]
        if bad:
            raise ConfigError(f"eval.baselines={self.baselines}: {bad} not among rgb, none, none-ft")


# `unilact study` variants -> the stage-1 mode of their latents (None: no latent pretraining)
STUDY_VARIANTS = {
    "unilact": "unilarn",
    "rgb": "rgb",
    "depth": "depth",
    "unified": "unified",
    "rgb+depth": "rgb+depth",
    "none": None,
    "none-ft": None,
}


@dataclass
class StudyConfig:
    """The multi-seed study (`unilact study`, docs/study.md): which policies, how many, how evaluated.

    Dataset (the study collects its own; every other collect key is the preset's):
        pool_episodes_per_task: episodes of every task (collect.episodes_per_task of the study).
        demo_fraction: fraction of a seen task's episodes that are `demo` (collect.demo_fraction);
            unseen tasks are video only.
    Runs:
        variants: among `unilact` (UniLARN latents), `rgb` (Moto-style RGB-only LAM), `none` (no
            latent pretraining, fine-tuned for pretrain.steps + finetune.steps: the same total
            optimiser steps), `none-ft` (the same for finetune.steps: the same action steps), and
            the optional LAM modes `depth`, `unified`, `rgb+depth`. One LAM per mode, seed
            lam_train.seed for every policy seed.
        budgets: demo budgets per seen task (finetune.demos_per_task of each run): ints, or `all`
            (every training demo after the hold-out).
        seeds: policy seeds 0 .. seeds-1 (pretrain.seed and finetune.seed of each run).
        episodes_per_task: closed-loop evaluation episodes per task of every policy, on the same
            layout seeds (eval.pipeline_episodes of the study).
    Statistics:
        n_boot: bootstrap replicates of the paired intervals over episodes (where both sides of a
            comparison have one seed; with more the interval is a t over seeds); boot_seed: their RNG seed.
    Running:
        background_eval: each evaluation runs as a subprocess (one torch thread) beside the next
            cell's training, one at a time: on 2 cores the study takes about half the time.
        lanes: processes that share the study's stages, one torch thread each (`unilact.lanes`):
            each runs the next unit (a LAM, a stage 2, a cell) that no other runs and whose inputs
            are done. A cell's results do not depend on it; a run may resume with another count.
    """

    pool_episodes_per_task: int = 100
    demo_fraction: float = 0.5
    variants: list[str] = field(default_factory=lambda: ["unilact", "rgb", "none", "none-ft"])
    budgets: list[int | str] = field(default_factory=lambda: [10, "all"])
    seeds: int = 3
    episodes_per_task: int = 50
    n_boot: int = 10_000
    boot_seed: int = 0
    background_eval: bool = True
    lanes: int = 1

    def __post_init__(self):
        if self.lanes < 1:
            raise ConfigError(f"study.lanes={self.lanes}: need at least 1 process")
        bad = [v for v in self.variants if v not in STUDY_VARIANTS]
        if bad or not self.variants or len(set(self.variants)) < len(self.variants):
            raise ConfigError(f"study.variants={self.variants}: need distinct names among {', '.join(STUDY_VARIANTS)}")
        bad = [b for b in self.budgets if b != "all" and (isinstance(b, str) or b < 1)]
        if bad or not self.budgets or len(set(self.budgets)) < len(self.budgets):
            raise ConfigError(f"study.budgets={self.budgets}: need distinct demo budgets, each an int >= 1 or 'all'")
        if min(self.seeds, self.episodes_per_task, self.pool_episodes_per_task, self.n_boot) < 1:
            raise ConfigError(
                f"study.seeds={self.seeds}, episodes_per_task={self.episodes_per_task}, "
                f"pool_episodes_per_task={self.pool_episodes_per_task}, n_boot={self.n_boot} must be >= 1"
            )
        if not 0.0 <= self.demo_fraction <= 1.0:
            raise ConfigError(f"study.demo_fraction={self.demo_fraction} must be within [0, 1]")


@dataclass
class Config:
    """Everything one run needs; each section configures one stage. `preset`: the preset (name or
    path) it was loaded from, recorded with the runs for provenance; not a setting, so two configs
    that differ in it alone are the same settings (`settings_dict`)."""

    preset: str | None = None
    collect: CollectConfig = field(default_factory=CollectConfig)
    data: DataConfig = field(default_factory=DataConfig)
    lam: LAMConfig = field(default_factory=LAMConfig)
    lam_train: TrainConfig = field(default_factory=TrainConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    pretrain: TrainConfig = field(default_factory=TrainConfig)
    finetune: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    study: StudyConfig = field(default_factory=StudyConfig)


def require_same(section: str, asked, used, keys, why: str) -> None:
    """A `ConfigError` naming every key of `keys` whose value in `asked` (the run's config) differs
    from `used` (what the stage really uses): an override the stage cannot honour is an error,
    not silently ignored. Equal values are fine."""
    a, u = dataclasses.asdict(asked), dataclasses.asdict(used)
    bad = [k for k in keys if a[k] != u[k]]
    if bad:
        listing = ", ".join(f"{section}.{k}={a[k]!r} (used: {u[k]!r})" for k in bad)
        raise ConfigError(f"{listing}: {why}")


# ---------------------------------------------------------------- loading


def config_dir() -> Path:
    """`$UNILACT_CONFIG_DIR`, else the `configs/` folder of this source checkout."""
    env = os.environ.get("UNILACT_CONFIG_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "configs"


def preset_names() -> list[str]:
    return sorted(p.stem for p in config_dir().glob("*.yaml"))


def load_config(preset: str | None = "cpu", overrides: list[str] | None = None) -> Config:
    """Defaults <- preset YAML (a name in configs/ or a path) <- `section.field=value` overrides."""
    raw = _read_preset(preset, seen=()) if preset else {}
    for item in overrides or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} is not of the form section.field=value")
        _set_dotted(raw, key.strip(), yaml.safe_load(value), source=f"override {item!r}")
    if preset and "preset" not in raw:  # a resolved config.yaml loaded as a preset keeps the name it records
        raw["preset"] = str(preset)
    return from_dict(Config, raw, source=f"preset {preset!r}" if preset else "defaults")


def _read_preset(preset: str, seen: tuple[str, ...]) -> dict:
    path = Path(preset)
    if path.suffix not in (".yaml", ".yml"):
        path = config_dir() / f"{preset}.yaml"
    if not path.is_file():
        names = preset_names()
        raise ConfigError(f"unknown preset {preset!r}{did_you_mean(preset, names)} (presets: {', '.join(names)})")
    if str(path) in seen:
        raise ConfigError(f"{path}: 'extends' makes a cycle: {' -> '.join(seen)}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a preset must be a mapping of sections, got {type(data).__name__}")
    parent = data.pop("extends", None)
    base = _read_preset(parent, seen + (str(path),)) if parent else {}
    return _merge(base, data)


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _set_dotted(raw: dict, key: str, value: Any, source: str) -> None:
    parts = key.split(".")
    node = raw
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{source}: {p!r} is not a section")
    node[parts[-1]] = value


def from_dict(cls: type, data: Any, source: str, prefix: str = ""):
    """Build dataclass `cls` from a mapping, rejecting unknown keys and ill-typed values."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix.rstrip('.') or 'config'} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            full = [prefix + n for n in names]
            raise ConfigError(f"{source}: unknown key {prefix + key!r}{did_you_mean(prefix + key, full)}")
        kwargs[key] = _coerce(hints[key], value, source, prefix + key)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def _coerce(tp, value, source: str, key: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    bad = ConfigError(f"{source}: {key}={value!r} is not a valid {getattr(tp, '__name__', tp)}")
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, source, key + ".")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(arg, value, source, key)
            except ConfigError:
                continue
        raise bad
    if origin is list:
        if isinstance(value, str):  # `a,b,c` on the command line
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list):
            raise bad
        return [_coerce(args[0], v, source, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise bad
        return {_coerce(args[0], k, source, key): _coerce(args[1], v, source, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads `1e-4` (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise bad from None
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    raise ConfigError(f"{source}: {key}: unsupported config type {tp}")


def with_defaults(cls: type, data: dict | None) -> dict:
    """`data` (a section as an older run's config.yaml stored it) with every field it lacks set
    to `cls`'s default, recursively: a key added since then, at its default, is the same setting."""
    out, hints = dict(data or {}), typing.get_type_hints(cls)
    defaults = dataclasses.asdict(cls())
    for name in defaults:
        if name not in out:
            out[name] = defaults[name]
        elif dataclasses.is_dataclass(hints[name]) and isinstance(out[name], dict):
            out[name] = with_defaults(hints[name], out[name])
    return out


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def settings_dict(cfg_or_dict) -> dict:
    """A whole config (a `Config` or its dict) as settings: without `preset`, which names where the
    settings came from, not what they are."""
    d = to_dict(cfg_or_dict) if dataclasses.is_dataclass(cfg_or_dict) else dict(cfg_or_dict)
    d.pop("preset", None)
    return d


def dump_yaml(cfg) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
