"""experiments/policy-ceiling/diagnose_policy.py's reach diagnostic: a hand's error split along and across the camera's ray."""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "policy-ceiling"))
from diagnose_policy import miss_summary, one_view_ceiling, split_error  # noqa: E402

EYE = np.array([0.84, 0.32, 0.60])  # the `near` camera
GOAL = np.array([0.05, 0.85, 0.15])


def test_an_error_along_the_ray_is_depth_only():
    ray = (GOAL - EYE) / np.linalg.norm(GOAL - EYE)
    parts = split_error(0.07 * ray, GOAL, EYE)
    assert parts["along"] == pytest.approx(0.07)
    assert parts["right"] == pytest.approx(0.0, abs=1e-12) and parts["up"] == pytest.approx(0.0, abs=1e-12)


def test_a_hand_straight_above_the_goal_is_up_in_the_image_and_nearer():
    parts = split_error(np.array([0.0, 0.0, 0.05]), GOAL, EYE)
    assert parts["up"] > 0.04  # the camera looks down ~29 degrees: mostly across the ray, upwards
    assert parts["along"] < 0  # and towards the camera
    assert abs(parts["right"]) < 1e-12
    assert np.linalg.norm(list(parts.values())) == pytest.approx(0.05)


def test_the_parts_are_an_orthonormal_split():
    rng = np.random.default_rng(0)
    for err in rng.normal(size=(5, 3)):
        assert np.linalg.norm(list(split_error(err, GOAL, EYE).values())) == pytest.approx(np.linalg.norm(err))


def _stub_env(low, high, eye=EYE, look=(0.0, 0.7, 0.1)):
    """What one_view_ceiling reads of a TaskEnv: the camera's axes, fovy, the layout box."""
    fwd = (np.asarray(look) - eye) / np.linalg.norm(np.asarray(look) - eye)
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    up = np.cross(right / np.linalg.norm(right), fwd)
    cam = SimpleNamespace(forward=fwd, up=up)
    space = SimpleNamespace(low=np.r_[np.zeros(3), low], high=np.r_[np.zeros(3), high])
    model = SimpleNamespace(vis=SimpleNamespace(global_=SimpleNamespace(fovy=45.0)))
    return SimpleNamespace(
        camera=SimpleNamespace(renderer=SimpleNamespace(scene=SimpleNamespace(camera=[cam]))),
        env=SimpleNamespace(_random_reset_space=space, model=model),
    )


def test_a_small_goal_box_is_always_found():
    env = _stub_env([0.0, 0.8, 0.1], [0.02, 0.82, 0.12])
    assert one_view_ceiling(env, EYE, n=20_000)["success"] == 1.0


def test_without_the_image_position_the_guess_is_the_box_centre():
    env = _stub_env([-0.1, 0.8, 0.05], [0.1, 0.9, 0.3])  # reach-v3's goal box
    blind = one_view_ceiling(env, EYE, n=40_000, bin_px=1e9)  # one image cell for every goal
    assert blind["success"] == pytest.approx(blind["box_centre_success"], abs=0.02)
    seen = one_view_ceiling(env, EYE, n=40_000, bin_px=1.0)
    assert seen["success"] > blind["success"] + 0.3  # the image position says most of where the goal is


def test_the_miss_statistics_cover_the_failures_only_and_none_without_failures():
    row = {"min_dist": 0.02, "along": 0.01, "right": -0.01, "up": 0.0}
    rows = [{"success": True, **row}, {"success": False, **row, "min_dist": 0.3, "along": -0.2}]
    med, mean = miss_summary(rows)
    assert med["min_dist"] == pytest.approx(0.3) and mean["along"] == pytest.approx(-0.2)
    assert miss_summary([rows[0]]) == (None, None)  # not the successes' errors under the failures' name
