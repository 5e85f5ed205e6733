"""`pi05_small` runs LeRobot's own constructors: `PI05Policy` builds its model through the `model_class` hook, and
`SmallPI05Pytorch` runs `PI05Pytorch.__init__` on the meta device, then rebuilds only what upstream's hard-coded
sizes built. These tests guard that arrangement, so an upstream change of a constructor fails here, by name:

- a new width-dependent module upstream is still on the meta device after construction (named in the error);
- ours has the same attributes, submodules, buffers and parameter names as upstream at full size;
- `PI05SmallPolicy` keeps no constructor of its own.

When one fails after a LeRobot upgrade, read the upstream constructor named in the message and resize what it
added in `lerobot_prefflow/policies/pi05_small/modeling_pi05_small.py`.
"""

from __future__ import annotations

import ast
import inspect
import re
import textwrap

import pytest
import torch
from torch import nn

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch

from lerobot_prefflow.policies.pi05_small.configuration_pi05_small import PI05SmallConfig
from lerobot_prefflow.policies.pi05_small.modeling_pi05_small import (
    PI05SmallPolicy,
    SmallPI05Pytorch,
    build_small_linears,
)

FEATURES = {"observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (10,))}
ACTIONS = {"action": PolicyFeature(FeatureType.ACTION, (4,))}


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


def test_policy_uses_upstreams_constructor_through_model_class():
    assert "__init__" not in vars(PI05SmallPolicy)
    assert PI05SmallPolicy.model_class is SmallPI05Pytorch and issubclass(SmallPI05Pytorch, PI05Pytorch)
    assert issubclass(PI05SmallPolicy, PI05Policy)


def test_small_model_is_built_off_the_meta_device_with_upstreams_flags():
    config = PI05SmallConfig(device="cpu", input_features=FEATURES, output_features=ACTIONS)
    model = PI05SmallPolicy(config).model
    assert not any(t.is_meta for t in [*model.parameters(), *model.buffers()])
    towers = model.paligemma_with_expert
    # set by upstream's constructors, never by ours
    assert towers.precision == torch.float32 and towers.fp32_joint_attention == PI05Pytorch.fp32_joint_attention
    assert towers.paligemma.config.text_config.hidden_size == config.vlm_width
    assert towers.gemma_expert.config.hidden_size == config.expert_width
    assert model.action_in_proj.weight.shape == (config.expert_width, config.max_action_dim)
    assert sum(p.numel() for p in model.parameters()) < 2_000_000


def test_a_new_upstream_module_left_on_meta_is_named():
    class Upstream(nn.Module):
        def __init__(self):
            super().__init__()
            self.known = nn.Linear(2048, 4)
            self.added_upstream = nn.Linear(2048, 4)

    class Ours(Upstream):
        pass

    with torch.device("meta"):
        model = Ours()
    with pytest.raises(RuntimeError, match=r"Upstream.__init__ now builds \['added_upstream'\].*Ours"):
        build_small_linears(model, {"known": (8, 4)})
    assert not model.known.weight.is_meta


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
