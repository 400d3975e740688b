"""The CLIP BPE tokenizer against open_clip's SimpleTokenizer (the reference implementation).

Reference choice: open_clip's `tokenizer.py` is OpenAI's original tokenizer, so it is the
ground truth. Importing the `open_clip` package would need torchvision (not installed: the
Makefile installs open-clip-torch without dependencies), so the module is loaded by file path;
it only needs ftfy, regex, numpy and torch, all present in the test environment.
transformers' CLIPTokenizer is not used as a reference: its normalisation is a
re-implementation and is not what CLIP was trained with.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

from slapjax.clip import tokenizer as tok

STRINGS = [
    "turn on the stove",
    "Turn On The STOVE",
    "a photo of a cat.",
    "open the fridge, take out 2 eggs and close it",
    "I'm cutting the onion; it's sharp!",
    "they've washed the dishes — we'll dry them",
    "you'd better check the oven at 180°C",
    "Pour 250ml of milk (about 1 cup) into the pan",
    "don't touch!!! hot...",
    "stir-fry vegetables & tofu",
    "",
    "   lots   of\twhitespace\n here  ",
    "café crème brûlée",
    "日本語のテキスト",
    "emoji 🍳🔥 cooking",
    "&amp; html &lt;entities&gt; &amp;amp;",
    "CamelCaseWordsAndNUMBERS123",
    "e-mail: chef@kitchen.com, url https://example.org/recipe?id=42",
    "x" * 300,
    "wash the pan " * 40,
    "Let's see: 3.14159 * r^2",
    "naïve façade résumé",
    "He said \"hello\" and 'goodbye'",
    "tab\tseparated\tvalues",
]


@pytest.fixture(scope="module")
def reference():
    path = tok.bpe_vocab_path().parent / "tokenizer.py"
    spec = importlib.util.spec_from_file_location("_open_clip_tokenizer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.SimpleTokenizer(str(tok.bpe_vocab_path()))


def test_matches_open_clip(reference):
    ours = tok.tokenize(STRINGS)
    ref = reference(STRINGS).numpy()
    for text, a, b in zip(STRINGS, ours, ref, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=repr(text[:60]))
    assert ours.dtype == np.int32 and ours.shape == (len(STRINGS), 77)


def test_known_ids_and_specials():
    ids = tok.tokenize("turn on the stove")
    expected = np.zeros((1, 77), np.int32)
    expected[0, :6] = [49406, 2105, 525, 518, 21423, 49407]
    np.testing.assert_array_equal(ids, expected)
    tokenizer = tok.default_tokenizer()
    assert tokenizer.vocab_size == 49408
    assert (tokenizer.sot_token_id, tokenizer.eot_token_id) == (49406, 49407)
    assert tokenizer.decode(ids[0]) == "turn on the stove"


def test_truncation_keeps_end_of_text(reference):
    text = "wash the pan " * 40
    ids = tok.tokenize(text)[0]
    assert ids[0] == 49406 and ids[-1] == 49407 and np.all(ids != 0)
    assert ids.tolist() == [49406, *tok.default_tokenizer().encode(text)[:75], 49407]
    short = tok.tokenize(text, context_length=16)
    np.testing.assert_array_equal(short, reference([text], context_length=16).numpy())


def test_needs_neither_torch_nor_open_clip_import():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import slapjax.clip as clip\n"
        "ids = clip.tokenize(['turn on the stove'])\n"
        "assert ids[0, :6].tolist() == [49406, 2105, 525, 518, 21423, 49407]\n"
        "assert 'open_clip' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
