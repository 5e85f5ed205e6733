"""The `flowdagger` baseline: FlowDAgger's noise-steering of a frozen base, trained on prefflow's pairs."""

from .configuration_flowdagger import FlowDAggerConfig

__all__ = ["FlowDAggerConfig"]
