"""A small pi0 built from LeRobot's own classes (pi0's prefix, state-in-suffix denoising and sampler), tiny widths."""

from .configuration_pi0_small import PI0SmallConfig

__all__ = ["PI0SmallConfig"]
