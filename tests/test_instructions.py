"""Task instructions: the vocabulary from the templates, tokenization, held-out sentences."""

import itertools

import numpy as np
import pytest

from gensp_jax.tasks.instructions import (
    PAD, detokenize, instruction_set, template_slots, tokenize, vocabulary_of, words,
)

TEMPLATES = ("reach the target with the {size} {weight} arm", "use the {size} {weight} arm to touch the target")
PARAPHRASES = ("move the tip of the {weight} {size} arm onto the target",)
SLOTS = {"size": ("short", "long"), "weight": ("light", "heavy")}


def words_of(raw):
    return {"size": "long" if raw[0] > 0.5 else "short", "weight": "heavy" if raw[1] > 1.0 else "light"}


def test_vocabulary_holds_every_word_the_templates_can_produce_and_padding_first():
    vocab, length = vocabulary_of(TEMPLATES + PARAPHRASES, SLOTS)
    assert vocab[0] == PAD and len(set(vocab)) == len(vocab)
    produced = set()
    for t in TEMPLATES + PARAPHRASES:
        for combo in itertools.product(*(SLOTS[n] for n in template_slots(t))):
            ws = words(t.format(**dict(zip(template_slots(t), combo))))
            produced.update(ws)
            assert len(ws) <= length
    assert produced == set(vocab[1:])
    assert length == max(len(words(t.format(size="x", weight="y"))) for t in TEMPLATES + PARAPHRASES)


def test_tokenize_round_trips_every_producible_sentence():
    vocab, length = vocabulary_of(TEMPLATES + PARAPHRASES, SLOTS)
    for t in TEMPLATES + PARAPHRASES:
        for size, weight in itertools.product(SLOTS["size"], SLOTS["weight"]):
            text = t.format(size=size, weight=weight)
            tokens = tokenize(text, vocab, length)
            assert tokens.dtype == np.int32 and tokens.shape == (length,)
            assert detokenize(tokens, vocab) == " ".join(words(text))
            n = len(words(text))
            assert np.all(tokens[:n] > 0) and np.all(tokens[n:] == 0)


def test_tokenize_is_case_and_punctuation_blind():
    vocab, length = vocabulary_of(TEMPLATES, SLOTS)
    a = tokenize("Reach the target, with the long light arm.", vocab, length)
    b = tokenize("reach the target with the long light arm", vocab, length)
    np.testing.assert_array_equal(a, b)


def test_unknown_word_is_an_error_naming_it():
    vocab, length = vocabulary_of(TEMPLATES, SLOTS)
    with pytest.raises(ValueError, match="unknown word 'purple'"):
        tokenize("reach the target with the purple arm", vocab, length)
    with pytest.raises(ValueError, match="unknown word '<pad>'"):
        tokenize("reach <pad>", vocab, length)
    with pytest.raises(ValueError, match="at most"):
        tokenize(" ".join(["the"] * (length + 1)), vocab, length)
    for empty in ("", " ", ".", ",,,"):  # all padding: nothing the encoder could read
        with pytest.raises(ValueError, match="has no words"):
            tokenize(empty, vocab, length)


def test_instruction_set_templates_paraphrases_and_new_combinations():
    train_raw = np.array([[0.3, 0.5], [0.8, 0.5], [0.3, 1.5]])
    held_raw = np.array([[0.9, 1.4], [0.3, 0.5]])  # a new combination (long heavy); a training task's copy
    instr = instruction_set(TEMPLATES, PARAPHRASES, SLOTS, words_of, train_raw, held_raw, paraphrased=[False, True])
    assert instr.train == ("reach the target with the short light arm", "use the long light arm to touch the target",
                           "reach the target with the short heavy arm")
    assert instr.heldout == ("reach the target with the long heavy arm",
                             "move the tip of the light short arm onto the target")
    train_words = {w for t in instr.train for w in words(t)}
    held_words = {w for t in instr.heldout for w in words(t)}
    assert "long" in train_words and "heavy" in train_words      # known words ...
    assert ("long", "heavy") not in {(words_of(r)["size"], words_of(r)["weight"]) for r in train_raw}  # ... new combination
    assert {"move", "tip", "of", "onto"} <= held_words - train_words  # the paraphrase's own words
    tokens = instr.tokens("heldout")
    assert tokens.shape == (2, instr.length) and tokens.dtype == np.int32
    assert [detokenize(t, instr.vocabulary) for t in tokens] == list(instr.heldout)


def test_instruction_set_refuses_undeclared_slots_and_words():
    with pytest.raises(ValueError, match="undeclared slot 'colour'"):
        instruction_set(("reach with the {colour} arm",), (), SLOTS, words_of, np.zeros((1, 2)), np.zeros((1, 2)))
    bad = lambda raw: {"size": "huge", "weight": "light"}
    with pytest.raises(ValueError, match="word 'huge'"):
        instruction_set(TEMPLATES, PARAPHRASES, SLOTS, bad, np.zeros((1, 2)), np.zeros((1, 2)))
