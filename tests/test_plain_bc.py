"""The reference BC's acting (experiments/plain-bc-reference/plain_bc.py): how a regressed gripper becomes ±1."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "plain-bc-reference"))
from plain_bc import BCPolicy, PlainBC  # noqa: E402


class FixedGripper(PlainBC):
    """A PlainBC whose every action is zero but the gripper, which is `value`."""

    def __init__(self, value: float, loss: str):
        super().__init__(["push-v3"], chunk=5, action_dim=4)
        self.value, self.loss = value, loss
        self.arm_mean, self.arm_std = torch.zeros(3), torch.ones(3)

    def forward(self, rgb, task_ids):
        out = torch.zeros(len(rgb), self.chunk, self.action_dim)
        out[..., -1] = self.value
        return out


@pytest.mark.parametrize(
    "value, loss, expected",
    [
        (0.0, "l1", -1.0),  # push / pick-place experts open at exactly 0: must stay open
        (0.02, "l1", -1.0),  # L1 noise around the open value: still open (closed with threshold 0)
        (0.6, "l1", 1.0),  # push's closing value
        (0.45, "l1", 1.0),
        (-0.1, "gpt", -1.0),  # a logit: closes above 0
        (0.1, "gpt", 1.0),
    ],
)
def test_gripper_binarised_between_the_experts_open_and_closed_values(value, loss, expected):
    policy = BCPolicy(FixedGripper(value, loss), {"push the puck": "push-v3"}, resolution=64, gripper_threshold=0.3)
    actions = policy.act(np.zeros((2, 64, 64, 3), np.uint8), "push the puck")
    assert actions.shape == (2, 5, 4)
    assert np.all(actions[..., -1] == expected)
    assert np.all(actions[..., :3] == 0.0)
