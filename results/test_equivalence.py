"""results/equivalence.py: which columns two versions' logs must share to the last digit."""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import equivalence  # noqa: E402
import mhrl  # noqa: E402


def test_logs_are_the_same_numbers_whatever_their_wall_times_and_provenance_but_not_a_digit_of_a_loss(tmp_path):
    row = {"epoch": 1, "critic_loss": 0.25, "success_rate": 0.5, "epoch_seconds": 3.1, "code_sha256": "aaaaaaaaaaaa"}
    mhrl.write_csv(str(tmp_path / "old.csv"), [row])
    mhrl.write_csv(str(tmp_path / "new.csv"), [{**row, "epoch_seconds": 9.9, "code_sha256": "bbbbbbbbbbbb"}])
    assert equivalence.first_difference(str(tmp_path / "old.csv"), str(tmp_path / "new.csv")) is None
    mhrl.write_csv(str(tmp_path / "loss.csv"), [{**row, "critic_loss": 0.2500001}])
    assert "critic_loss" in equivalence.first_difference(str(tmp_path / "old.csv"), str(tmp_path / "loss.csv"))
    mhrl.write_csv(str(tmp_path / "more.csv"), [{**row, "bound_gap": 0.1}])  # a column only one side has
    assert "bound_gap" in equivalence.first_difference(str(tmp_path / "old.csv"), str(tmp_path / "more.csv"))


def test_a_settings_column_that_only_the_newer_log_has_is_not_a_difference_but_differing_values_are(tmp_path):
    row = {"epoch": 1, "critic_loss": 0.25, "precision": "fp32"}
    mhrl.write_csv(str(tmp_path / "old.csv"), [row])
    mhrl.write_csv(str(tmp_path / "new.csv"), [{**row, "env": "FetchPush-v4", "hops": 2}])
    assert equivalence.first_difference(str(tmp_path / "old.csv"), str(tmp_path / "new.csv")) is None
    mhrl.write_csv(str(tmp_path / "other.csv"), [{**row, "env": "FetchSlide-v4", "hops": 2}])
    assert "env" in equivalence.first_difference(str(tmp_path / "new.csv"), str(tmp_path / "other.csv"))
    mhrl.write_csv(str(tmp_path / "bf16.csv"), [{**row, "precision": "bf16"}])
    assert "precision" in equivalence.first_difference(str(tmp_path / "old.csv"), str(tmp_path / "bf16.csv"))
