"""The `qgf` baseline: QGF's outcome critic on a frozen base, guiding it with prefflow's own update."""

from .configuration_qgf import QGFConfig

__all__ = ["QGFConfig"]
