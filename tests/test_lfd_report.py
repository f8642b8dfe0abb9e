"""chapter3.md states a comparison only as the run's numbers have it: the words ("about a
quarter of", "as in the thesis", "either") are computed from the results, never written for
one run (issue 25: the page said "about a third" where a run measured 1.31x)."""
from __future__ import annotations

import pytest

from experiments.ch3.lfd_kit import THESIS
from experiments.ch3.lfd_report import _per_output_sentence, _thesis_34_sentence, share


@pytest.mark.parametrize("x, words", [(4.3 / 18.1, "about a quarter of"), (0.0010 / 0.0033, "about a third of"),
                                      (0.52, "about half of"), (1.31, "1.31x"), (0.41, "0.41x")])
def test_a_share_is_in_words_only_where_it_is_one(x, words):
    assert share(x) == words


def test_one_net_per_output_is_compared_with_the_thesis_as_measured():
    t31 = THESIS["3.1"]  # the thesis's mFFNNs average 0.0036, its FFNNs 0.0034: one net per output is worse there
    better = _per_output_sentence({"ffnn-5": 0.0012, "mffnn-5": 0.0010, "ffnn-10": 0.0011, "mffnn-10": 0.0010}, t31)
    worse = _per_output_sentence({"ffnn-5": 0.0010, "mffnn-5": 0.0012}, t31)
    assert "is better than one net for both (0.0010 against 0.0011" in better and "unlike in the thesis" in better
    assert "is worse than one net for both" in worse and "as in the thesis (0.0036 against 0.0033)" in worse
    assert _per_output_sentence({"ffnn-5": 0.001, "rnn-5": 0.002}, t31) == ""  # nothing to compare: nothing said


def test_the_thesis_table_3_4_is_told_apart_by_its_own_intervals():
    said = _thesis_34_sentence(overlap=True)
    assert said.startswith("The thesis's 87 % against 81 % over 30 runs each could not be told apart either")
    assert "about ±13 points at n = 30" in said
    assert "either" not in _thesis_34_sentence(overlap=False)  # this run told its rows apart: no "either"


def test_the_pages_prose_is_the_templates_and_every_block_is_written():
    """write_doc takes its run-independent prose from experiments/ch3/templates/chapter3.md: each
    block it names is there, and each block there is written (none left over to drift)."""
    import re

    from experiments.ch3 import lfd_report
    from experiments.common.tables import fill, prose_blocks
    blocks = prose_blocks(lfd_report.PROSE)
    named = set(re.findall(r'prose\("([^"]+)"', open(lfd_report.__file__).read()))
    assert named == set(blocks) and len(blocks) >= 15
    assert "{{approach,avoid}}" in blocks["how-static-world"]  # a brace of the text, not a field
    assert "sim/scenarios/{approach,avoid}_ext_{train,test}.json" in fill(blocks, "how-static-world")
    with pytest.raises(KeyError, match="'table-3.3' needs the value 'epochs_avoid'"):
        fill(blocks, "table-3.3")
    with pytest.raises(KeyError, match="no prose block 'nope'"):
        fill(blocks, "nope")
