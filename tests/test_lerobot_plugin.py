"""The LeRobot policy plugin (docs/lerobot.md): the key mapping runs without LeRobot; the config
and policy parts run only where LeRobot and the plugin are installed (scripts/check_lerobot_plugin.sh)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unilact.data.cache import resize_rgb
from unilact.errors import ConfigError
from unilact.lerobot_batch import choose_image_key, frames_uint8, model_rgb, stage3_batch, task_texts

CAM = "observation.images.corner2_lerobot"
FEATURES = {CAM: (3, 128, 128), f"{CAM}_depth": (1, 128, 128), "observation.state": (39,)}


def test_image_key_is_the_only_rgb_camera_or_the_named_one():
    assert choose_image_key(FEATURES, None) == CAM
    assert choose_image_key({"observation.image": (3, 480, 480)}, None) == "observation.image"
    assert choose_image_key(FEATURES, CAM) == CAM
    with pytest.raises(ConfigError, match="observation.images.top"):
        choose_image_key(FEATURES, "observation.images.top")
    with pytest.raises(ConfigError, match="2 RGB cameras"):
        choose_image_key({CAM: (3, 8, 8), "observation.images.wrist": (8, 8, 3)}, None)


def test_frames_are_the_cache_s_frames():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    images = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0  # LeRobot: (B, 3, H, W) in [0, 1]
    assert np.array_equal(frames_uint8(images), frames)
    rgb = model_rgb(images, 16)
    assert rgb.dtype == torch.uint8 and rgb.shape == (2, 3, 16, 16)
    assert np.array_equal(rgb.permute(0, 2, 3, 1).numpy(), resize_rgb(frames, 16))
    shifted = model_rgb(images, 16, shift=3, rng=np.random.default_rng(1))
    assert shifted.shape == rgb.shape


def test_stage3_batch_maps_keys_and_padding():
    b, k = 3, 5
    batch = {
        CAM: torch.rand(b, 3, 32, 32),
        "task": ["push the puck", "open the drawer", "press the button"],
        "action": torch.randn(b, k, 4),
        "action_is_pad": torch.tensor([[False] * 5, [False] * 3 + [True] * 2, [False] * 5]),
    }
    out = stage3_batch(batch, CAM, 16, ["set/z_unified"], queries=8)
    assert out["rgb"].shape == (b, 3, 16, 16) and out["instruction"] == batch["task"]
    assert torch.equal(out["action_mask"], ~batch["action_is_pad"])
    assert torch.equal(out["actions"], batch["action"])
    assert out["targets"]["set/z_unified"].shape == (b, 8) and (out["targets"]["set/z_unified"] == -1).all()
    assert not out["latent_valid"].any()
    with pytest.raises(ConfigError, match="observation.images.top"):
        stage3_batch(batch, "observation.images.top", 16)
    assert task_texts({"task": "reach"}, 2) == ["reach", "reach"]


def test_config_and_processor_names_with_lerobot():
    pytest.importorskip("lerobot")
    plugin = pytest.importorskip("lerobot_policy_unilact")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.configs.types import FeatureType, PolicyFeature

    assert PreTrainedConfig.get_choice_class("unilact") is plugin.UniLACTConfig
    cfg = plugin.UniLACTConfig(chunk_size=5, device="cpu", input_features={
        CAM: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 128, 128)),
        f"{CAM}_depth": PolicyFeature(type=FeatureType.VISUAL, shape=(1, 128, 128)),
    }, output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))})  # fmt: skip
    cfg.validate_features()
    assert cfg.image_key == CAM and list(cfg.input_features) == [CAM]
    assert cfg.action_delta_indices == [0, 1, 2, 3, 4] and cfg.n_action_steps == 5
    cfg.image_key, cfg.input_features = "observation.images.top", {CAM: cfg.input_features[CAM]}
    with pytest.raises(ConfigError, match="observation.images.top"):
        cfg.validate_features()


def test_lerobot_camera_is_corner2_moved_and_upright():
    import mujoco

    from unilact.sim.metaworld import LEROBOT_CAMERA, LEROBOT_CORNER2_POS, TaskEnv

    env = TaskEnv("push", LEROBOT_CAMERA, 32)
    try:
        env.reset(0)
        rgb, depth = env.render()
        cam = mujoco.mj_name2id(env.env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        assert rgb.shape == (32, 32, 3) and depth.shape == (32, 32)
        assert np.allclose(env.env.model.cam_pos[cam], LEROBOT_CORNER2_POS)
        assert env.camera.flip and env.camera.effects
    finally:
        env.close()
