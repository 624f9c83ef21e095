"""Prompt tokenisation: a Hugging Face tokenizer directory (AutoTokenizer) -> fixed-length ids and mask.

Real runs use the PaliGemma tokenizer of the checkpoint directory. The demo data and the tests, which have no
network, use a small word-level tokenizer built here with the `tokenizers` library and saved in the same format,
so one code path (AutoTokenizer) reads both.
"""
from __future__ import annotations

import json
import os
import re
import tempfile

import numpy as np

SPECIAL = ("<pad>", "<eos>", "<bos>", "<unk>")  # ids 0..3, PaliGemma's order for pad / eos / bos


def build_word_tokenizer(words, out_dir: str) -> str:
    """Writes a lower-case word-level tokenizer over `words` (plus specials) to out_dir; returns out_dir."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors

    vocab = {t: i for i, t in enumerate(SPECIAL)}
    for w in sorted({w.lower() for w in words}):
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    os.makedirs(out_dir, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=out_dir)
    tok.save(os.path.join(tmp, "tokenizer.json"))
    with open(os.path.join(tmp, "tokenizer_config.json"), "w") as f:
        json.dump({"tokenizer_class": "PreTrainedTokenizerFast", "pad_token": "<pad>", "eos_token": "<eos>",
                   "bos_token": "<bos>", "unk_token": "<unk>", "model_max_length": 512}, f)
    for name in ("tokenizer.json", "tokenizer_config.json"):
        os.replace(os.path.join(tmp, name), os.path.join(out_dir, name))
    os.rmdir(tmp)
    return out_dir


def load_tokenizer(path: str):
    """AutoTokenizer from a directory (a PaliGemma checkpoint or one written by build_word_tokenizer)."""
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{path}: tokenizer directory not found")
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(path)


def words_of(text: str) -> list[str]:
    return re.findall(r"\w+|[^\w\s]", text.lower())


PROMPT_SUFFIX = "\n"  # PaliGemma's processor ends every prompt with a newline (VITRA's prompts too)


def tokenize(tokenizer, texts, length: int, suffix: str = PROMPT_SUFFIX) -> tuple[np.ndarray, np.ndarray]:
    """Right-padded (or truncated) ids [n, length] int32 and mask [n, length] bool of `<bos> text + suffix`.

    The word-level tokenizer drops the newline (whitespace); PaliGemma's SentencePiece keeps it as a token.
    """
    ids = np.zeros((len(texts), length), np.int32)
    mask = np.zeros((len(texts), length), bool)
    pad = tokenizer.pad_token_id or 0
    ids[:] = pad
    for i, t in enumerate(texts):
        enc = tokenizer(t + suffix, add_special_tokens=True)["input_ids"][:length]
        ids[i, :len(enc)] = enc
        mask[i, :len(enc)] = True
    return ids, mask
