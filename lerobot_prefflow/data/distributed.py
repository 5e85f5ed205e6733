"""`accelerate launch` support: under it, each process converts a shard; alone, one process does everything."""

from __future__ import annotations

import os


class Distributed:
    """This process's rank and world size (accelerate's `PartialState` when launched with several processes)."""

    def __init__(self):
        self.state = None
        self.rank, self.world = 0, 1
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            from accelerate import PartialState

            self.state = PartialState()
            self.rank, self.world = self.state.process_index, self.state.num_processes

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def device(self) -> str:
        if self.state is not None:
            return str(self.state.device)
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def barrier(self) -> None:
        if self.state is not None:
            self.state.wait_for_everyone()
