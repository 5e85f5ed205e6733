"""The simulated insertion cell as LeRobot devices, for LeRobot's own commands (``lerobot-record``,
``lerobot-rollout``): a robot (``--robot.type=prefflow_sim``) and a scripted teleoperator
(``--teleop.type=prefflow_scripted``).

- ``config_robot`` / ``robot``: ``PrefflowSimRobotConfig`` and ``PrefflowSimRobot``, the env as a ``Robot``;
- ``config_teleop`` / ``teleop``: ``PrefflowScriptedTeleopConfig`` and ``PrefflowScriptedTeleop``, the scripted
  human as a ``Teleoperator``;
- ``session``: the one simulation the two share inside a process (keyed by ``sim_id``);
- ``human``: the scripted human's decisions (demonstrate, take over through :mod:`lerobot_prefflow.rollout.gate`'s
  gate, hand back);
- ``link`` and ``keyboard_driver``: the human's keyboard half, which types LeRobot's keys in a pseudo-terminal.

Registration: ``lerobot_prefflow/__init__.py`` (imported by LeRobot's plugin discovery) imports the two config
modules, whose ``register_subclass`` adds the types. LeRobot then finds each device class from its config's module
(``make_device_from_device_class``: ``config_robot`` → ``robot``, ``config_teleop`` → ``teleop`` in this package),
so each pair stays side by side here. This ``__init__`` imports nothing: the configs stay cheap (no MuJoCo, no
torch), and the device classes load only when LeRobot builds a device.

Until issue 32 these modules were ``lerobot_prefflow.sim.<name>``; those paths still re-export every name.
"""
