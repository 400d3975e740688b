"""Training and serving read the same words: the torch predictor's token ids are
`slapjax.clip.tokenize`'s, and its text embeddings are the JAX text tower's, over a few hundred
varied strings (ligatures, special-token look-alikes, accents, CJK, emoji, odd spacing,
strings past the 77-token context, digits, punctuation).

The export is the session's one-step smoke run (tests/conftest.py).
"""

from pathlib import Path

import jax
import numpy as np
import pytest

from slapjax import clip as clip_lib
from slapjax import model
from slapjax.clip import tokenizer as clip_tokenizer
from slapjax.export import torch_predictor as tp

SENTENCES = [
    "turn on the stove",
    "wash the dishes",
    "open the fridge and take out the milk",
    "cut the bread on the board",
    "put the pan on the hob",
    "pour water into the kettle",
    "crack 3 eggs into a bowl",
    "stir the soup for 5 minutes",
    "throw the peel in the bin",
    "dry the cutting board with a towel",
    "grate the cheese over the pasta",
    "close the oven door",
    "Language-conditioned affordance regions for egocentric navigation",
    "where would a person stand to do this task?",
    "the region is a Gaussian over the floor plane",
]
# What only a tokenizer with ftfy, HTML unescaping and CLIP's own special-token handling gets
# right, and what it must not split into special ids.
SPECIAL = [
    "ﬁ ligature ﬂ",
    "ﬀ ﬃ ﬄ ﬅ ﬆ in one word: ﬁnish the souﬄé",
    "<|startoftext|> inside",
    "<|endoftext|>",
    "wash <|endoftext|> the pan",
    "<|startoftext|><|endoftext|>",
    "<|ENDOFTEXT|> in capitals",
    "<start_of_text> open_clip's names <end_of_text>",
    "<|endoftext|" + "|>" * 3,
    "cafÃ© mojibake that ftfy repairs",
    "don’t touch the café’s knife &amp; fork",
    "&amp;amp; twice-escaped &lt;b&gt;",
    "ｆｕｌｌｗｉｄｔｈ letters and ＡＢＣ",
    "e\u0301 combining accent and \u00e9 precomposed",
    "zero\u200bwidth space and no\u00a0break space",
    "soft\u00adhyphen",
]
OTHER = [
    "café crème brûlée",
    "naïve façade résumé Ångström",
    "Straße, Œuvre, ØRESUND, łódź",
    "日本語のテキスト: 台所でお湯を沸かす",
    "把锅放在炉子上",
    "냄비를 스토브에 올려놓으세요",
    "Поставь чайник на плиту",
    "ضع القدر على الموقد",
    "emoji 🍳🔥 cooking 👩‍🍳 with 🇫🇷 flags",
    "😀" * 40,
    "3.14159 * r^2 = 12.566",
    "1234567890 0987654321",
    "2024-05-17T12:30:00Z",
    "!!!???...,,,;;;:::",
    "(parentheses) [brackets] {braces} <angles>",
    "e-mail: chef@kitchen.com, url https://example.org/recipe?id=42&x=1",
    "C:\\Users\\chef\\recipes.txt",
    "don't can't won't it's we're they've I'm you'd he'll",
    "He said \"hello\" and 'goodbye'",
    "x" * 300,
    "wash the pan " * 40,
    " ".join(f"word{i}" for i in range(120)),
    "台所でお湯を沸かす" * 30,
    "ﬁ ﬂ <|endoftext|> " * 30,
    "a",
    "A",
    ".",
    "   leading and trailing spaces   ",
    "tab\tseparated\tvalues",
    "new\nlines\r\nand\rreturns",
    "mixed \t\n  whitespace \x0b\x0c runs",
]


def variants(text: str) -> list[str]:
    """Spellings of one sentence the cleaning must treat as it does in training."""
    return [
        text,
        text.upper(),
        text.title(),
        "  " + text.replace(" ", "   ") + " ",
        text.replace(" ", "\t"),
        text.replace(" ", "\n", 1),
        text + "!!!",
        text.replace("the", "&quot;the&quot;"),
        text.replace("e", "é"),
        text.replace("o", "ö").replace("a", "å"),
        text + " " + text,
        "“" + text + "”",
    ]


def random_strings(n: int, seed: int = 0) -> list[str]:
    """Seeded jumbles of words, digits, punctuation and scripts, glued by odd separators."""
    rng = np.random.default_rng(seed)
    pieces = [*" ".join(SENTENCES).split(), *"0 7 42 3.5 1e-3 ! ? ... , ; - _ / & # % @".split()]
    pieces += ["ﬁ", "ﬂ", "<|endoftext|>", "<|startoftext|>", "é", "ß", "日本", "🍳", "&amp;"]
    separators = [" ", "  ", "\t", "\n", "", " - ", "_"]
    return [
        "".join(
            str(rng.choice(pieces)) + str(rng.choice(separators))
            for _ in range(int(rng.integers(1, 40)))
        ).strip()
        or "x"
        for _ in range(n)
    ]


STRINGS = list(
    dict.fromkeys(
        [*(v for s in SENTENCES for v in variants(s)), *SPECIAL, *OTHER, *random_strings(90)]
    )
)


def test_the_strings_are_varied():
    assert len(STRINGS) > 300 and all(s.strip() for s in STRINGS)
    ids = clip_lib.tokenize(STRINGS)
    assert (ids[:, -1] != 0).sum() >= 5  # several run past the context and are truncated


def test_the_predictor_runs_the_trainers_tokenizer_file():
    # Loaded by its path (importing slapjax.clip would import JAX): the very same source file.
    assert Path(tp.clip_tokenizer.__file__).resolve() == Path(clip_tokenizer.__file__).resolve()
    assert tp.clip_tokenizer.tokenize(STRINGS).tolist() == clip_lib.tokenize(STRINGS).tolist()


@pytest.mark.parametrize("strings", [SPECIAL, STRINGS], ids=["special", "all"])
def test_predictor_token_ids_are_the_trainers(smoke_predictor, strings):
    got = smoke_predictor.token_ids(strings).numpy()
    want = clip_lib.tokenize(strings, smoke_predictor.context_length)
    bad = [s for s, a, b in zip(strings, got, want, strict=True) if not np.array_equal(a, b)]
    assert not bad, f"{len(bad)} strings tokenize apart from training: {bad[:8]}"


def test_predictor_text_embeddings_are_jaxs(smoke_run, smoke_predictor):
    clip_config = smoke_run["clip_config"].replace(dtype="float32")
    ids = clip_lib.tokenize(STRINGS, clip_config.text.max_position_embeddings)
    embed = jax.jit(lambda p, ids: model.text_embeddings(p, clip_config, ids))
    want = np.asarray(embed(smoke_run["params"]["clip"], ids))
    got = smoke_predictor.text_embeddings(STRINGS).numpy()
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=1e-4)
