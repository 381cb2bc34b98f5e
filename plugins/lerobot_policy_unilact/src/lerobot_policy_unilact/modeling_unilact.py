"""UniLACTPolicy: the UniLACT GPT (`unilact.models.policy.UniLACT`) behind LeRobot's policy API.

    policy = UniLACTPolicy(UniLACTConfig(run="runs/finetune", ...))      # or make_policy(cfg, ds_meta)
    loss, logs = policy.forward(batch)        # stage 3's loss (train.stage3.finetune_step_loss), latent
                                              # labels from the run's LAM (unilact.lerobot_labels)
    chunk = policy.predict_action_chunk(obs)  # (B, k, A) in dataset units, gripper as -1 / +1
    action = policy.select_action(obs)        # (B, A), one at a time from the chunk queue

A saved policy folder holds LeRobot's config.json and model.safetensors, and `unilact/`: the same
weights as a UniLACT run (`Policy.from_pretrained(OUT / "unilact")`). model.safetensors is in
UniLACT's own key layout (frozen text / image encoders left out, reloaded from their directories);
the arm-action statistics are buffers inside it, so the processors do no normalisation.
"""

from __future__ import annotations

import os
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_policy_unilact.configuration_unilact import UniLACTConfig, run_meta
from unilact.errors import ConfigError
from unilact.lerobot_batch import image_of, model_rgb, stage3_batch, task_texts
from unilact.models.policy import ACTION_HEAD, LatentSpec, UniLACT
from unilact.train.loop import decay_groups
from unilact.train.stage2 import load_weights, save_policy
from unilact.train.stage3 import MIN_STD, finetune_step_loss, finetune_targets

RUN_DIR = "unilact"  # the UniLACT run inside a saved policy folder
WEIGHTS = "model.safetensors"
_SAVED_BY_US = ("type", "policy", "latent", "action_dim", "chunk", "targets")  # save_policy writes these


class UniLACTPolicy(PreTrainedPolicy):
    config_class = UniLACTConfig
    name = "unilact"

    def __init__(self, config: UniLACTConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if config.run is None:
            raise ConfigError(
                "--policy.run is unset: name the UniLACT run to start from (a `unilact finetune` "
                "output, or a `unilact pretrain` output)"
            )
        meta = run_meta(config.run)
        action_dim = int(config.output_features["action"].shape[0])
        if config.chunk_size != meta["chunk"] and meta["stage"] != "pretrain":
            raise ConfigError(
                f"chunk_size={config.chunk_size}, but the run {config.run} predicts {meta['chunk']} actions"
            )
        self.model = build_model(meta, action_dim, config.chunk_size)
        new_head = meta["stage"] == "pretrain"  # stage 2 never trains the action head
        same_shape = (meta["action_dim"], meta["chunk"]) == (action_dim, config.chunk_size)
        load_weights(
            self.model, config.run, strict=same_shape and not new_head, leave_out=() if same_shape else ACTION_HEAD
        )
        if new_head:
            set_arm_stats(self.model, dataset_stats, config.run)
        self.labeller = None  # the labelling LAM: loaded here for lerobot-train, else at the first forward
        self.depth_metric = True
        if dataset_meta is not None and config.labelling_lam(meta):  # resolves latent_loss, lam, lam_offset
            self.setup_labels(dataset_meta)
        if config.decode is None:  # the action queries learn to read latents only from latent labels
            config.decode = self.model.latent is not None and (not new_head or config.latent_loss is not False)
        if config.augment_shift is None:
            config.augment_shift = int(meta["data"].get("augment_shift", 0))
        dataset = getattr(dataset_meta, "root", None)
        self.meta = {k: v for k, v in meta.items() if k not in _SAVED_BY_US}
        if dataset is not None:
            self.meta.update(dataset=str(Path(dataset).resolve()))
        self.resolution = int(meta["resolution"])
        self.label_set = meta.get("label_set")
        self.targets = finetune_targets(self.model)
        self.steps = 0  # training forwards: the fine-tuning target round robin and the shift's seed
        self.reset()

    # ---- inference

    def reset(self) -> None:
        self._queue: deque[torch.Tensor] = deque(maxlen=self.config.n_action_steps)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, **kwargs) -> torch.Tensor:
        """Observation batch -> (B, k, A) actions, exactly `unilact.policy.Policy.act`'s."""
        self.eval()
        images = image_of(batch, self.config.image_key)
        rgb = model_rgb(images, self.resolution).to(self.device)
        texts = task_texts(batch, len(rgb), self.config.task_map)
        out = self.model.generate(rgb, texts, decode=self.config.decode)
        return self.model.actions(out).float()

    @torch.no_grad()
    def select_action(self, batch: dict, **kwargs) -> torch.Tensor:
        """(B, A): the next action of the current chunk; a new chunk every n_action_steps."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]  # (B, n, A)
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()

    # ---- training

    def setup_labels(self, dataset_meta=None) -> None:
        """Load the labelling LAM; check it fits the GPT and (given LeRobot's dataset metadata) that
        the dataset has its depth map and that H in the dataset's frames is `lam_offset`."""
        from unilact.lerobot_labels import BatchLabeller

        cfg = self.config
        labeller = BatchLabeller(cfg.lam, self.device)
        check_lam_fits(labeller, self.model.latent, cfg.lam)
        if cfg.depth_key is None:
            cfg.depth_key = f"{cfg.image_key}_depth"
        features = getattr(dataset_meta, "features", None)
        if features is not None:
            if labeller.needs_depth and cfg.depth_key not in features:
                raise ConfigError(
                    f"the LAM {cfg.lam} reads depth and the dataset has no {cfg.depth_key!r} (its "
                    f"features: {sorted(features)}); name it with --policy.depth_key"
                )
            h = labeller.offset(dataset_meta.fps)
            if h != cfg.lam_offset:
                raise ConfigError(
                    f"the LAM {cfg.lam} labels pairs {h} frames apart at this dataset's "
                    f"{dataset_meta.fps} fps, but lam_offset={cfg.lam_offset}: set --policy.lam_offset={h}"
                )
            info = (features.get(cfg.depth_key) or {}).get("info") or {}
            self.depth_metric = bool(info.get("is_metric", True))
        self.labeller = labeller

    def latent_targets(self, batch: dict) -> tuple[list[str], int, dict | None, torch.Tensor | None]:
        """(label names, N, labels {name: (B, N)} or None, labelled (B,) or None) for stage3_batch."""
        if self.model.latent is None:
            return [], 0, None, None
        names = {c: f"{self.label_set}/z_{c}" for c in self.model.latent.sizes}
        if self.labeller is None and self.config.labelling_lam():
            self.setup_labels()
        if self.labeller is None:
            return list(names.values()), self.model.latent.queries, None, None
        if self.labeller.device != self.device:  # LeRobot moves the policy after building it
            self.labeller.to(self.device)
        codes, labelled = self.labeller(batch, self.config.image_key, self.config.depth_key, self.depth_metric)
        labels = {n: codes[c] for c, n in names.items()}
        return list(names.values()), self.model.latent.queries, labels, labelled

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Stage 3's loss on a LeRobot batch: arm L1 + gripper BCE + the latent loss on the LAM's labels
        of (o_t, o_{t+H}) (with `latent_loss`; without it every frame counts as one without labels,
        its action queries blocked from the latents)."""
        rng = np.random.default_rng(self.steps) if self.training else None
        shift = self.config.augment_shift if self.training else 0
        names, queries, labels, labelled = self.latent_targets(batch)
        b = stage3_batch(
            batch,
            self.config.image_key,
            self.resolution,
            names,
            queries,
            shift,
            rng,
            self.config.task_map,
            labels,
            labelled,
        )
        b["rgb"] = b["rgb"].to(self.device)
        loss, logs = finetune_step_loss(self.model, b, self.steps, self.label_set, self.targets, self.model.cfg)
        if self.training:
            self.steps += 1
        return loss, logs

    def get_optim_params(self) -> list[dict]:
        decay, no_decay = decay_groups(self.model)
        return [
            {"params": decay, "weight_decay": self.config.optimizer_weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]

    @property
    def device(self) -> torch.device:
        return self.model.arm_std.device

    # ---- saving and loading (LeRobot's save_pretrained / from_pretrained layout)

    def _save_pretrained(self, save_directory: Path) -> None:
        save_directory = Path(save_directory)
        run, self.config.run = self.config.run, RUN_DIR  # saved relative: the folder is self-contained
        try:
            self.config._save_pretrained(save_directory)
        finally:
            self.config.run = run
        meta = {
            **self.meta,
            "stage": "finetune" if self.steps or self.meta.get("stage") == "finetune" else self.meta["stage"],
        }
        meta["lerobot"] = {"steps": self.steps + int(self.meta.get("lerobot", {}).get("steps", 0))}
        save_policy(self.model, save_directory / RUN_DIR, meta)
        link_or_copy(save_directory / RUN_DIR / WEIGHTS, save_directory / WEIGHTS)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: UniLACTConfig | None = None, **kwargs):
        folder = Path(pretrained_name_or_path)
        if not (folder / RUN_DIR / "config.json").is_file():
            raise ConfigError(
                f"{folder}: not a saved UniLACT policy ({RUN_DIR}/config.json missing); write one with "
                "`unilact export-lerobot RUN OUT` or lerobot-train --policy.type=unilact"
            )
        if config is None:
            config = UniLACTConfig.from_pretrained(folder)
        config.run = str(folder / RUN_DIR)
        return super().from_pretrained(folder, config=config, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model: UniLACTPolicy, model_file: str, map_location: str, strict: bool):
        load_weights(model.model, Path(model_file).parent)  # our key layout, strict: every tensor must fit
        return model.to(map_location)


def build_model(meta: dict, action_dim: int, chunk: int) -> UniLACT:
    """The run's GPT with an action head for (action_dim, chunk) (`train.stage2.build_policy`)."""
    from unilact.config import PolicyConfig

    latent = LatentSpec(**meta["latent"]) if meta["latent"] else None
    return UniLACT(PolicyConfig(**meta["policy"]), latent, action_dim, chunk, meta["targets"])


def check_lam_fits(labeller, latent: LatentSpec, lam) -> None:
    """The labelling LAM must give the codes the GPT predicts, N per frame, from codebooks of its sizes."""
    cfg = labeller.model.cfg
    sizes = {c: cfg.unified_codebook_size if c == "unified" else cfg.codebook_size for c in labeller.code_names}
    wanted = dict(latent.sizes)
    if cfg.queries != latent.queries or any(sizes.get(c) != n for c, n in wanted.items()):
        raise ConfigError(
            f"the LAM {lam} gives {cfg.queries} codes per frame of {sizes}, but the policy predicts "
            f"{latent.queries} of {wanted}: --policy.lam must be the LAM its latents came from"
        )


def set_arm_stats(model: UniLACT, dataset_stats: dict | None, run) -> None:
    """A new action head's arm normalisation from LeRobot's dataset statistics (`train.stage3.arm_stats`
    fits them on the fine-tuning demos; here: every frame of the dataset LeRobot trains on)."""
    if not dataset_stats or "action" not in dataset_stats:
        raise ConfigError(
            f"{run} is a pretrain run: its new action head needs the dataset's action statistics "
            "(meta/stats.json 'action'), which LeRobot did not pass"
        )
    mean = torch.as_tensor(np.asarray(dataset_stats["action"]["mean"]), dtype=torch.float32).flatten()
    std = torch.as_tensor(np.asarray(dataset_stats["action"]["std"]), dtype=torch.float32).flatten()
    g = model.gripper_dim
    if g is not None:
        keep = [i for i in range(len(mean)) if i != g]
        mean, std = mean[keep], std[keep]
    model.arm_mean.copy_(mean)
    model.arm_std.copy_(std.clamp(min=MIN_STD))


def link_or_copy(src: Path, dst: Path) -> None:
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)  # one file on disk for both layouts
    except OSError:
        shutil.copyfile(src, dst)
