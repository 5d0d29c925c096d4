"""Tiny PaliGemma-layout tokenizer: layout, fixture equality, save / AutoTokenizer round trip."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from transformers import AutoTokenizer

from spatialvla.tiny_tokenizer import (
    DEFAULT_WORDS,
    action_token,
    build_tiny_tokenizer,
    normalise_words,
)

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "official_a"


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


def _fixture_or_skip() -> Path:
    if not (FIXTURE / "checkpoint" / "tokenizer.json").is_file():
        pytest.fail(f"{FIXTURE / 'checkpoint' / 'tokenizer.json'} is missing (tests/fixtures/README.md)")
    return FIXTURE


def test_default_layout(tok):
    ids = tok.convert_tokens_to_ids
    assert [ids(t) for t in ("<pad>", "<eos>", "<bos>", "<unk>", "\n")] == [0, 1, 2, 3, 4]
    assert (tok.pad_token_id, tok.eos_token_id, tok.bos_token_id, tok.unk_token_id) == (0, 1, 2, 3)
    assert ids(DEFAULT_WORDS[0]) == 5 and ids(DEFAULT_WORDS[-1]) == 85
    assert ids("<loc0000>") == 86 and ids("<loc1023>") == 1109
    assert ids("<seg000>") == 1110 and ids("<seg127>") == 1237
    assert ids("<image>") == 1238
    assert ids([action_token(i) for i in range(130)]) == list(range(1239, 1369))
    assert len(tok) == 1369
    assert tok.padding_side == "left"
    assert "<image>" in tok.all_special_tokens


@pytest.mark.parametrize(
    "words, n_actions", [(["hello", "world"], 7), (["a"], 0), (["x", "y", "z", "?"], 8194)]
)
def test_custom_layout(words, n_actions):
    tok = build_tiny_tokenizer(words=words, num_action_tokens=n_actions)
    w = len(words)
    image = 4 + w + 1024 + 128 + 1
    assert tok.convert_tokens_to_ids("<image>") == image
    assert tok.convert_tokens_to_ids(words) == list(range(5, 5 + w))
    assert len(tok) == image + 1 + n_actions
    if n_actions:
        assert tok.convert_tokens_to_ids(action_token(0)) == image + 1
        assert tok.convert_tokens_to_ids(action_token(n_actions - 1)) == image + n_actions


def test_splitting_rules(tok):
    enc = tok("Put the red cube.\nnear zucchini", add_special_tokens=False)["input_ids"]
    # no lower-casing inside the tokenizer (the processor lower-cases); "\n" is its own token
    assert enc == [3, 10, 13, 23, 5, 4, 34, 3]
    assert tok("<image><bos>put\n\n", add_special_tokens=False)["input_ids"] == [1238, 2, 7, 4, 4]
    assert tok("put the", add_special_tokens=True)["input_ids"] == [7, 10]  # adds no <bos>/<eos> itself


def test_matches_fixture_tokenizer(tok):
    fx = _fixture_or_skip()
    ref = json.loads((fx / "checkpoint" / "tokenizer.json").read_text())
    mine = json.loads(tok.backend_tokenizer.to_str())
    assert mine["model"]["vocab"] == ref["model"]["vocab"]
    assert mine["added_tokens"] == ref["added_tokens"]
    assert mine["pre_tokenizer"] == ref["pre_tokenizer"]
    cases = json.loads((fx / "expected.json").read_text())["tokenizer_cases"]
    for case in cases:
        assert tok(case["text"], add_special_tokens=False)["input_ids"] == case["ids"], case["text"]


def test_save_and_autotokenizer_round_trip(tok, tmp_path):
    tok.save_pretrained(tmp_path)
    back = AutoTokenizer.from_pretrained(tmp_path)
    assert len(back) == len(tok)
    assert back.get_vocab() == tok.get_vocab()
    assert back.padding_side == "left"
    assert (back.pad_token_id, back.eos_token_id, back.bos_token_id, back.unk_token_id) == (0, 1, 2, 3)
    text = "<image><bos>open the top drawer\n<ACTION00005><ACTION00129><eos>"
    assert (
        back(text, add_special_tokens=False)["input_ids"] == tok(text, add_special_tokens=False)["input_ids"]
    )


def test_word_list_is_normalised():
    tok = build_tiny_tokenizer(["put", "put", "don't", "two words", "cube."])
    assert tok.convert_tokens_to_ids(["put", "don", "'", "t", "two", "words", "cube", "."]) == list(
        range(5, 13)
    )
    assert tok.convert_tokens_to_ids("<image>") == 4 + 8 + 1024 + 128 + 1
    assert tok("don't put the cube.", add_special_tokens=False)["input_ids"] == [6, 7, 8, 5, 3, 11, 12]
    assert normalise_words(DEFAULT_WORDS) == list(DEFAULT_WORDS)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(DEFAULT_WORDS[2:] + ["zzz"]), st.sampled_from([" ", "  ", "\n", "\t"]))
    )
)
def test_words_map_to_their_ids(tok, pieces):
    text = "".join(w + sep for w, sep in pieces)
    vocab = tok.get_vocab()
    expected = []
    for w, sep in pieces:
        expected.append(vocab.get(w, 3))
        if sep == "\n":
            expected.append(4)
    assert tok(text, add_special_tokens=False)["input_ids"] == expected
