"""A tokenizer for pi05 prompts that is built in code, so nothing is downloaded.

pi05 writes its prompt as ``"Task: {task}, State: {b0 b1 ...};\\nAction: "`` where each ``b`` is a state value
discretised into one of 256 bins (lerobot/policies/pi05/processor_pi05.py). Real pi05 reads those numbers with
PaliGemma's pretrained number embeddings and learns which position holds which state dimension from a large
pretraining mix; a small model trained from scratch on 50 demos has neither. So the state bins are tokenised as *dimension-tagged* tokens: the d-th number after ``"State: "`` becomes
``<s{d}_{b}>``, one token per (dimension, bin), whose embedding is initialised with a smooth code of the bin value
plus a code of the dimension (see `modeling_pi05_small.init_state_token_embeddings`). The prompt text, the state
discretisation and every model code path stay pi05's; only the tokenizer's split of that text changes. Every
other run of up to three digits is one token and every other character is its own token. The vocabulary is fixed,
so two machines always produce the same ids.

Measured on the simulated USB task (docs/results.md §2b): flow-matching loss after 1,500 steps 0.017 with plain
digit tokens, 0.012 with tagged ones.
"""

import re
import string
from functools import lru_cache

SPECIAL_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>"]
PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN = SPECIAL_TOKENS
MAX_STATE_DIMS = 32  # pi05's max_state_dim
STATE_BINS = 256  # pi05's state discretisation
_STATE_SPAN = re.compile(r"State: ([-\d ]+);")


def state_token(dim: int, bin_index: int) -> str:
    return f"<s{dim}_{bin_index}>"


def _vocabulary() -> dict[str, int]:
    tokens = list(SPECIAL_TOKENS)
    tokens += [str(i) for i in range(1000)]  # every 1-3 digit run
    tokens += [str(i).zfill(width) for width in (2, 3) for i in range(10 ** (width - 1))]  # "07", "007", ...
    digits = set(string.digits)
    tokens += [c for c in string.printable if c not in digits and c not in "\x0b\x0c\r"]
    tokens += [state_token(d, b) for d in range(MAX_STATE_DIMS) for b in range(STATE_BINS)]
    return {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}


VOCAB_SIZE = len(_vocabulary())


def state_token_ids() -> list[list[int]]:
    """Token ids of ``<s{d}_{b}>``, indexed ``[d][b]``."""
    vocab = _vocabulary()
    return [[vocab[state_token(d, b)] for b in range(STATE_BINS)] for d in range(MAX_STATE_DIMS)]


def tag_state_bins(prompt: str) -> str:
    """Rewrite pi05's ``"State: 12 200 ...;"`` as ``"State: <s0_12> <s1_200> ...;"``.

    pi05's `np.digitize(...) - 1` gives -1 for values below -1; those are clamped into bin 0, as values above 1
    already land in bin 255.
    """

    def tag(match: re.Match) -> str:
        bins = [min(max(int(b), 0), STATE_BINS - 1) for b in match.group(1).split()]
        if len(bins) > MAX_STATE_DIMS:
            raise ValueError(f"pi05_small: the state has {len(bins)} dims; at most {MAX_STATE_DIMS} are supported.")
        return "State: " + " ".join(state_token(d, b) for d, b in enumerate(bins)) + ";"

    return _STATE_SPAN.sub(tag, prompt, count=1)


@lru_cache(maxsize=1)
def build_prompt_tokenizer():
    """Return a `transformers.PreTrainedTokenizerFast` over the fixed vocabulary (cached: it is immutable)."""
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    core = Tokenizer(models.WordLevel(vocab=_vocabulary(), unk_token=UNK_TOKEN))
    core.pre_tokenizer = pre_tokenizers.Split(Regex(r"<s\d{1,2}_\d{1,3}>|\d{1,3}|[\s\S]"), behavior="isolated")
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token=PAD_TOKEN,
        eos_token=EOS_TOKEN,
        bos_token=BOS_TOKEN,
        unk_token=UNK_TOKEN,
        padding_side="right",
    )
