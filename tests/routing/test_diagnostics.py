"""Router diagnostics on hand-built cases."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from apekit.errors import InvalidValueError
from apekit.routing.diagnostics import (gap_closed, oracle_labels, routing_accuracy, routing_diagnostics,
                                        routing_shares, rule_is_better, rule_preference_auroc)
from apekit.routing.ranking import oracle_choice

# Six samples, deep (column 0) vs rule (column 1).
ADE = np.array([[1.0, 2.0],   # deep better
                [3.0, 1.0],   # rule better
                [2.0, 2.0],   # tie -> rule
                [0.5, 4.0],   # deep better
                [5.0, 1.0],   # rule better
                [1.0, 1.5]])  # deep better
PREF = np.array([-1.0, 2.0, -0.5, -2.0, -0.1, 0.3])  # score(rule) - score(deep)
SCORES = np.stack([np.zeros(6), PREF], axis=1)
CHOICE = (PREF > 0).astype(np.int64)  # [0, 1, 0, 0, 0, 1]
DOMAINS = ["a", "a", "b", "b", "a", "b"]


def test_oracle_labels_break_ties_towards_the_later_candidate():
    assert oracle_labels(ADE).tolist() == [0, 1, 1, 0, 1, 0]
    ade3 = np.array([[1.0, 1.0, 2.0], [2.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 3.0, 0.5]])
    assert oracle_labels(ade3).tolist() == [1, 2, 2, 0]
    assert oracle_labels(ade3).tolist() == oracle_choice(torch.from_numpy(ade3)).tolist()
    # "rule is better" is pairwise, rule (last) vs deep (first).
    assert rule_is_better(ade3).tolist() == [False, True, True, False]


def test_accuracy_auroc_and_shares_by_hand():
    assert routing_accuracy(CHOICE, ADE) == pytest.approx(3 / 6)
    # positives {2.0, -0.5, -0.1} vs negatives {-1.0, -2.0, 0.3}: 7 of 9 pairs ordered.
    auc = rule_preference_auroc(SCORES, ADE)
    assert auc == pytest.approx(7 / 9)
    assert auc == pytest.approx(roc_auc_score(rule_is_better(ADE), PREF))
    assert routing_shares(CHOICE, ("mtr", "constvel")) == pytest.approx({"mtr": 4 / 6, "constvel": 2 / 6})


def test_auroc_is_none_with_one_class():
    ade = np.array([[1.0, 2.0], [0.5, 3.0]])
    assert rule_preference_auroc(np.zeros((2, 2)), ade) is None
    assert rule_preference_auroc(np.zeros((0, 2)), np.zeros((0, 2))) is None


def test_gap_closed():
    assert gap_closed(10.0, 7.0, 4.0) == pytest.approx(0.5)
    assert gap_closed(10.0, 4.0, 4.0) == pytest.approx(1.0)
    assert gap_closed(10.0, 12.0, 4.0) == pytest.approx(-1 / 3)
    assert gap_closed(3.0, 3.0, 3.0) is None
    assert gap_closed(2.5, 2.0, 2.5) is None


def test_full_report_overall_and_per_domain():
    rep = routing_diagnostics(ADE, CHOICE, SCORES, domains=DOMAINS, names=("mtr", "constvel"))
    o = rep.overall
    assert o.num_samples == 6
    assert o.accuracy == pytest.approx(0.5)
    assert o.auroc == pytest.approx(7 / 9)
    assert o.share_routed == pytest.approx({"mtr": 4 / 6, "constvel": 2 / 6})
    assert o.oracle_share == pytest.approx({"mtr": 0.5, "constvel": 0.5})
    assert o.mean_min_ade == pytest.approx({"mtr": 12.5 / 6, "constvel": 11.5 / 6})
    assert o.routed_min_ade == pytest.approx(11.0 / 6)
    assert o.oracle_min_ade == pytest.approx(6.5 / 6)
    # best single expert = constvel (11.5/6): (11.5 - 11) / (11.5 - 6.5) = 0.1 without noise ...
    assert gap_closed(11.5 / 6, 11.0 / 6, 6.5 / 6) == pytest.approx(0.1)
    # ... but on 6 samples the gap (5/6 m) is within two standard errors: n/a
    d = ADE[:, 1] - ADE[np.arange(6), oracle_labels(ADE)]
    assert 2 * d.std(ddof=1) / np.sqrt(6) > 5 / 6
    assert o.gap_closed is None

    assert list(rep.per_domain) == ["a", "b"]
    a, b = rep.per_domain["a"], rep.per_domain["b"]
    assert (a.num_samples, b.num_samples) == (3, 3)
    assert a.accuracy == pytest.approx(2 / 3) and b.accuracy == pytest.approx(1 / 3)
    assert a.auroc == pytest.approx(1.0) and b.auroc == pytest.approx(0.5)
    assert a.share_routed == pytest.approx({"mtr": 2 / 3, "constvel": 1 / 3})
    assert b.share_routed == pytest.approx({"mtr": 2 / 3, "constvel": 1 / 3})
    d = rep.as_dict()
    json.dumps(d)  # plain values only
    assert d["per_domain"]["a"]["accuracy"] == pytest.approx(2 / 3)
    assert d["overall"]["share_routed"]["constvel"] == pytest.approx(2 / 6)


def test_torch_inputs_and_default_names_and_no_domains():
    rep = routing_diagnostics(torch.from_numpy(ADE).float(), torch.from_numpy(CHOICE),
                              torch.from_numpy(SCORES).float())
    assert rep.per_domain == {}
    assert set(rep.overall.share_routed) == {"expert0", "expert1"}
    assert rep.overall.auroc == pytest.approx(7 / 9)


def test_one_class_domain_and_empty_input():
    rep = routing_diagnostics(ADE, CHOICE, SCORES, domains=["x", "y", "x", "x", "y", "x"])
    assert rep.per_domain["y"].auroc is None  # both y samples: rule better
    empty = routing_diagnostics(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2)))
    assert empty.overall.num_samples == 0 and empty.overall.accuracy is None and empty.overall.gap_closed is None


def test_bad_inputs_raise_typed_errors():
    with pytest.raises(InvalidValueError, match="scores"):
        routing_diagnostics(ADE, CHOICE, SCORES[:, :1])
    with pytest.raises(InvalidValueError, match="choice"):
        routing_diagnostics(ADE, CHOICE + 1, SCORES)
    bad = ADE.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InvalidValueError, match="non-finite"):
        routing_diagnostics(bad, CHOICE, SCORES)
    with pytest.raises(InvalidValueError, match="domain"):
        routing_diagnostics(ADE, CHOICE, SCORES, domains=["a"])
    with pytest.raises(InvalidValueError, match="names"):
        routing_diagnostics(ADE, CHOICE, SCORES, names=("only-one",))
