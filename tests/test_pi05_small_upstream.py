"""`pi05_small` writes its own bodies for three LeRobot constructors (the widths are hard-coded upstream): these
tests fail as soon as upstream's constructors build something ours do not, so an upgrade cannot drift silently.

When one fails after a LeRobot upgrade, compare the upstream constructor named in the message with ours in
`lerobot_prefflow/policies/pi05_small/modeling_pi05_small.py` and carry the change over.
"""

from __future__ import annotations

import ast
import inspect
import re
import textwrap

import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, PI05Policy, PI05Pytorch

from lerobot_prefflow.policies.pi05_small.configuration_pi05_small import PI05SmallConfig
from lerobot_prefflow.policies.pi05_small.modeling_pi05_small import (
    PI05SmallPolicy,
    SmallPaliGemmaWithExpertModel,
    SmallPI05Pytorch,
)

FEATURES = {"observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (10,))}
ACTIONS = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
PAIRS = [(PaliGemmaWithExpertModel, SmallPaliGemmaWithExpertModel), (PI05Pytorch, SmallPI05Pytorch),
         (PI05Policy, PI05SmallPolicy)]


def constructor_effects(cls) -> tuple[set[str], set[str]]:
    """The attributes `cls.__init__` assigns on self and the methods it calls on self."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls.__init__)))
    assigned, called = set(), set()
    for node in ast.walk(tree):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] \
            if isinstance(node, (ast.AnnAssign, ast.AugAssign)) else []
        for target in targets:
            if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) and target.value.id == "self":
                assigned.add(target.attr)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "self":
            called.add(node.func.attr)
    return assigned, called


@pytest.mark.parametrize(("upstream", "ours"), PAIRS, ids=lambda c: c.__name__)
def test_our_constructor_sets_and_calls_what_upstream_does(upstream, ours):
    assert_constructor_mirrors(upstream, ours)


def assert_constructor_mirrors(upstream, ours) -> None:
    """`ours.__init__` sets every attribute and calls every method on self that `upstream.__init__` does."""
    up_assigned, up_called = constructor_effects(upstream)
    our_assigned, our_called = constructor_effects(ours)
    assert up_assigned <= our_assigned, f"{upstream.__name__}.__init__ now also sets {up_assigned - our_assigned}"
    assert up_called <= our_called, f"{upstream.__name__}.__init__ now also calls {up_called - our_called}"


def test_our_modules_have_upstreams_structure():
    """Upstream's PI05Pytorch, built at full size on the meta device (no memory), against pi05_small: the same
    attributes, submodules, buffers and parameter names (layer indices aside), hence the same state_dict format."""
    with torch.device("meta"):
        upstream = PI05Pytorch(PI05Config(device="cpu", input_features=FEATURES, output_features=ACTIONS))
    ours = PI05SmallPolicy(PI05SmallConfig(device="cpu", input_features=FEATURES, output_features=ACTIONS)).model

    assert_same_structure(upstream, ours)


def assert_same_structure(upstream, ours) -> None:
    """The same attributes, submodules, buffers and parameter names (layer indices aside), hence the same
    state_dict format, and the same trainable parameters, in the model and in its two towers."""

    def shape(module) -> tuple[set, set, set, set]:
        return (set(vars(module)) - {"_parameters", "_buffers", "_modules"}, set(module._modules),
                set(module._parameters), set(module._buffers))

    for up, mine in ((upstream, ours), (upstream.paligemma_with_expert, ours.paligemma_with_expert)):
        assert shape(up) == shape(mine), type(up).__name__

    def names(module, trainable_only: bool = False) -> set[str]:
        return {re.sub(r"\.\d+\.", ".N.", n) for n, p in module.named_parameters()
                if p.requires_grad or not trainable_only}

    assert names(upstream) == names(ours)
    assert names(upstream, True) == names(ours, True)
