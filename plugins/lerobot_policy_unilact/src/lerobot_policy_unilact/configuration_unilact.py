"""`--policy.type=unilact`: a UniLACT GPT policy inside LeRobot (docs/lerobot.md).

The architecture is never set here: it is the one of the UniLACT run the policy starts from,
`run` (a `unilact finetune` output, or a `unilact pretrain` output whose GPT is kept and whose
action head starts new). A saved policy carries that run inside its folder (`unilact/`), so
`--policy.path` needs nothing else.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from unilact.errors import ConfigError
from unilact.lerobot_batch import choose_image_key


@PreTrainedConfig.register_subclass("unilact")
@dataclass
class UniLACTConfig(PreTrainedConfig):
    """run: the UniLACT run directory to start from (required for a new policy).
    image_key: the RGB camera the policy reads (None: the dataset's only RGB camera); in LeRobot's
        own Meta-World env that frame is `observation.image`: map it with --rename_map.
    chunk_size: actions per prediction, k (None: the run's `data.action_chunk`; must equal it).
    n_action_steps: actions of each chunk executed before predicting again (None: all k, as
        `unilact eval`'s default `eval.execute`).
    decode: decode the latent tokens before acting (None: when the policy has latents and its
        action queries were trained to read them, i.e. not after fine-tuning a `pretrain` run here,
        where no latent labels reach the loss).
    augment_shift: stage 3's random shift in pixels (None: the run's `data.augment_shift`).
    latent_loss: train stage 3's latent loss too, from labels the LAM gives each (o_t, o_{t+H}) of the
        batch (`unilact.lerobot_labels`; None: when the run's GPT has latents). LeRobot then loads
        every observation at t and t+H (`observation_delta_indices` [0, H]).
    lam: the LAM run that labels (None: the one the run's labels came from, its config.json `lam`).
    lam_offset: H in frames of the dataset (None: the LAM's own; set it for a dataset at another fps).
    depth_key: the depth map a depth-aware LAM reads (None: `<image_key>_depth`).
    task_map: {task string LeRobot sends: the instruction given to the policy instead} (None:
        LeRobot's Meta-World task descriptions -> our first training paraphrase of each task).
    normalization_mapping: every feature type IDENTITY: the policy normalises inside itself (the
        processors' normaliser steps are there only for lerobot-train --policy.path, which sets them).
    optimizer_* / scheduler_*: `unilact finetune`'s AdamW (betas 0.9, 0.95; decay on weight
        matrices only) with linear warm-up and cosine decay to lr * min_lr_ratio; the cpu preset's values.
    """

    run: str | None = None
    image_key: str | None = None
    chunk_size: int | None = None
    n_action_steps: int | None = None
    decode: bool | None = None
    augment_shift: int | None = None
    task_map: dict[str, str] | None = None
    latent_loss: bool | None = None
    lam: str | None = None
    lam_offset: int | None = None
    depth_key: str | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {t: NormalizationMode.IDENTITY for t in ("VISUAL", "STATE", "ACTION")}
    )

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 3000
    scheduler_min_lr_ratio: float = 0.1

    push_to_hub: bool = False  # LeRobot's default (True) would demand a --policy.repo_id

    def __post_init__(self):
        super().__post_init__()
        if self.chunk_size is None and self.run is not None:
            self.chunk_size = int(run_meta(self.run)["chunk"])
        if self.chunk_size is not None and self.n_action_steps is None:
            self.n_action_steps = self.chunk_size
        if self.chunk_size is not None and not 1 <= self.n_action_steps <= self.chunk_size:
            raise ConfigError(f"n_action_steps={self.n_action_steps} must be in 1..chunk_size={self.chunk_size}")
        if self.task_map is None:
            self.task_map = lerobot_metaworld_task_map()
        if self.n_obs_steps != 1:
            raise ConfigError(f"n_obs_steps={self.n_obs_steps}: a UniLACT policy reads the current frame only")

    def validate_features(self) -> None:
        """Keep the one camera the policy reads among the inputs (the error names a missing key)."""
        if not self.input_features:
            raise ConfigError("input_features is empty: build the policy from a dataset or an env")
        shapes = {k: tuple(ft.shape) for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL}
        self.image_key = choose_image_key(shapes, self.image_key)
        self.input_features = {self.image_key: self.input_features[self.image_key]}
        if "action" not in (self.output_features or {}):
            raise ConfigError(f"output_features has no 'action' (it has {sorted(self.output_features or {})})")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=(0.9, 0.95),
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.optimizer_lr * self.scheduler_min_lr_ratio,
        )

    def run_dir(self) -> str:
        """`run`; a saved policy's relative `unilact/` resolved against its folder (`pretrained_path`,
        set by `--policy.path` before LeRobot builds the dataset, i.e. before the policy resolves it)."""
        if self.run is None:
            raise ConfigError("set --policy.run (a UniLACT run)")
        if self.pretrained_path is not None and not Path(self.run).is_absolute():
            inside = Path(self.pretrained_path) / self.run
            if (inside / "config.json").is_file():
                return str(inside)
        return self.run

    def labelling_lam(self, meta: dict | None = None) -> str | None:
        """The LAM run the latent loss labels with (resolving `latent_loss`, `lam` and `lam_offset`),
        or None when there is no latent loss. `meta`: the run's config.json (default: read it)."""
        if self.latent_loss is False:
            return None
        meta = meta or run_meta(self.run_dir())
        if not meta.get("latent"):
            if self.latent_loss:
                raise ConfigError(f"latent_loss=true, but the run {self.run} has no latents (a no-latent policy)")
            self.latent_loss = False
            return None
        lam = self.lam or meta.get("lam")
        if lam is None or not (Path(lam) / "config.json").is_file():
            raise ConfigError(
                f"the latent loss labels with the LAM the run {self.run} was labelled with, {lam}, "
                "which is not a LAM run here: point --policy.lam at it, or train the action loss "
                "only with --policy.latent_loss=false"
            )
        self.latent_loss, self.lam = True, str(Path(lam).resolve())
        if self.lam_offset is None:
            self.lam_offset = int(read_json(Path(lam) / "config.json")["frame_offset"])
        return self.lam

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """[0, H] with the latent loss (the LAM labels (o_t, o_{t+H})), else the current frame only."""
        return [0, self.lam_offset] if self.labelling_lam() else None

    @property
    def action_delta_indices(self) -> list[int]:
        if self.chunk_size is None:
            raise ConfigError("set --policy.run (a UniLACT run) or --policy.chunk_size")
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: cannot read it ({e})") from None


def run_meta(run: str | Path) -> dict:
    """A UniLACT run's config.json (`train.stage2.read_policy_meta`: the error names the file)."""
    from unilact.train.stage2 import read_policy_meta

    return read_policy_meta(run)


def lerobot_metaworld_task_map() -> dict[str, str]:
    """LeRobot's Meta-World descriptions (envs/metaworld_config.json) -> our instructions."""
    from importlib.resources import files

    from unilact.lerobot_batch import metaworld_task_map

    config = json.loads(files("lerobot.envs").joinpath("metaworld_config.json").read_text())
    return metaworld_task_map(config["TASK_DESCRIPTIONS"])
