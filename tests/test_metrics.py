from __future__ import annotations

import pytest

from memctrl.metrics import EpisodeRecord, summarize, wilson_interval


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
