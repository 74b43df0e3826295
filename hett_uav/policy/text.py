"""Instruction encoders: an offline word + hashed character n-gram encoder, and an optional local BERT.

Both share one small interface, so the model never cares which one it has:

    tokens = encoder.tokenize(["fly to the red car ...", ...])   # dict of tensors, tokens["mask"] (B, N)
    E, mask = encoder(tokens)                                     # (B, N, encoder.dim), (B, N) bool

`HashedTextEncoder` (the default) embeds word w as the mean of a word-vocabulary vector (the vocabulary
is built from the training instructions and saved as JSON with the checkpoint) and fastText-style
hashed character n-gram vectors (n = 3..5 of "<w>", plus "<w>" itself). A word never seen in training
still gets its n-gram vectors, so misspellings and new place names encode close to their neighbours.
The hash is CRC-32, stable across processes (Python's `hash` is salted and must not be used).

`BertTextEncoder` loads a BERT-family model from a local folder with `transformers`, frozen and not
stored in checkpoints (the config records the folder); it is only usable when `transformers` is installed.
"""

from __future__ import annotations

import re
import zlib
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from hett_uav.errors import HettError

PAD, UNK = 0, 1
SPECIALS = ("<pad>", "<unk>")
_WORD_RE = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[^\sa-z0-9]")


class TextEncoderError(HettError):
    """A vocabulary or text encoder that cannot be built or loaded."""


def split_words(text: str) -> list[str]:
    """Lower-case words, numbers and single punctuation marks, in order."""
    if not isinstance(text, str):
        raise TextEncoderError(f"instruction must be a string, got {type(text).__name__}")
    return _WORD_RE.findall(text.lower())


def char_ngram_buckets(word: str, n_buckets: int, n_min: int = 3, n_max: int = 5, limit: int = 48) -> list[int]:
    """Bucket ids in [1, n_buckets] of the character n-grams of "<word>" and of "<word>" itself."""
    w = f"<{word}>"
    grams = [w]
    for n in range(n_min, n_max + 1):
        grams += [w[i: i + n] for i in range(len(w) - n + 1)]
    return [1 + zlib.crc32(g.encode("utf-8")) % n_buckets for g in dict.fromkeys(grams)][:limit]


class Vocabulary:
    """Word list built from training instructions; id 0 is padding, 1 is unknown."""

    def __init__(self, words: Sequence[str]):
        words = list(words)
        if words[: len(SPECIALS)] != list(SPECIALS):
            raise TextEncoderError(f"vocabulary must start with {list(SPECIALS)}, got {words[:2]}")
        if len(set(words)) != len(words):
            raise TextEncoderError("vocabulary has duplicate words")
        self.words = words
        self._index = {w: i for i, w in enumerate(words)}

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1, max_size: int | None = None) -> Vocabulary:
        """Words of `texts` seen at least `min_count` times, most frequent first (ties alphabetical)."""
        counts = Counter(w for t in texts for w in split_words(t))
        ranked = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
        if max_size is not None:
            ranked = ranked[: max(0, max_size - len(SPECIALS))]
        return cls(list(SPECIALS) + ranked)

    def __len__(self) -> int:
        return len(self.words)

    def id(self, word: str) -> int:
        return self._index.get(word, UNK)

    def to_json(self) -> dict[str, Any]:
        return {"kind": "hett-vocab", "version": 1, "words": self.words}

    @classmethod
    def from_json(cls, obj: Any) -> Vocabulary:
        if not isinstance(obj, dict) or obj.get("kind") != "hett-vocab" or obj.get("version") != 1:
            raise TextEncoderError("vocabulary JSON must be {'kind': 'hett-vocab', 'version': 1, 'words': [...]}")
        words = obj.get("words")
        if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
            raise TextEncoderError("vocabulary JSON 'words' must be a list of strings")
        return cls(words)


class HashedTextEncoder(nn.Module):
    """Offline token embeddings: mean of a word vector and its hashed character n-gram vectors."""

    def __init__(self, vocab: Vocabulary, dim: int, n_buckets: int = 16384, max_tokens: int = 64):
        super().__init__()
        self.vocab = vocab
        self.dim = dim
        self.n_buckets = n_buckets
        self.max_tokens = max_tokens
        self.word = nn.Embedding(len(vocab), dim, padding_idx=PAD)
        self.ngram = nn.Embedding(n_buckets + 1, dim, padding_idx=0)
        self.norm = nn.LayerNorm(dim)
        nn.init.normal_(self.word.weight, std=0.1)
        nn.init.normal_(self.ngram.weight, std=0.1)
        with torch.no_grad():
            self.word.weight[PAD].zero_()
            self.ngram.weight[0].zero_()

    def tokenize(self, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        """word_ids (B, N), ngram_ids (B, N, G) (0 = padding), mask (B, N) True on real tokens.

        N = the longest instruction in the batch (at most max_tokens, at least 1; later words are cut).
        """
        per_text = [split_words(t)[: self.max_tokens] for t in texts]
        n = max([1] + [len(ws) for ws in per_text])
        grams = [[char_ngram_buckets(w, self.n_buckets) for w in ws] for ws in per_text]
        g = max([1] + [len(x) for gs in grams for x in gs])
        word_ids = torch.zeros(len(texts), n, dtype=torch.long)
        ngram_ids = torch.zeros(len(texts), n, g, dtype=torch.long)
        for b, (ws, gs) in enumerate(zip(per_text, grams, strict=True)):
            for i, (w, ids) in enumerate(zip(ws, gs, strict=True)):
                word_ids[b, i] = self.vocab.id(w)
                ngram_ids[b, i, : len(ids)] = torch.tensor(ids)
        mask = torch.zeros(len(texts), n, dtype=torch.bool)
        for b, ws in enumerate(per_text):
            mask[b, : len(ws)] = True
        return {"word_ids": word_ids, "ngram_ids": ngram_ids, "mask": mask}

    def forward(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        word_ids, ngram_ids, mask = tokens["word_ids"], tokens["ngram_ids"], tokens["mask"]
        w = self.word(word_ids)  # (B, N, d); <unk> has a learned vector, <pad> is zero
        g = self.ngram(ngram_ids).sum(2)  # (B, N, d)
        count = 1.0 + (ngram_ids > 0).sum(2, keepdim=True).to(w.dtype)  # (B, N, 1)
        e = self.norm((w + g) / count)  # (B, N, d)
        return e * mask.unsqueeze(-1).to(e.dtype), mask


class BertTextEncoder(nn.Module):
    """A frozen BERT-family encoder from a local folder (needs `transformers`); not saved in checkpoints."""

    def __init__(self, path: str | Path, max_tokens: int = 64):
        super().__init__()
        try:
            import transformers
        except ImportError as e:
            raise TextEncoderError(
                "text_encoder='bert' needs the 'transformers' package, which is not installed "
                "(pip install transformers), or use the offline text_encoder='hashed'"
            ) from e
        path = Path(path)
        if not path.is_dir():
            raise TextEncoderError(f"BERT model folder {path} does not exist")
        try:
            self._tokenizer = transformers.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
            bert = transformers.AutoModel.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as e:
            raise TextEncoderError(f"cannot load a BERT model from {path}: {e}") from e
        bert.eval()
        for p in bert.parameters():
            p.requires_grad_(False)
        self._bert = [bert]  # a list, so the frozen weights stay out of state_dict() and checkpoints
        self.dim = int(bert.config.hidden_size)
        self.max_tokens = max_tokens

    def _apply(self, fn, recurse: bool = True):  # keep the hidden BERT on the same device/dtype
        self._bert[0]._apply(fn)
        return super()._apply(fn, recurse)

    def tokenize(self, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        enc = self._tokenizer(
            list(texts), padding=True, truncation=True, max_length=self.max_tokens, return_tensors="pt"
        )
        return {"input_ids": enc["input_ids"], "mask": enc["attention_mask"].bool()}

    def forward(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        mask = tokens["mask"]
        with torch.no_grad():
            out = self._bert[0](input_ids=tokens["input_ids"], attention_mask=mask.long())
        e = out.last_hidden_state  # (B, N, hidden)
        return e * mask.unsqueeze(-1).to(e.dtype), mask


def build_text_encoder(kind: str, vocab: Vocabulary | None, dim: int, n_buckets: int, max_tokens: int,
                       model_path: str = "") -> nn.Module:
    """The encoder a config names: 'hashed' (needs `vocab`) or 'bert' (needs `model_path`)."""
    if kind == "hashed":
        if vocab is None:
            raise TextEncoderError("text_encoder='hashed' needs a Vocabulary (Vocabulary.build(instructions))")
        return HashedTextEncoder(vocab, dim, n_buckets, max_tokens)
    if kind == "bert":
        if not model_path:
            raise TextEncoderError("text_encoder='bert' needs text_model_path, a local model folder")
        return BertTextEncoder(model_path, max_tokens)
    raise TextEncoderError(f"unknown text_encoder {kind!r}; expected 'hashed' or 'bert'")
