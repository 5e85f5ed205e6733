"""A small pi05 built from LeRobot's own classes: same forward, prefix, KV cache and denoising code, tiny widths."""

from .configuration_pi05_small import PI05SmallConfig

__all__ = ["PI05SmallConfig"]
