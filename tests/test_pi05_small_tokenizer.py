"""pi05_small's prompt tokenizer: every state bin becomes one dimension-tagged token with a smooth initial code."""

import pytest
import torch

from lerobot_prefflow.policies.pi05_small.modeling_pi05_small import init_state_token_embeddings
from lerobot_prefflow.policies.pi05_small.tokenizer import (
    MAX_STATE_DIMS,
    build_prompt_tokenizer,
    state_token_ids,
    tag_state_bins,
)

PROMPT = "Task: insert the usb connector, State: 145 230 -1 255 0;\nAction: "


def test_state_bins_become_one_tagged_token_each():
    tagged = tag_state_bins(PROMPT)
    assert tagged == "Task: insert the usb connector, State: <s0_145> <s1_230> <s2_0> <s3_255> <s4_0>;\nAction: "
    tokenizer = build_prompt_tokenizer()
    tokens = tokenizer.convert_ids_to_tokens(tokenizer(tagged)["input_ids"])
    assert [t for t in tokens if t.startswith("<s")] == ["<s0_145>", "<s1_230>", "<s2_0>", "<s3_255>", "<s4_0>"]
    assert "<unk>" not in tokens
    ids = state_token_ids()
    assert tokenizer.convert_tokens_to_ids("<s1_230>") == ids[1][230]
    assert tag_state_bins("Task: no state here") == "Task: no state here"


def test_too_many_state_dims_is_refused():
    with pytest.raises(ValueError, match=f"at most {MAX_STATE_DIMS}"):
        tag_state_bins("State: " + " ".join(["1"] * (MAX_STATE_DIMS + 1)) + ";")


def test_state_token_init_is_smooth_in_the_value_and_tells_dimensions_apart():
    ids = state_token_ids()
    weight = torch.zeros(max(max(row) for row in ids) + 1, 64)
    init_state_token_embeddings(weight, ids)

    def cos(a, b):
        return float(torch.nn.functional.cosine_similarity(weight[a], weight[b], dim=0))

    assert cos(ids[0][100], ids[0][101]) > 0.8  # neighbouring bins, same dimension
    assert cos(ids[0][100], ids[0][101]) > cos(ids[0][100], ids[0][200]) + 0.3
    assert cos(ids[0][100], ids[1][100]) < 0.8  # same value, another dimension
    assert weight[ids[0]].std() == pytest.approx(0.02, rel=0.3)
