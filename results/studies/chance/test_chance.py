"""results/studies/chance/chance.py: the zero-action chance level it measures is the one results/stats.py uses."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(os.path.dirname(HERE))]  # chance.py, results/ (stats.py)
import chance  # noqa: E402
import stats  # noqa: E402


def test_fetchpush_zero_action_success_over_200_episodes_is_the_chance_level_of_the_tables():
    assert chance.zero_action_success("FetchPush-v4", 200) == stats.CHANCE["FetchPush-v4"] == 0.055


def test_the_zero_action_on_a_seeds_evaluation_episodes_scores_what_its_untrained_runs_score():
    """Epoch 1 of Figure 3's PickAndPlace seed 2: flat, lambda=0 and lambda=1 all logged 0.02, the
    zero action's success on those episodes."""
    assert chance.zero_action_by_epoch("FetchPickAndPlace-v4", 2, 1) == [0.02]
