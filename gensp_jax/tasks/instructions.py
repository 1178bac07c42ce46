"""Task instructions: short templated sentences, a fixed vocabulary built from the family's
templates (no downloaded model), and their token ids.

A family that declares instructions describes each task in words: `slots` maps each slot of
its templates to the words it may take (`{"upper": ("short", "medium", "long"), ...}`) and
`words_of(raw) -> {slot: word}` picks a task's words from its raw parameters. Training tasks
read the `templates` (task i the template i mod T); held-out instructions are new
combinations of known words (the held-out tasks' instructions) and `paraphrases` (the same
words in templates no training task reads). The vocabulary holds every word any template can
produce, so a paraphrase has no unknown word; a word outside it is an error, never a silent
`<unk>`.

Token ids are int32, 0 is padding (`PAD`); an instruction-conditioned policy reads them as its
task's context (`policies.networks.ContextEncoder`, `policy.context=instruction`).
"""

from __future__ import annotations

import dataclasses
import itertools
import re
import string
from typing import Callable, Mapping

import jax
import numpy as np

PAD = "<pad>"


@dataclasses.dataclass(frozen=True)
class InstructionSet:
    """The instructions of a family's tasks and the vocabulary they are tokenized with.

    vocabulary: every word the templates can produce, `PAD` first (id 0).
    length: tokens per instruction (the longest sentence any template can produce).
    train / heldout: one instruction per training / held-out task, in the families' order.
    paraphrased: the training tasks whose paraphrases are held-out instructions too: an
    instruction-conditioned run's held-out family appends these tasks, read with `paraphrases`
    (`with_instruction_context`), their sentences at the end of `paraphrases`.
    """

    vocabulary: tuple[str, ...]
    length: int
    train: tuple[str, ...]
    heldout: tuple[str, ...]
    paraphrased: tuple[int, ...] = ()
    paraphrases: tuple[str, ...] = ()

    def tokens(self, split: str) -> np.ndarray:
        """`[M, length]` int32 token ids of the `train`, `heldout` or `paraphrases` instructions."""
        return np.stack([tokenize(t, self.vocabulary, self.length) for t in getattr(self, split)])


def words(text: str) -> list[str]:
    """The words of a sentence: lower case, split at whitespace, commas and full stops dropped."""
    return text.lower().replace(",", " ").replace(".", " ").split()


def tokenize(text: str, vocabulary: tuple[str, ...], length: int) -> np.ndarray:
    """`[length]` int32 ids of `text`'s words in `vocabulary`, padded with 0. A sentence without
    words, an unknown word or a sentence longer than `length` raises `ValueError` naming it."""
    index = {w: i for i, w in enumerate(vocabulary)}
    ws = words(text)
    if not ws:
        raise ValueError(f"instruction {text!r}: has no words")
    unknown = [w for w in ws if w not in index or w == PAD]
    if unknown:
        raise ValueError(f"instruction {text!r}: unknown word {unknown[0]!r}; the vocabulary is "
                         f"{', '.join(vocabulary[1:])}")
    if len(ws) > length:
        raise ValueError(f"instruction {text!r}: {len(ws)} words, at most {length}")
    return np.asarray([index[w] for w in ws] + [0] * (length - len(ws)), np.int32)


def detokenize(tokens, vocabulary: tuple[str, ...]) -> str:
    """The sentence of token ids (padding dropped): `tokenize`'s inverse on its words."""
    return " ".join(vocabulary[int(t)] for t in np.asarray(tokens).reshape(-1) if int(t) != 0)


def template_slots(template: str) -> tuple[str, ...]:
    return tuple(name for _, name, _, _ in string.Formatter().parse(template) if name)


def fill(template: str, chosen: Mapping[str, str]) -> str:
    return template.format(**chosen)


def vocabulary_of(templates, slots: Mapping[str, tuple[str, ...]]) -> tuple[tuple[str, ...], int]:
    """(vocabulary, length): every word of every sentence the templates can produce with the
    slots' words (sorted, `PAD` first), and the most words one such sentence has."""
    vocab, length = set(), 0
    for template in templates:
        names = template_slots(template)
        for combo in itertools.product(*(slots[n] for n in names)):
            ws = words(fill(template, dict(zip(names, combo))))
            vocab.update(ws)
            length = max(length, len(ws))
    return (PAD,) + tuple(sorted(vocab)), length


def instruction_set(templates, paraphrases, slots: Mapping[str, tuple[str, ...]],
                    words_of: Callable[[np.ndarray], Mapping[str, str]], train_raw, heldout_raw,
                    paraphrased=None) -> InstructionSet:
    """The family's `InstructionSet`: training task i reads `templates[i % T]` filled with
    `words_of(train_raw[i])`; held-out task j reads `templates[j % T]` with its own words, or
    where `paraphrased [M]` (bool) is set (the caller puts copies of training tasks there) the
    `paraphrases` in turn. Checks that every template names only declared slots and that
    `words_of` picks declared words."""
    templates, paraphrases = tuple(templates), tuple(paraphrases)
    for t in templates + paraphrases:
        missing = [n for n in template_slots(t) if n not in slots]
        if missing:
            raise ValueError(f"template {t!r} names undeclared slot {missing[0]!r}")
        if re.search(r"[^a-z0-9 ,.{}_\-]", t.lower()):
            raise ValueError(f"template {t!r}: only letters, digits, '-', ',' and '.' are words' characters")
    vocab, length = vocabulary_of(templates + paraphrases, slots)

    def sentence(raw, template):
        chosen = dict(words_of(np.asarray(raw)))
        for name, word in chosen.items():
            if word not in slots.get(name, ()):
                raise ValueError(f"slot {name!r}: word {word!r} is not one of {slots.get(name, ())}")
        return fill(template, chosen)

    mask = np.zeros(len(heldout_raw), bool) if paraphrased is None else np.asarray(paraphrased, bool)
    rank = np.cumsum(mask) - 1  # the how-manieth paraphrased row
    train = tuple(sentence(r, templates[i % len(templates)]) for i, r in enumerate(train_raw))
    heldout = tuple(sentence(r, paraphrases[rank[j] % len(paraphrases)] if mask[j] else templates[j % len(templates)])
                    for j, r in enumerate(heldout_raw))
    return InstructionSet(vocabulary=vocab, length=length, train=train, heldout=heldout)


def with_instruction_context(spec):
    """`spec` (a `FamilySpec` with `instructions`) whose train and held-out families' `descriptor`
    holds each task's instruction as token ids (float32 `[M, length]`, exact: ids < 2^24): the
    context input an instruction-conditioned policy reads in place of the normalized physical
    parameters. The held-out family also holds the `paraphrased` training tasks (each its own
    nearest task) with their paraphrases, regrouped by embodiment; the instructions' `heldout`
    texts follow that order. The raw descriptor (reports, the router's similarity) is unchanged."""
    instr = spec.instructions
    if instr is None:
        raise ValueError(f"family {spec.name} declares no task instructions")
    held, texts = spec.heldout.replace(descriptor=instr.tokens("heldout").astype(np.float32)), instr.heldout
    if instr.paraphrased:
        copies = spec.train.take(np.asarray(instr.paraphrased)).replace(
            descriptor=instr.tokens("paraphrases").astype(np.float32))
        held, order = append_tasks(held, copies)
        texts = tuple(np.asarray(texts + instr.paraphrases, object)[order])
    train = spec.train.replace(descriptor=instr.tokens("train").astype(np.float32))
    return dataclasses.replace(spec, train=train, heldout=held,
                               instructions=dataclasses.replace(instr, heldout=texts, paraphrased=(), paraphrases=()))


def append_tasks(family, extra):
    """(`family`'s tasks then `extra`'s, ordered by embodiment (stable), uniform weights; the order
    applied to the concatenation `[M + K]`). No demonstrations are carried."""
    cat = lambda a, b: None if a is None else np.concatenate([np.asarray(a), np.asarray(b)])
    emb = np.concatenate([family.embodiment(), extra.embodiment()])
    order = np.argsort(emb, kind="stable")
    n = len(emb)
    merged = family.replace(
        params=jax.tree.map(cat, family.params, extra.params), descriptor=cat(family.descriptor, extra.descriptor),
        weights=np.full((n,), 1.0 / n, np.float32), task_ids=cat(family.task_ids, extra.task_ids),
        raw_descriptor=cat(family.raw_descriptor, extra.raw_descriptor), data=None,
        obs_mask=jax.tree.map(cat, family.obs_mask, extra.obs_mask),
        act_mask=jax.tree.map(cat, family.act_mask, extra.act_mask), groups=None)
    merged = merged.take(order)
    if family.groups is not None:
        merged = merged.replace(groups=tuple(int(c) for c in np.bincount(emb, minlength=len(family.groups))))
    return merged, order
