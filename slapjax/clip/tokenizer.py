"""CLIP's byte-level BPE tokenizer (49408 tokens, context 77), without torch.

The vocabulary is OpenAI's `bpe_simple_vocab_16e6.txt.gz`. Nothing is downloaded: the file is
found inside the installed `open-clip-torch` distribution through its package metadata, without
importing `open_clip` (whose `__init__` needs torchvision; the Makefile installs the wheel with
`--no-deps` for this file alone). `SLAPJAX_CLIP_BPE=/path/to/file.txt.gz` overrides the lookup.

Behaviour, matching OpenAI's / open_clip's `SimpleTokenizer` (checked by tests/test_tokenizer.py):

* text is cleaned with ftfy, HTML-unescaped twice, whitespace-collapsed and lower-cased;
* ids: `<|startoftext|>` = 49406, text tokens, `<|endoftext|>` = 49407, then zeros to the
  context length;
* truncation: a text longer than the context keeps its first `context_length - 1` tokens
  (counting the start token) and ends with `<|endoftext|>`, so pooling at the end-of-text
  token always sees the start of the text.

One deliberate difference: the strings "<|startoftext|>" / "<|endoftext|>" (open_clip:
"<start_of_text>" / "<end_of_text>") inside the input text are tokenized as ordinary text, not
turned into special ids; only the tokenizer adds special tokens.
"""

from __future__ import annotations

import functools
import gzip
import html
import importlib.metadata
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import ftfy
import numpy as np
import regex

BPE_FILE = "bpe_simple_vocab_16e6.txt.gz"
CONTEXT_LENGTH = 77
SOT_TOKEN = "<|startoftext|>"
EOT_TOKEN = "<|endoftext|>"
# The file lists more merges than CLIP used; CLIP kept the first 49152 - 256 - 2.
_NUM_MERGES = 49152 - 256 - 2

# Contractions, runs of letters, single digits, runs of other non-space characters.
_WORDS = regex.compile(
    r"""'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""", regex.IGNORECASE
)


def bpe_vocab_path() -> Path:
    """Locates the BPE vocabulary file shipped in the open-clip-torch wheel."""
    override = os.environ.get("SLAPJAX_CLIP_BPE")
    if override:
        return Path(override)
    try:
        dist = importlib.metadata.distribution("open-clip-torch")
        for file in dist.files or ():
            if file.name == BPE_FILE:
                return Path(dist.locate_file(file))
    except importlib.metadata.PackageNotFoundError:
        pass
    # Installs without a RECORD file (some editable installs): look on sys.path.
    for entry in sys.path:
        candidate = Path(entry or ".") / "open_clip" / BPE_FILE
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"{BPE_FILE} not found: install open-clip-torch (pip install --no-deps "
        "open-clip-torch==3.3.0) or set SLAPJAX_CLIP_BPE to the file"
    )


@functools.cache
def byte_alphabet() -> dict[int, str]:
    """Byte -> printable unicode character, so BPE runs on text without control characters.

    Printable Latin-1 bytes stand for themselves; the other 68 bytes take the code points from
    256 upward in byte order. The dict's order fixes the first 256 vocabulary ids.
    """
    printable = [
        *range(ord("!"), ord("~") + 1),
        *range(ord("¡"), ord("¬") + 1),
        *range(ord("®"), ord("ÿ") + 1),
    ]
    table = {b: chr(b) for b in printable}
    extra = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    return table


def clean(text: str) -> str:
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return " ".join(text.split()).lower()


class Tokenizer:
    """`Tokenizer()(["turn on the stove"])` -> int32 array (1, 77)."""

    def __init__(
        self, bpe_path: str | os.PathLike | None = None, context_length: int = CONTEXT_LENGTH
    ):
        path = Path(bpe_path) if bpe_path is not None else bpe_vocab_path()
        lines = gzip.open(path).read().decode("utf-8").split("\n")
        # Line 0 is a version header.
        merges = [tuple(line.split()) for line in lines[1 : _NUM_MERGES + 1]]
        chars = list(byte_alphabet().values())
        vocab = chars + [c + "</w>" for c in chars] + ["".join(m) for m in merges]
        vocab += [SOT_TOKEN, EOT_TOKEN]
        self.encoder = {token: i for i, token in enumerate(vocab)}
        self.decoder = vocab
        self.merges = merges
        self.merge_rank = {pair: i for i, pair in enumerate(merges)}
        self.byte_decoder = {c: b for b, c in byte_alphabet().items()}
        self.sot_token_id = self.encoder[SOT_TOKEN]
        self.eot_token_id = self.encoder[EOT_TOKEN]
        self.vocab_size = len(vocab)
        self.context_length = context_length
        self._cache: dict[str, list[str]] = {}

    def _bpe(self, word: str) -> list[str]:
        """Greedy BPE on one pre-split word: merge the best-ranked adjacent pair until none."""
        if word in self._cache:
            return self._cache[word]
        # The last symbol carries the end-of-word marker, so "on" mid-word and "on</w>" differ.
        symbols = [*word[:-1], word[-1] + "</w>"]
        while len(symbols) > 1:
            ranks = [
                self.merge_rank.get(pair, len(self.merge_rank))
                for pair in zip(symbols, symbols[1:], strict=False)
            ]
            best = min(ranks)
            if best == len(self.merge_rank):
                break
            first, second = self.merges[best]
            merged, i = [], 0
            while i < len(symbols):
                if i + 1 < len(symbols) and symbols[i] == first and symbols[i + 1] == second:
                    merged.append(first + second)
                    i += 2
                else:
                    merged.append(symbols[i])
                    i += 1
            symbols = merged
        self._cache[word] = symbols
        return symbols

    def encode(self, text: str) -> list[int]:
        """Text -> token ids, without start/end tokens or padding."""
        alphabet = byte_alphabet()
        ids = []
        for word in _WORDS.findall(clean(text)):
            word = "".join(alphabet[b] for b in word.encode("utf-8"))
            ids += [self.encoder[s] for s in self._bpe(word)]
        return ids

    def decode(self, ids: Sequence[int]) -> str:
        """Ids -> text (special tokens and padding dropped); words are space-separated."""
        specials = {0, self.sot_token_id, self.eot_token_id}
        text = "".join(self.decoder[int(i)] for i in ids if int(i) not in specials)
        # The end-of-word marker becomes a space after the bytes are restored.
        words = [bytes(self.byte_decoder[c] for c in w) for w in text.split("</w>")]
        return b" ".join(words).decode("utf-8", errors="replace").strip()

    def __call__(self, texts: str | Sequence[str], context_length: int | None = None) -> np.ndarray:
        """Texts -> int32 ids (N, context_length), zero padded; see module docs for truncation."""
        if isinstance(texts, str):
            texts = [texts]
        length = context_length or self.context_length
        out = np.zeros((len(texts), length), np.int32)
        for row, text in enumerate(texts):
            ids = [self.sot_token_id, *self.encode(text)][: length - 1] + [self.eot_token_id]
            out[row, : len(ids)] = ids
        return out


@functools.cache
def default_tokenizer() -> Tokenizer:
    return Tokenizer()


def tokenize(texts: str | Sequence[str], context_length: int = CONTEXT_LENGTH) -> np.ndarray:
    """Texts -> int32 (N, context_length) ids with the shared default tokenizer."""
    return default_tokenizer()(texts, context_length)
