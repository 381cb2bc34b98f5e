"""`unilact export-lerobot RUN OUT`: a `unilact finetune` run as a LeRobot policy folder.

OUT is what LeRobot's `save_pretrained` writes (config.json, model.safetensors, the processors'
policy_preprocessor.json / policy_postprocessor.json) plus `unilact/`, the run itself, so that
`lerobot-eval --policy.path=OUT` and `Policy.from_pretrained(OUT / "unilact")` load the same
weights. It needs LeRobot and the plugin (plugins/lerobot_policy_unilact, docs/lerobot.md).
"""

from __future__ import annotations

import json
from pathlib import Path

from unilact.errors import ConfigError, UnilactError
from unilact.lerobot_batch import ACTION, choose_image_key, is_rgb_key


def dataset_features(run_meta: dict) -> dict[str, tuple]:
    """The RGB camera features {key: (3, H, W)} of the run's dataset (its meta/info.json)."""
    dataset = run_meta.get("dataset")
    info = Path(dataset) / "meta/info.json" if dataset else None
    if info is None or not info.is_file():
        return {}
    features = json.loads(info.read_text())["features"]
    out = {}
    for key, ft in features.items():
        shape = tuple(ft.get("shape", ()))
        if is_rgb_key(key, shape):
            out[key] = (3, *shape[:2]) if shape[-1] == 3 else shape
    return out


def export_lerobot(
    run: str | Path, out: str | Path, image_key: str | None = None, n_action_steps: int | None = None
) -> Path:
    """Write the LeRobot policy folder `out` for the fine-tuned run `run` -> out."""
    from unilact.train.stage2 import read_policy_meta

    try:
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot_policy_unilact import UniLACTConfig
        from lerobot_policy_unilact.modeling_unilact import UniLACTPolicy
        from lerobot_policy_unilact.processor_unilact import make_unilact_pre_post_processors
    except ImportError as e:
        raise UnilactError(
            f"export-lerobot needs LeRobot and the plugin ({e}); install both into one venv: "
            "pip install -e plugins/lerobot_policy_unilact (docs/lerobot.md)"
        ) from None
    meta = read_policy_meta(run)
    if meta.get("stage") != "finetune":
        raise ConfigError(
            f"{run}: a {meta.get('stage')!r} run has no trained action head; fine-tune it first "
            "(`unilact finetune --init`, or lerobot-train --policy.type=unilact --policy.run=RUN)"
        )
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out}: exists and is not empty; choose another OUT")
    cameras = dataset_features(meta)
    if image_key is not None and image_key not in cameras:
        cameras[image_key] = (3, meta["resolution"], meta["resolution"])
    key = choose_image_key(cameras, image_key)
    config = UniLACTConfig(
        run=str(run),
        image_key=key,
        n_action_steps=n_action_steps,
        device="cpu",
        input_features={key: PolicyFeature(type=FeatureType.VISUAL, shape=cameras[key])},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(meta["action_dim"],))},
    )
    policy = UniLACTPolicy(config)
    policy.save_pretrained(out)
    pre, post = make_unilact_pre_post_processors(config)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out
