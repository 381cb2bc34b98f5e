import mujoco
import numpy as np
import pytest

from unilact.errors import ConfigError
from unilact.sim.metaworld import MT10, TaskEnv, check_camera, resolve_tasks


def test_resolve_tasks():
    assert resolve_tasks("mt10") == list(MT10)
    assert resolve_tasks("reach,push-v3") == ["reach-v3", "push-v3"]
    assert resolve_tasks(["mt10", "hammer"])[-1] == "hammer-v3"
    with pytest.raises(ConfigError, match=r"unknown Meta-World task 'pick-plac'.*'pick-place-v3'"):
        resolve_tasks("pick-plac")


def test_unknown_camera():
    with pytest.raises(ConfigError, match=r"unknown camera 'corner5'.*did you mean"):
        check_camera("corner5")


@pytest.fixture(scope="module")
def push_env():
    env = TaskEnv("push-v3", "workspace", 64)
    yield env
    env.close()


def test_fast_depth_matches_mujoco_renderer(push_env):
    """Our one-pass RGB-D equals mujoco.Renderer's own depth mode on the same state."""
    push_env.reset(3)
    rgb, depth = push_env.render()
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
    ref = mujoco.Renderer(push_env.env.model, 64, 64)
    ref.enable_depth_rendering()
    ref.update_scene(push_env.env.data, camera=push_env.camera.camera)
    expected = ref.render()
    ref.close()
    near = expected < 5  # the background is ~80 m away and compared only loosely
    assert near.mean() > 0.5
    np.testing.assert_allclose(depth[near], expected[near], atol=2e-3)
    assert (depth[~near] > 5).all()


def test_layouts_repeat_per_seed_and_differ_across_seeds(push_env):
    a = push_env.reset(11).copy()
    b = push_env.reset(12).copy()
    a2 = push_env.reset(11).copy()
    np.testing.assert_array_equal(a, a2)
    assert not np.allclose(a[36:], b[36:])  # goal position differs


def test_goal_marker_is_placed_at_reset(push_env):
    """Frame 0 must show this episode's goal, not the previous one's (Meta-World moves it in step())."""
    push_env.reset(5)
    push_env.reset(6)
    goal = push_env.env.data.site("goal").xpos
    np.testing.assert_allclose(goal, push_env.env._target_pos, atol=1e-6)


def test_expert_solves_drawer_close():
    env = TaskEnv("drawer-close-v3", "corner4", 32)
    state = env.reset(0)
    ok = False
    for _ in range(200):
        state, ok = env.step(env.expert_action(state))
        if ok:
            break
    env.close()
    assert ok
