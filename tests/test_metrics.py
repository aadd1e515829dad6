from __future__ import annotations

import pytest

from memctrl.metrics import EpisodeRecord, paired_comparisons, paired_difference, summarize, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == pytest.approx(1.0)


def test_summary_follows_the_paper_definitions():
    records = [
        EpisodeRecord("base", 0, True, steps=10, kept=5, invalid=1),
        EpisodeRecord("base", 1, False, steps=10, kept=1, invalid=3),
        EpisodeRecord("spatial", 0, True, steps=4, kept=4, invalid=0),
        EpisodeRecord("spatial", 1, True, steps=4, kept=0, invalid=0),
    ]
    m = summarize(records, ["base", "spatial"])
    assert m["success"] == {"base": 0.5, "spatial": 1.0, "avg": 0.75}
    assert m["kept_fraction"] == pytest.approx((0.5 + 0.1 + 1.0 + 0.0) / 4)
    assert m["memory_efficiency"] == pytest.approx(1 - m["kept_fraction"])
    assert m["invalid_actions"] == 1.0
    assert m["weighted_score"] == pytest.approx(0.75 * (1 - m["kept_fraction"]))
    assert m["episodes"] == 4


def test_summary_names_missing_subsets():
    with pytest.raises(ValueError, match="no evaluated episodes for subsets \\['spatial'\\]"):
        summarize([EpisodeRecord("base", 0, True, 1, 1, 0)], ["base", "spatial"])


def test_summary_keeps_per_episode_outcomes_in_episode_order():
    records = [EpisodeRecord("base", 1, False, 3, 0, 0), EpisodeRecord("base", 0, True, 3, 0, 0),
               EpisodeRecord("spatial", 0, True, 3, 0, 0)]  # fmt: skip
    assert summarize(records, ["base", "spatial"])["outcomes"] == {"base": [1, 0], "spatial": [1]}


def test_paired_difference_known_values():
    # differences +1, +1, 0, 0: mean 0.5, sd sqrt(1/3), half-width 1.96 · sd / 2
    out = paired_difference({"base": [1, 1], "spatial": [0, 1]}, {"base": [0, 0], "spatial": [0, 1]})
    half = 1.959964 * (1 / 3) ** 0.5 / 2
    assert out["diff"] == 0.5 and out["episodes"] == 4
    assert out["ci95"] == pytest.approx([0.5 - half, 0.5 + half])
    same = paired_difference({"base": [1, 0, 1]}, {"base": [1, 0, 1]})
    assert same == {"diff": 0.0, "ci95": [0.0, 0.0], "episodes": 3}


def test_paired_difference_is_tighter_than_separate_intervals_when_episodes_agree():
    # Two gates that differ on 10 of 200 episodes, always in a's favour: separate 95% intervals overlap,
    # yet the paired difference is clearly above 0.
    a, b = [1] * 110 + [0] * 90, [1] * 100 + [0] * 100
    lo_a, _ = wilson_interval(sum(a), len(a))
    _, hi_b = wilson_interval(sum(b), len(b))
    assert lo_a < hi_b
    assert paired_difference({"base": a}, {"base": b})["ci95"][0] > 0


def test_paired_difference_needs_the_same_episodes():
    with pytest.raises(ValueError, match="the same episodes"):
        paired_difference({"base": [1, 0]}, {"base": [1]})
    with pytest.raises(ValueError, match="the same episodes"):
        paired_difference({"base": [1]}, {"spatial": [1]})


def test_paired_comparisons_match_each_head_to_its_own_random_gate():
    def method(*outcomes):
        return {"outcomes": {"base": list(outcomes)}}

    methods = {
        "none": method(0, 0),
        "complete": method(1, 0),
        "head_rl": method(1, 1),
        "random_rl": method(0, 1),
        "head_paper": method(1, 0),
        "random_paper": method(1, 0),
        "novelty": {"success": {}},  # evaluated before outcomes were recorded: skipped
    }
    paired = paired_comparisons(methods)
    assert set(paired) == {"head_rl", "head_paper"}
    assert set(paired["head_rl"]) == {"none", "complete", "random"}
    assert paired["head_rl"]["none"]["diff"] == 1.0
    assert paired["head_rl"]["random"]["diff"] == 0.5  # against random_rl, not random_paper
    assert paired["head_paper"]["random"]["diff"] == 0.0
