"""UniLACT as a LeRobot policy (docs/lerobot.md).

LeRobot imports this package at start-up (`register_third_party_plugins`: a distribution named
`lerobot_policy_*`); importing it registers `--policy.type=unilact`. LeRobot's factory then finds
`UniLACTPolicy` in `modeling_unilact` and `make_unilact_pre_post_processors` in `processor_unilact`.
"""

from lerobot_policy_unilact.configuration_unilact import UniLACTConfig

__all__ = ["UniLACTConfig"]
