"""A small SmolVLA: LeRobot's own SmolVLA classes on a VLM whose config, tokenizer and processor are built in code."""

from .configuration_smolvla_small import SmolVLASmallConfig

__all__ = ["SmolVLASmallConfig"]
