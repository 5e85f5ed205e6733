"""The VLM folder that LeRobot's SmolVLA reads by name, written from code so nothing is downloaded.

`SmolVLMWithExpertModel` builds its VLM from `AutoConfig.from_pretrained(vlm_model_name)` and reads the image
special-token ids from `AutoProcessor.from_pretrained(vlm_model_name).tokenizer`; SmolVLA's processor tokenises
the task with `AutoTokenizer.from_pretrained(vlm_model_name)`. A local folder holding a `SmolVLMConfig`, a
tokenizer and a processor satisfies all three, so LeRobot's SmolVLA classes run unchanged on a VLM of any size.

The processor is saved as `Idefics3Processor` (SmolVLM's parent, same tokenizer interface): `SmolVLMProcessor`
needs the optional `num2words` package only to format video prompts, which SmolVLA never builds.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import string
from dataclasses import asdict, dataclass
from pathlib import Path

from ...atomic import partial_sibling, replace_folder

# SmolVLM's image special tokens, under the attribute names its processor reads from the tokenizer.
IMAGE_TOKENS = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}
SPECIAL_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>"]


@dataclass(frozen=True)
class VLMSpec:
    """Widths and depths of a SmolVLM (Llama-style text tower + SigLIP-style vision tower + pixel shuffle).

    SmolVLA runs the text layers with its own RoPE (`smolvlm_with_expert.apply_rope`), so no RoPE field is needed.
    """

    text_width: int = 64
    text_depth: int = 4
    text_mlp_dim: int = 128
    text_heads: int = 4
    text_kv_heads: int = 2
    head_dim: int = 16
    vision_width: int = 32
    vision_depth: int = 1
    vision_mlp_dim: int = 64
    vision_heads: int = 2
    patch_size: int = 16
    image_size: int = 64
    scale_factor: int = 2  # pixel shuffle: (image_size / patch_size / scale_factor)² tokens per image
    vocab_size: int | None = None  # None: the built-in tokenizer's vocabulary

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def vocabulary() -> dict[str, int]:
    """Specials, image tokens, every 1-3 digit run and every printable character: fixed, so ids never change."""
    tokens = SPECIAL_TOKENS + list(IMAGE_TOKENS.values()) + [str(i) for i in range(1000)]
    tokens += [str(i).zfill(width) for width in (2, 3) for i in range(10 ** (width - 1))]
    tokens += [c for c in string.printable if c not in string.digits and c not in "\x0b\x0c\r"]
    return {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}


def build_tokenizer():
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    core = Tokenizer(models.WordLevel(vocab=vocabulary(), unk_token="<unk>"))
    specials = "|".join(map(re.escape, IMAGE_TOKENS.values()))
    core.pre_tokenizer = pre_tokenizers.Split(Regex(rf"{specials}|\d{{1,3}}|[\s\S]"), behavior="isolated")
    return PreTrainedTokenizerFast(tokenizer_object=core, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>",
                                   unk_token="<unk>", padding_side="right", extra_special_tokens=dict(IMAGE_TOKENS))


def smolvlm_config(spec: VLMSpec):
    from transformers import SmolVLMConfig

    vocab = vocabulary()
    text = dict(model_type="llama", hidden_size=spec.text_width, intermediate_size=spec.text_mlp_dim,
                num_attention_heads=spec.text_heads, num_key_value_heads=spec.text_kv_heads, head_dim=spec.head_dim,
                num_hidden_layers=spec.text_depth, vocab_size=spec.vocab_size or len(vocab), pad_token_id=0,
                rms_norm_eps=1e-5, max_position_embeddings=8192)
    vision = dict(hidden_size=spec.vision_width, intermediate_size=spec.vision_mlp_dim,
                  num_hidden_layers=spec.vision_depth, num_attention_heads=spec.vision_heads,
                  patch_size=spec.patch_size, image_size=spec.image_size)
    return SmolVLMConfig(text_config=text, vision_config=vision, scale_factor=spec.scale_factor,
                         image_token_id=vocab[IMAGE_TOKENS["image_token"]], pad_token_id=0)


def default_root() -> Path:
    return Path(os.environ.get("PREFFLOW_CACHE", Path.home() / ".cache" / "lerobot-prefflow")) / "smolvlm"


def materialize_vlm(spec: VLMSpec, root: str | Path | None = None) -> Path:
    """The folder for `spec` (config.json, tokenizer, processor), written once and atomically; returns its path."""
    dest = Path(root or default_root()) / spec.key()
    if (dest / "processor_config.json").is_file():
        return dest
    from transformers.models.idefics3 import Idefics3ImageProcessor, Idefics3Processor

    tmp = partial_sibling(dest)
    tmp.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tokenizer()
    smolvlm_config(spec).save_pretrained(tmp)
    tokenizer.save_pretrained(tmp)
    tokens_per_image = (spec.image_size // spec.patch_size // spec.scale_factor) ** 2
    Idefics3Processor(image_processor=Idefics3ImageProcessor(), tokenizer=tokenizer,
                      image_seq_len=tokens_per_image).save_pretrained(tmp)
    if (dest / "processor_config.json").is_file():  # another process finished first: keep its copy
        shutil.rmtree(tmp, ignore_errors=True)
        return dest
    return replace_folder(tmp, dest)
