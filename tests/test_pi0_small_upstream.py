"""`pi0_small` writes its own bodies for pi0's constructors (pi0's widths are fixed variants upstream): these tests
fail as soon as upstream builds something ours does not, as `test_pi05_small_upstream.py` does for pi05_small.
(`smolvla_small` needs no such guard: it runs LeRobot's SmolVLA constructors unchanged.)"""

from __future__ import annotations

import pytest
import torch

from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import PaliGemmaWithExpertModel, PI0Policy, PI0Pytorch

from lerobot_prefflow.policies.pi0_small.configuration_pi0_small import PI0SmallConfig
from lerobot_prefflow.policies.pi0_small.modeling_pi0_small import PI0SmallPolicy, SmallPI0Pytorch
from lerobot_prefflow.policies.pi05_small.modeling_pi05_small import SmallPaliGemmaWithExpertModel

from .test_pi05_small_upstream import ACTIONS, FEATURES, assert_constructor_mirrors, assert_same_structure

PAIRS = [(PaliGemmaWithExpertModel, SmallPaliGemmaWithExpertModel), (PI0Pytorch, SmallPI0Pytorch),
         (PI0Policy, PI0SmallPolicy)]


@pytest.mark.parametrize(("upstream", "ours"), PAIRS, ids=lambda c: c.__name__)
def test_our_constructor_sets_and_calls_what_upstream_does(upstream, ours):
    assert_constructor_mirrors(upstream, ours)


def test_our_modules_have_upstreams_structure():
    """Upstream's PI0Pytorch, built at full size on the meta device (no memory), against pi0_small."""
    with torch.device("meta"):
        upstream = PI0Pytorch(PI0Config(device="cpu", input_features=FEATURES, output_features=ACTIONS))
    ours = PI0SmallPolicy(PI0SmallConfig(device="cpu", input_features=FEATURES, output_features=ACTIONS)).model

    assert_same_structure(upstream, ours)
