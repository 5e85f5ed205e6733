"""Adapters from LeRobot flow policies to the `FlowBackbone` protocol (`protocol.py`): pi05 (`pi05.py`), pi0
(`pi0.py`) and SmolVLA (`smolvla.py`), chosen by base policy type in `registry.py`."""
