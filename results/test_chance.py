"""results/chance.py: the zero-action chance level it measures is the one the reference reports."""
import chance


def test_fetchpush_zero_action_success_over_200_episodes_is_the_references_5_5_percent():
    # shared/reference-implementation.md: "FetchPush-v4 succeeds in 5.5% of episodes (200 episodes)"
    assert chance.zero_action_success("FetchPush-v4", 200) == 0.055
