"""DeLock as a LeRobot policy plugin: `--policy.type=delock_pi05` in lerobot-train / lerobot-eval.

LeRobot imports this package at start-up (its name starts with `lerobot_policy_`); importing the
configuration module registers the type. LeRobot's factory then finds `DelockPI05Policy` in
`modeling_delock_pi05` and `make_delock_pi05_pre_post_processors` in `processor_delock_pi05` by
its naming convention (configuration_* → modeling_* / processor_*).
"""

from lerobot_policy_delock.configuration_delock_pi05 import DelockPI05Config

__all__ = ["DelockPI05Config"]
