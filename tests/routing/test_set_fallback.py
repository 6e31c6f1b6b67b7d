"""The set-level fallback (:mod:`apekit.routing.set_fallback`); the outside-the-support flags a
support-aware decision carries are tested with the support-aware router
(``test_support_and_mix.py``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apekit.routing.set_fallback import (DEFAULT_MAX_SHARE, SupportShareMonitor, fallback_mask, set_fallback,
                                         set_falls_back, split_support)


def test_a_set_falls_back_only_above_the_share():
    choice = np.array([0, 0, 1, 0, 0])
    two = np.array([True, True, False, False, False])  # 40% outside
    assert set_fallback(choice, two, rule_index=1, max_share=0.4).tolist() == [0, 0, 1, 0, 0]  # at: kept
    assert set_fallback(choice, two, rule_index=1, max_share=0.39).tolist() == [1] * 5
    t = set_fallback(torch.tensor(choice), torch.tensor(two), rule_index=2, max_share=0.2)
    assert isinstance(t, torch.Tensor) and t.tolist() == [2] * 5
    empty = np.zeros(0, np.int64)
    assert set_fallback(empty, np.zeros(0, bool), rule_index=1).shape == (0,)
    with pytest.raises(ValueError, match=r"\[N\]"):
        set_fallback(choice, two[:3], rule_index=1)
    with pytest.raises(ValueError, match="max_share"):
        set_fallback(choice, two, rule_index=1, max_share=1.5)
    assert 0.0 < DEFAULT_MAX_SHARE < 1.0


def test_the_fallback_mask_is_the_whole_set_the_outside_samples_or_none():
    two = np.array([True, True, False, False, False])  # 40% outside
    assert set_falls_back(two, max_share=0.39) and not set_falls_back(two, max_share=0.4)
    assert not set_falls_back(np.zeros(0, bool)) and set_falls_back(torch.tensor(two), max_share=0.2)
    # the set falls back: every sample, for both set-level forms
    for per_sample in (True, False):
        assert fallback_mask(two, per_sample=per_sample, max_share=0.39).tolist() == [True] * 5
    # it stays: `@set` keeps the per-sample fallback, `@set-only` none
    assert fallback_mask(two, per_sample=True, max_share=0.4).tolist() == two.tolist()
    assert fallback_mask(two, per_sample=False, max_share=0.4).tolist() == [False] * 5
    assert fallback_mask(np.zeros(0, bool), per_sample=True).shape == (0,)
    with pytest.raises(ValueError, match=r"\[N\]"):
        fallback_mask(np.zeros((2, 2), bool), per_sample=True)
    with pytest.raises(ValueError, match="max_share"):
        fallback_mask(two, per_sample=True, max_share=-0.1)


def test_support_entries_name_their_set_level_form():
    assert split_support("cons@set") == ("cons", True, True)
    assert split_support("knn+cons") == ("knn+cons", False, True)
    only = split_support("cons@set-only")
    assert only == ("cons", True, False)
    assert (only.row, only.choice_row, only.support_row) == ("learned+cons@set-only", "learned", "learned+cons")
    at_set = split_support("learned+cons@set")  # a row name parses as its entry
    assert (at_set.row, at_set.choice_row, at_set.support_row) == ("learned+cons@set",) + ("learned+cons",) * 2
    assert split_support("knn").row == "learned+knn"
    from apekit.routing.novelty import needs_bootstrap

    assert needs_bootstrap(["bs@set"]) and not needs_bootstrap(["cons@set"])


def test_the_monitor_falls_back_once_enough_samples_say_so():
    m = SupportShareMonitor(0.4, min_samples=10)
    assert np.isnan(m.share) and not m.falls_back
    m.update(np.ones(6, bool))  # 6 of 6 outside, but fewer than 10 seen
    assert m.share == 1.0 and not m.falls_back
    assert m.route(np.zeros(3, np.int64), rule_index=1).tolist() == [0, 0, 0]
    m.update(torch.zeros(6, dtype=torch.bool))  # 6 of 12
    assert m.share == 0.5 and m.falls_back
    assert m.route(torch.zeros(3, dtype=torch.long), rule_index=1).tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="min_samples"):
        SupportShareMonitor(min_samples=0)
