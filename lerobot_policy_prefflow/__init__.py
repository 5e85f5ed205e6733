"""Registration module found by LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with `lerobot_policy_` as a module of the same
name (lerobot.utils.import_utils.register_third_party_plugins). Importing it registers the `prefflow` and
`pi05_small` policies, their processor steps and the simulated insertion env with LeRobot.
"""

import lerobot_prefflow  # noqa: F401
