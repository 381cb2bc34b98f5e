"""The processors of `--policy.type=unilact`: renaming, batching and device placement only.

Nothing is normalised here: a UniLACT policy carries its own arm-action statistics in its weights
and returns actions in dataset units, and its frames go in as the cache holds them (resized inside
the policy, `unilact.lerobot_batch.model_rgb`). The normaliser and unnormaliser steps map every
feature type to IDENTITY (`UniLACTConfig.normalization_mapping`); they exist because
`lerobot-train --policy.path` overrides steps of those names. `--rename_map` maps other keys onto the policy's
`image_key` (LeRobot's Meta-World env emits `observation.image`).
"""

from __future__ import annotations

from typing import Any

from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_policy_unilact.configuration_unilact import UniLACTConfig


def make_unilact_pre_post_processors(
    config: UniLACTConfig, dataset_stats: dict | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """-> (pre-processor, post-processor); they change no value (see the module docstring)."""
    features = {**config.input_features, **config.output_features}
    identity = dict(norm_map=config.normalization_mapping, stats=dataset_stats)
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[
            RenameObservationsProcessorStep(rename_map={}),
            AddBatchDimensionProcessorStep(),
            DeviceProcessorStep(device=config.device),
            NormalizerProcessorStep(features=features, **identity),
        ],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME,
    )
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[
            UnnormalizerProcessorStep(features=config.output_features, **identity),
            DeviceProcessorStep(device="cpu"),
        ],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
