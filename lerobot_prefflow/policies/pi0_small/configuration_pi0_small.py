"""Configuration of `pi0_small`: LeRobot's pi0 with the small towers of `pi05_small` (`SmallTowers`).

Everything but widths and depths is `PI0Config`'s (time law, chunking, state fed to the action expert,
normalisation, optimiser preset)."""

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config

from ..pi05_small.configuration_pi05_small import SmallTowers, SmallTraining


@PreTrainedConfig.register_subclass("pi0_small")
@dataclass
class PI0SmallConfig(SmallTraining, PI0Config, SmallTowers):
    image_resolution: tuple[int, int] = (64, 64)
    tokenizer_max_length: int = 48

    def __post_init__(self):
        super().__post_init__()
        self.check_small_towers("pi0_small")
