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
    cfg = plugin.UniLACTConfig(
        chunk_size=5,
        device="cpu",
        input_features={
            CAM: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 128, 128)),
            f"{CAM}_depth": PolicyFeature(type=FeatureType.VISUAL, shape=(1, 128, 128)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
    )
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


@pytest.mark.parametrize(
    "mode", ["unilarn", "rgb"]
)  # the depth path; the RGB path (the tiny unilarn's z_rgb is constant)
def test_batch_labels_are_the_cache_s_labels(data_and_lam, tmp_path, mode):
    """The plugin's latent labels: the LAM run on a LeRobot batch of (o_t, o_{t+H}) pairs gives every
    frame the label `unilact label` stored in the cache, and -1 where LeRobot padded t+H."""
    from test_stage1 import tiny_cfg
    from unilact.data.lerobot import LeRobotDataset
    from unilact.data.media import depth_to_mm
    from unilact.lerobot_labels import BatchLabeller
    from unilact.train.stage1 import label_dataset, train_lam

    dataset, lam = data_and_lam
    if mode != "unilarn":
        lam = train_lam(dataset, tmp_path / "lam", tiny_cfg(mode=mode, steps=3, holdout=0.0), progress=False)
    cache = label_dataset(lam, dataset, progress=False, label_set="cached")
    labeller = BatchLabeller(lam)
    h = labeller.offset(cache.fps)
    assert labeller.needs_depth == (mode == "unilarn") and h == cache.label_set("cached")["frame_offset"]
    ep = LeRobotDataset(dataset).episode(1)  # decoded as LeRobot decodes it: RGB video, millimetre PNG
    t = len(ep.rgb)
    pair = np.stack([np.arange(t), np.minimum(np.arange(t) + h, t - 1)], 1)  # LeRobot clamps, then pads
    pad = torch.from_numpy(np.stack([np.zeros(t, bool), np.arange(t) + h >= t], 1))
    rgb = torch.from_numpy(ep.rgb[pair]).permute(0, 1, 4, 2, 3).float() / 255.0  # (T, 2, 3, H, W)
    depth = torch.from_numpy(depth_to_mm(ep.depth, 10.0).astype(np.int16)[pair])[:, :, None]  # (T, 2, 1, H, W)
    batch = {CAM: rgb, f"{CAM}_depth": depth, f"{CAM}_is_pad": pad, f"{CAM}_depth_is_pad": pad}
    labels, valid = labeller(batch, CAM, f"{CAM}_depth")
    start = cache.episodes[1]["start"]
    assert valid.tolist() == (np.arange(t) + h < t).tolist() and valid.sum() == t - h
    code = "depth" if mode == "unilarn" else "rgb"
    assert len(np.unique(labels[code][valid].numpy())) > 4  # codes that vary, so agreeing means something
    for code in labeller.code_names:
        cached = np.asarray(cache.labels(f"cached/z_{code}"))[start : start + t]
        assert np.array_equal(labels[code].numpy(), cached), code
    if labeller.needs_depth:
        with pytest.raises(ConfigError, match="depth"):
            labeller({CAM: rgb}, CAM, None)
    with pytest.raises(ConfigError, match="observation_delta_indices"):
        labeller({CAM: rgb[:, 0]}, CAM, f"{CAM}_depth")


def test_stage3_batch_takes_labels_and_the_current_frame():
    b, k = 2, 3
    rgb = torch.rand(b, 2, 3, 32, 32)
    batch = {CAM: rgb, "task": ["a", "b"], "action": torch.randn(b, k, 4)}
    labels = {"set/z_unified": torch.tensor([[1, 2], [-1, -1]])}
    out = stage3_batch(batch, CAM, 16, ["set/z_unified"], 2, labels=labels, labelled=torch.tensor([True, False]))
    assert torch.equal(out["rgb"], model_rgb(rgb[:, 0], 16))  # o_t, never o_{t+H}
    assert out["targets"]["set/z_unified"] is labels["set/z_unified"]
    assert out["latent_valid"].tolist() == [True, False]


def test_latent_loss_resolves_its_lam_with_lerobot(tmp_path):
    """With latents, the config asks LeRobot for (o_t, o_{t+H}) and names the LAM it labels with; a
    missing LAM is an error naming it and the way out; no latents: the current frame only."""
    pytest.importorskip("lerobot")
    plugin = pytest.importorskip("lerobot_policy_unilact")
    import json

    lam, run = tmp_path / "lam", tmp_path / "run"
    for d in (lam, run):
        d.mkdir()
        (d / "model.safetensors").write_bytes(b"")
    (lam / "config.json").write_text(json.dumps({"type": "unilarn", "frame_offset": 7}))
    meta = {"type": "unilact_policy", "chunk": 5, "latent": {"mode": "unilarn", "queries": 4, "sizes": {}}}
    (run / "config.json").write_text(json.dumps({**meta, "lam": str(lam)}))
    cfg = plugin.UniLACTConfig(run=str(run))
    assert cfg.observation_delta_indices == [0, 7] and cfg.latent_loss and cfg.lam == str(lam.resolve())
    assert plugin.UniLACTConfig(run=str(run), latent_loss=False).observation_delta_indices is None
    saved = plugin.UniLACTConfig(run=run.name, chunk_size=5)  # a saved policy's config: run relative to its folder
    saved.pretrained_path = tmp_path  # what --policy.path sets
    assert saved.observation_delta_indices == [0, 7]
    (run / "config.json").write_text(json.dumps({**meta, "lam": str(tmp_path / "gone")}))
    with pytest.raises(ConfigError, match="gone.*--policy.lam.*latent_loss=false"):
        plugin.UniLACTConfig(run=str(run)).labelling_lam()
    (run / "config.json").write_text(json.dumps({**meta, "latent": None}))
    assert plugin.UniLACTConfig(run=str(run)).observation_delta_indices is None
    with pytest.raises(ConfigError, match="no latents"):
        plugin.UniLACTConfig(run=str(run), latent_loss=True).labelling_lam()


def test_processors_change_no_value_with_lerobot():
    """The processors rename, batch and place only; their (un)normaliser steps, which `lerobot-train
    --policy.path` overrides by name, map every feature type to IDENTITY even given statistics."""
    pytest.importorskip("lerobot")
    plugin = pytest.importorskip("lerobot_policy_unilact")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot_policy_unilact.processor_unilact import make_unilact_pre_post_processors

    cfg = plugin.UniLACTConfig(
        chunk_size=5,
        device="cpu",
        input_features={CAM: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 8, 8))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
    )
    stats = {
        CAM: {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.1)},
        "action": {"mean": np.ones(4), "std": np.full(4, 2.0)},
    }
    pre, post = make_unilact_pre_post_processors(cfg, dataset_stats=stats)
    names = [type(s).__name__ for s in pre.steps] + [type(s).__name__ for s in post.steps]
    assert "NormalizerProcessorStep" in names and "UnnormalizerProcessorStep" in names
    image, action = torch.rand(3, 8, 8), torch.randn(1, 4)
    assert torch.equal(pre({CAM: image, "task": "push"})[CAM][0], image)
    assert torch.equal(post(action), action)
