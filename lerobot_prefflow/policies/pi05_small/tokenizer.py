"""A tokenizer for pi05 prompts that is built in code, so nothing is downloaded.

pi05 writes its prompt as ``"Task: {task}, State: {b0 b1 ...};\\nAction: "`` where each ``b`` is a state value
discretised into one of 256 bins (lerobot/policies/pi05/processor_pi05.py). This tokenizer keeps each run of up
to three digits as one token (so every state bin is one token) and every other character as its own token.
Its vocabulary is fixed, so two machines always produce the same ids.
"""

import string
from functools import lru_cache

SPECIAL_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>"]
PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN = SPECIAL_TOKENS


def _vocabulary() -> dict[str, int]:
    tokens = list(SPECIAL_TOKENS)
    tokens += [str(i) for i in range(1000)]  # every 1-3 digit run, including the 256 state bins
    tokens += [str(i).zfill(width) for width in (2, 3) for i in range(10 ** (width - 1))]  # "07", "007", ...
    digits = set(string.digits)
    tokens += [c for c in string.printable if c not in digits and c not in "\x0b\x0c\r"]
    return {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}


VOCAB_SIZE = len(_vocabulary())


def state_bin_token_ids(n_bins: int = 256) -> list[int]:
    """Token ids of the state bins ``"0"`` ... ``str(n_bins - 1)``, in bin order."""
    vocab = _vocabulary()
    return [vocab[str(i)] for i in range(n_bins)]


@lru_cache(maxsize=1)
def build_prompt_tokenizer():
    """Return a `transformers.PreTrainedTokenizerFast` over the fixed vocabulary (cached: it is immutable)."""
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    core = Tokenizer(models.WordLevel(vocab=_vocabulary(), unk_token=UNK_TOKEN))
    core.pre_tokenizer = pre_tokenizers.Split(Regex(r"\d{1,3}|[\s\S]"), behavior="isolated")
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token=PAD_TOKEN,
        eos_token=EOS_TOKEN,
        bos_token=BOS_TOKEN,
        unk_token=UNK_TOKEN,
        padding_side="right",
    )
