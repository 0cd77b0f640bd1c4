"""results/chance.py: the zero-action chance level it measures is the one results/stats.py uses."""
import chance
import stats


def test_fetchpush_zero_action_success_over_200_episodes_is_the_chance_level_of_the_tables():
    assert chance.zero_action_success("FetchPush-v4", 200) == stats.CHANCE["FetchPush-v4"] == 0.055
