"""`pi0_small` builds its model as `pi05_small` does (upstream's `PI0Pytorch.__init__` on the meta device, then the
sizes changed); `PI0Policy` has no `model_class` hook, so `PI0SmallPolicy` keeps a constructor of its own, and
that one is guarded against upstream's. (`smolvla_small` needs no guard: it runs SmolVLA's constructors unchanged.)
"""

from __future__ import annotations

import torch

from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.modeling_pi0 import PI0Policy, PI0Pytorch

from lerobot_prefflow.policies.pi0_small.configuration_pi0_small import PI0SmallConfig
from lerobot_prefflow.policies.pi0_small.modeling_pi0_small import PI0SmallPolicy, SmallPI0Pytorch

from .test_pi05_small_upstream import ACTIONS, FEATURES, assert_constructor_mirrors, assert_same_structure

def test_our_policy_constructor_sets_and_calls_what_upstream_does():
    assert_constructor_mirrors(PI0Policy, PI0SmallPolicy)


def test_model_runs_upstreams_constructor():
    assert "__init__" in vars(SmallPI0Pytorch) and issubclass(SmallPI0Pytorch, PI0Pytorch)
    model = PI0SmallPolicy(PI0SmallConfig(device="cpu", input_features=FEATURES, output_features=ACTIONS)).model
    assert not any(t.is_meta for t in [*model.parameters(), *model.buffers()])
    assert model.paligemma_with_expert.precision == torch.float32


def test_our_modules_have_upstreams_structure():
    """Upstream's PI0Pytorch, built at full size on the meta device (no memory), against pi0_small."""
    with torch.device("meta"):
        upstream = PI0Pytorch(PI0Config(device="cpu", input_features=FEATURES, output_features=ACTIONS))
    ours = PI0SmallPolicy(PI0SmallConfig(device="cpu", input_features=FEATURES, output_features=ACTIONS)).model

    assert_same_structure(upstream, ours)
