"""last-eval's report on the outcomes that used to break it: a level won or lost in every episode."""

import pytest

from last_ros.evaluate.report import wilson, write_report
from last_ros.evaluate.rollout import EpisodeResult


@pytest.mark.parametrize("n", [1, 4, 10, 14, 69, 100, 1000])
def test_a_wilson_interval_holds_its_rate_at_every_count(n):
    for s in range(n + 1):
        p, low, high = wilson(s, n)
        assert 0.0 <= low <= p <= high <= 1.0, (s, n)


def test_the_report_draws_levels_won_and_lost_in_every_episode(tmp_path):
    won = [EpisodeResult("last", "BabyAI-GoToLocal-v0", seed, True, 5, 0.9, False) for seed in range(4)]
    lost = [EpisodeResult("last", "BabyAI-PickupLoc-v0", seed, False, 64, 0.0, True) for seed in range(69)]
    report = write_report(won + lost, ["BabyAI-GoToLocal-v0", "BabyAI-PickupLoc-v0"], tmp_path)
    assert (tmp_path / "success.png").stat().st_size > 0 and (tmp_path / "table.md").exists()
    assert report["rows"][0]["BabyAI-GoToLocal-v0"][:3] == (1.0, wilson(4, 4)[1], 1.0)
