"""Tests of sim.py's instruction paraphrases (train.py --instruction-paraphrases): each keeps the
variation's meaning (its colours, in its order), none uses the corrupted split's words, and the
draw is a pure function of (task, variation, seed)."""
import re

import pytest

import sim

COLOUR_WORDS = {c: (c, "grey") if c == "gray" else (c,) for c in sim.COLOURS}


def named_order(text: str) -> list[str]:
    """The palette colours a text names, in the order it asks for them: reading order, except in
    "X after the Y one", the grammar's one construction that names the later colour first."""
    found = []
    for c, words in COLOUR_WORDS.items():
        for w in words:
            found += [(m.start(), c) for m in re.finditer(rf"\b{w}\b", text.lower())]
    order = [c for _, c in sorted(found)]
    return order[::-1] if re.search(r"\bafter the (?!other\b)", text.lower()) else order


@pytest.mark.parametrize("task", sim.PARAPHRASED_TASKS)
def test_every_paraphrase_names_the_variations_colours_in_its_order(task):
    t = sim.get_task(task)
    for v in t.variation_ids("all")[::7]:
        colours = list(next(iter(t.variation_specs()[v].values())))
        texts = sim.paraphrases(task, v, 30, seed=0)
        assert len(texts) == len(set(texts)) == 30, (task, v)
        for text in texts:
            assert named_order(text) == colours, (task, v, text)


@pytest.mark.parametrize("task", sim.PARAPHRASED_TASKS)
def test_no_paraphrase_uses_a_corrupted_colour_word_or_repeats_a_template(task):
    synonyms = {s for s in sim.SYNONYMS.values() if s not in sim.COLOURS}
    for v in range(0, 200, 13):
        templates = set(sim.instructions(task, v))
        for text in sim.paraphrases(task, v, 30, seed=1):
            assert text not in templates
            assert not any(re.search(rf"\b{s}\b", text.lower()) for s in synonyms), text


def test_paraphrases_are_a_pure_function_of_task_variation_and_seed():
    assert sim.paraphrases("push_buttons", 5, 10, seed=0) == sim.paraphrases("push_buttons", 5, 10, seed=0)
    assert sim.paraphrases("push_buttons", 5, 10, seed=0) != sim.paraphrases("push_buttons", 5, 10, seed=1)
    assert sim.paraphrases("push_buttons", 5, 0) == []


def test_a_task_without_a_grammar_is_refused_by_name():
    with pytest.raises(ValueError, match="reach_target"):
        sim.paraphrases("reach_target", 0, 5)
