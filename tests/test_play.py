"""Play-like video (`sim/play.py`): the expert perturbed by correlated noise, detours and pauses."""

import numpy as np
import pytest

from unilact.config import CollectConfig
from unilact.errors import ConfigError
from unilact.sim.collect import behaviour
from unilact.sim.play import Play


def rollout(cfg, seed=0, steps=400):
    """A point hand that moves by 0.01 m per action unit, an expert that heads for the origin."""
    play, hand, out = Play(cfg, np.random.default_rng(seed)), np.array([0.0, 0.7, 0.2]), []
    for _ in range(steps):
        expert = np.clip(np.r_[10 * (np.array([0.0, 0.7, 0.2]) - hand), 1.0], -1, 1).astype(np.float32)
        a = play.act(expert, np.r_[hand, np.zeros(36)])
        out.append((a, play.mode))
        hand = hand + 0.01 * a[:3]
    return out


def test_play_is_reproducible_bounded_and_leaves_the_expert():
    cfg = CollectConfig(video_behaviour="play")
    a, b = rollout(cfg, seed=3), rollout(cfg, seed=3)
    assert all(np.array_equal(x[0], y[0]) for x, y in zip(a, b, strict=True))
    actions = np.stack([x[0] for x in a])
    assert actions.min() >= -1 and actions.max() <= 1 and actions.dtype == np.float32
    modes = {m for _, m in a}
    assert {"expert", "detour"} <= modes  # 400 steps at a 1.5% rate: detours happen
    # an expert at rest (the hand on its target) would output 0: the perturbations move the arm
    assert np.abs(actions[:, :3]).mean() > 0.05
    assert not np.array_equal(actions, np.stack([x[0] for x in rollout(cfg, seed=4)]))


def test_the_arm_noise_is_correlated_in_time_so_it_survives_averaging_over_h():
    cfg = CollectConfig(video_behaviour="play", play_noise_std=0.1, play_noise_steps=15)
    play = Play(cfg, np.random.default_rng(0))
    x = np.stack([play._ou().copy() for _ in range(20000)])[:, 0]
    assert np.corrcoef(x[:-1], x[1:])[0, 1] > 0.9  # white noise would be ~0
    assert x.std() == pytest.approx(0.1, rel=0.2)
    h = 13  # the cpu presets' H: the mean over H steps keeps most of the noise
    assert x[: len(x) // h * h].reshape(-1, h).mean(1).std() > 0.6 * x.std()


def test_demos_stay_the_expert_and_video_follows_the_setting():
    cfg = CollectConfig(video_behaviour="play")
    assert behaviour(cfg, "demo") == "expert" and behaviour(cfg, "video") == "play"
    assert behaviour(CollectConfig(), "video") == "expert"
    with pytest.raises(ConfigError, match="video_behaviour"):
        CollectConfig(video_behaviour="random")
    with pytest.raises(ConfigError, match="play_detour_steps"):
        CollectConfig(play_detour_steps=[5, 2])
