"""Registration module found by LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with `lerobot_policy_` as a module of the same
name (lerobot.utils.import_utils.register_third_party_plugins). Importing it registers the `prefflow` and
`pi05_small` policies, their processor steps and the simulated insertion env with LeRobot.
"""

import sys

import lerobot_prefflow  # noqa: F401
from lerobot_prefflow.guidance_config import renamed_flags_error
from lerobot_prefflow.policies.prefflow.configuration_prefflow import removed_flags_error

# Every lerobot-* command imports this module before draccus parses its command line, and draccus would reject an
# old flat guidance flag (`--policy.guidance_weight`) or a removed one (`--policy.objective=outcome`) only as
# "unrecognized": name the new way instead. SystemExit, not an Exception: the plugin discovery logs and skips a
# plugin whose import raises an Exception.
if (_error := renamed_flags_error(sys.argv[1:]) or removed_flags_error(sys.argv[1:])) is not None:
    raise SystemExit(f"error: {_error}")
