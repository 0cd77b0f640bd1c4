"""The shipped agents: each agent file's --eval gives its card's success rate, and the cards'
intervals are Wilson's."""
from __future__ import annotations

import csv
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import cards  # noqa: E402


def test_the_wilson_interval_matches_known_values_and_stays_in_0_1():
    low, high = cards.wilson(50, 100)
    assert (round(low, 3), round(high, 3)) == (0.404, 0.596)
    assert cards.wilson(0, 100)[0] == 0.0 and 0.03 < cards.wilson(0, 100)[1] < 0.04  # no successes: not [0, 0]
    assert cards.wilson(100, 100)[1] == pytest.approx(1.0)


def shipped() -> list[dict]:
    if not os.path.exists(cards.CARDS):
        return []
    with open(cards.CARDS) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("card", shipped(), ids=[c["agent"] for c in shipped()])
def test_each_shipped_agent_evaluates_to_its_cards_success_rate(card):
    """Exactly on the card's CPU model; elsewhere within the card's interval, as the last bit of a
    product may round otherwise there, even with the same bf16 engine."""
    success, episodes = cards.evaluate(os.path.join(HERE, f"{card['agent']}.pt"))
    assert episodes == int(card["eval_episodes"])
    if card["cpu"] == cards.cpu_model():
        assert f"{success:.2f}" == card["success"]
    else:
        assert float(card["ci_low"]) <= success <= float(card["ci_high"])
