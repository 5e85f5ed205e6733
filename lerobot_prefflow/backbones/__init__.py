"""Adapters from LeRobot flow policies to the `FlowBackbone` protocol (`protocol.py`): pi05 (`pi05.py`)."""
