"""Play-like video: the scripted expert with motions that the current frame does not decide.

The paper's latent action model learns from teleoperated play (CALVIN) and many robots (OXE): what
happens next is not fixed by the current frame, so a decoder has to read the latent to know it. A
scripted expert is a function of the state, so its video lets a decoder predict o_{t+H} from o_t
alone. `Play` perturbs the expert the way a person playing would, without a policy of its own:

- temporally correlated noise on the arm (an Ornstein-Uhlenbeck process: it does not average out
  over the H steps of a latent, as per-step white noise does);
- detours: for a few dozen steps the hand moves to a random waypoint near it, the gripper kept or
  switched at random, then the expert takes over again (and recovers, or the attempt fails);
- pauses: the arm holds still for a few steps.

Every draw comes from the attempt's own generator, so an episode is reproducible from its seed.
"""

from __future__ import annotations

import numpy as np

HAND_LOW = np.array([-0.5, 0.40, 0.05])  # Meta-World's mocap box for the hand (metres)
HAND_HIGH = np.array([0.5, 1.0, 0.5])
DETOUR_GAIN = 10.0  # the experts' own proportional gain on a position error (action units per metre)


class Play:
    """Per-attempt perturber: `act(expert_action, state) -> executed action` in [-1, 1]."""

    def __init__(self, cfg, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.noise = np.zeros(3)
        self.mode, self.left, self.waypoint, self.grip = "expert", 0, None, 0.0

    def _ou(self) -> np.ndarray:
        theta = 1.0 / max(1, self.cfg.play_noise_steps)
        self.noise += -theta * self.noise + self.cfg.play_noise_std * np.sqrt(2 * theta) * self.rng.normal(size=3)
        return self.noise

    def _start(self, expert_action: np.ndarray, hand: np.ndarray) -> None:
        lo, hi = self.cfg.play_detour_steps
        u = self.rng.random()
        if u < self.cfg.play_detour_rate:
            offset = self.rng.uniform(-self.cfg.play_detour_m, self.cfg.play_detour_m, size=3)
            self.mode, self.waypoint = "detour", np.clip(hand + offset, HAND_LOW, HAND_HIGH)
            self.left = int(self.rng.integers(lo, hi + 1))
            self.grip = float(self.rng.choice([-1.0, 1.0])) if self.rng.random() < self.cfg.play_grip_switch else np.nan
        elif u < self.cfg.play_detour_rate + self.cfg.play_pause_rate:
            self.mode, self.left, self.grip = "pause", int(self.rng.integers(lo, hi + 1)) // 2, float(expert_action[3])

    def act(self, expert_action: np.ndarray, state: np.ndarray) -> np.ndarray:
        hand = np.asarray(state[:3], np.float64)
        if self.mode == "expert":
            self._start(expert_action, hand)
        action = np.array(expert_action, np.float64)
        if self.mode == "detour":
            action[:3] = DETOUR_GAIN * (self.waypoint - hand)
            if not np.isnan(self.grip):  # else the expert's own gripper command
                action[3] = self.grip
        elif self.mode == "pause":
            action[:3] = 0.0
            action[3] = self.grip
        if self.mode != "expert":
            self.left -= 1
            if self.left <= 0:
                self.mode = "expert"
        action[:3] += self._ou()
        return np.clip(action, -1.0, 1.0).astype(np.float32)
