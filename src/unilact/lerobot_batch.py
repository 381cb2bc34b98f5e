"""LeRobot batches -> UniLACT's inputs, for the `lerobot_policy_unilact` plugin (docs/lerobot.md).

Nothing here imports LeRobot: the key mapping is tested in the main suite.

    LeRobot key                 shape, dtype                         UniLACT input
    observation.images.<cam>    (B, 3, H, W) float in [0, 1]         rgb (B, 3, S, S) uint8, resized as the cache does
    observation.image           (the key LeRobot's own envs emit)    (the same, after --rename_map)
    task                        list of B strings                    instruction
    action                      (B, k, A) float                      actions (B, k, A), stage 3's targets
    action_is_pad               (B, k) bool                          action_mask = ~action_is_pad

Depth (`observation.images.<cam>_depth`) and `observation.state` are never read: a UniLACT policy
acts from one RGB frame and the instruction.
"""

from __future__ import annotations

import numpy as np
import torch

from unilact.data.cache import resize_rgb
from unilact.data.windows import random_shift
from unilact.errors import ConfigError

ACTION, ACTION_PAD, TASK = "action", "action_is_pad", "task"
IMAGE_PREFIX = "observation.image"  # observation.image (envs) and observation.images.<cam> (datasets)


def is_rgb_key(key: str, shape) -> bool:
    """An RGB camera feature: an observation.image* key with 3 channels (depth has 1)."""
    return (
        key.startswith(IMAGE_PREFIX) and len(shape) == 3 and 3 in (shape[0], shape[-1]) and not key.endswith("_depth")
    )


def choose_image_key(features: dict[str, tuple], wanted: str | None) -> str:
    """The camera the policy reads: `wanted`, which must be among the `features` {key: shape}, or
    (None) the only RGB camera there. The error names the key and what there is."""
    rgb = [k for k, shape in features.items() if is_rgb_key(k, shape)]
    if wanted is not None:
        if wanted not in features:
            raise ConfigError(
                f"image_key {wanted!r} is not an image feature of the dataset / env; its RGB cameras: "
                f"{rgb}, its image features: {sorted(features)}"
            )
        return wanted
    if len(rgb) != 1:
        raise ConfigError(
            f"image_key is unset and the features hold {len(rgb)} RGB cameras {rgb}; name one with --policy.image_key"
        )
    return rgb[0]


def frames_uint8(images: torch.Tensor) -> np.ndarray:
    """LeRobot images (B, 3, H, W) float in [0, 1] (or uint8) -> (B, H, W, 3) uint8."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ConfigError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
    x = images.detach().to("cpu")
    if x.dtype != torch.uint8:
        x = (x.float() * 255.0).round().clamp(0, 255).to(torch.uint8)
    return x.permute(0, 2, 3, 1).contiguous().numpy()


def model_rgb(
    images: torch.Tensor, resolution: int, shift: int = 0, rng: np.random.Generator | None = None
) -> torch.Tensor:
    """(B, 3, H, W) LeRobot images -> (B, 3, S, S) uint8 as the training cache holds them (PIL
    antialiased bilinear, `resize_rgb`), with stage 3's random shift of `shift` pixels when given."""
    frames = resize_rgb(frames_uint8(images), resolution)  # (B, S, S, 3)
    if shift:
        frames = np.concatenate([random_shift([f[None]], shift, rng)[0] for f in frames])
    return torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))


def task_texts(batch: dict, n: int, task_map: dict[str, str] | None = None) -> list[str]:
    """The batch's instructions: LeRobot's `task` (a list of B strings, or one string), each
    replaced by `task_map[task]` where the map has it (`metaworld_task_map`)."""
    if TASK not in batch:
        raise ConfigError(f"the batch has no {TASK!r} key (the instruction); keys: {sorted(batch)}")
    task = batch[TASK]
    texts = [task] * n if isinstance(task, str) else list(task)
    if len(texts) != n:
        raise ConfigError(f"{len(texts)} task strings for {n} frames")
    return [task_map.get(t, t) for t in texts] if task_map else texts


def metaworld_task_map(descriptions: dict[str, str]) -> dict[str, str]:
    """{LeRobot's description of a Meta-World task: our first training paraphrase of it}, from
    LeRobot's {task: description} (lerobot/envs/metaworld_config.json, TASK_DESCRIPTIONS): its env
    sends "Push the puck to a goal" where our data says "push the puck to the goal"."""
    from unilact.sim.instructions import training_instructions

    return {text: training_instructions(task)[0] for task, text in descriptions.items()}


def image_of(batch: dict, image_key: str) -> torch.Tensor:
    if image_key not in batch:
        raise ConfigError(f"the batch has no {image_key!r} (the policy's image_key); keys: {sorted(batch)}")
    images = batch[image_key]
    return images[:, 0] if images.ndim == 5 else images  # (B, 2, 3, H, W) [o_t, o_{t+H}]: the current frame


def stage3_batch(
    batch: dict,
    image_key: str,
    resolution: int,
    label_names: list[str] = (),
    queries: int = 0,
    shift: int = 0,
    rng: np.random.Generator | None = None,
    task_map: dict[str, str] | None = None,
    labels: dict[str, torch.Tensor] | None = None,
    labelled: torch.Tensor | None = None,
) -> dict:
    """A LeRobot training batch -> the batch `train.stage3.finetune_step_loss` takes: rgb (B, 3, S, S)
    uint8, instruction, actions (B, k, A), action_mask (B, k), and the latent labels: `labels`
    {name: (B, N)} with `labelled` (B,) (`lerobot_labels.BatchLabeller`), or none (every code -1,
    latent_valid False: stage 3's loss for frames without labels, the action queries blocked from
    the latents); `label_names` / `queries`: the label arrays a latent policy reads, N codes each."""
    images = image_of(batch, image_key)
    if ACTION not in batch:
        raise ConfigError(f"the batch has no {ACTION!r} key; keys: {sorted(batch)}")
    actions = batch[ACTION]
    if actions.ndim == 2:  # (B, A): a chunk of one
        actions = actions[:, None]
    b, k = actions.shape[:2]
    pad = batch.get(ACTION_PAD)
    mask = torch.ones(b, k, dtype=torch.bool) if pad is None else ~pad.bool().reshape(b, k)
    device = actions.device
    if labels is None:
        labels = {name: torch.full((b, queries), -1, dtype=torch.long, device=device) for name in label_names}
        labelled = torch.zeros(b, dtype=torch.bool, device=device)
    return {
        "rgb": model_rgb(images, resolution, shift, rng).to(device),
        "instruction": task_texts(batch, b, task_map),
        "actions": actions.float(),
        "action_mask": mask.to(device),
        "latent_valid": labelled.to(device),
        "targets": labels,
    }
