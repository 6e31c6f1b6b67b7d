"""Ranking candidates: minADE_K / minFDE_K per candidate, the oracle and the preference pairs."""

from __future__ import annotations

import numpy as np
import torch

from apekit.metrics import best_index
from apekit.metrics import displacement as npd
from apekit.routing.base import Candidates
from apekit.routing.ranking import candidate_min_ade, candidate_min_fde, oracle_choice, preference_pairs

torch.set_num_threads(1)


def _candidates(B=12, E=3, K=2, F=15, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.cumsum(torch.randn(B, F, 2, generator=g), dim=1)
    traj = gt[:, None, None] + torch.randn(B, E, K, F, 2, generator=g)
    traj[1, 2] = traj[1, 0]  # candidates 0 and 2 tie exactly on sample 1, 1 is worse
    traj[1, 1] = traj[1, 0] + 5.0
    valid = torch.rand(B, F, generator=g) > 0.3
    valid[0] = False  # no valid step
    valid[2] = False
    valid[2, -1] = True  # only the final step
    gt = torch.where(valid[..., None], gt, torch.full_like(gt, float("nan")))
    return Candidates(traj, torch.full((B, E, K), 1.0 / K), ("deep", "rule_a", "rule_b")[:E]), gt, valid


def test_candidate_minima_match_the_numpy_metrics():
    """Per candidate, the numpy metric functions (tested against plain loops in
    ``tests/metrics/test_per_mode_backends.py``) on that candidate's modes."""
    cands, gt, valid = _candidates()
    ade, fde = candidate_min_ade(cands, gt, valid), candidate_min_fde(cands, gt, valid)
    assert ade.shape == fde.shape == (12, 3)
    t, g, v = (x.double().numpy() if x.is_floating_point() else x.numpy() for x in (cands.trajectories, gt, valid))
    for e in range(3):
        np.testing.assert_allclose(ade[:, e].numpy(), npd.min_ade(t[:, e], g, v), rtol=1e-5, equal_nan=True)
        np.testing.assert_allclose(fde[:, e].numpy(), npd.min_fde(t[:, e], g, v), rtol=1e-5, equal_nan=True)
    assert torch.isnan(ade[0]).all() and torch.isnan(fde[0]).all()  # no valid step: NaN
    assert torch.isfinite(ade[1:]).all() and torch.isfinite(fde[1:]).all()


def test_oracle_choice_is_the_tie_rule():
    cands, gt, valid = _candidates(seed=1)
    ade = candidate_min_ade(cands, gt, valid)
    best = oracle_choice(ade)
    assert torch.equal(best, best_index(ade))
    assert best[0] == 2  # no valid step: all NaN -> the last candidate
    assert ade[1, 0] == ade[1, 2] < ade[1, 1] and best[1] == 2  # exact tie -> the later one
    assert oracle_choice(torch.tensor([[1.0, 1.0], [0.5, 1.0], [2.0, 1.0]])).tolist() == [1, 0, 1]


def test_preference_pairs_use_the_oracle_comparison():
    ade = torch.tensor([[1.0, 2.0, 3.0], [2.0, 1.0, 1.0], [1.0, 1.0, 1.0], [float("nan")] * 3,
                        [3.0, float("nan"), 1.0]])
    s, c, r = preference_pairs(ade)
    got = sorted(zip(s.tolist(), c.tolist(), r.tolist()))
    assert got == [(0, 0, 1), (0, 0, 2), (0, 1, 2),
                   (1, 1, 0), (1, 2, 0), (1, 2, 1),  # tie 1 vs 2 -> the later (2)
                   (2, 1, 0), (2, 2, 0), (2, 2, 1),  # all tie -> always the later
                   (4, 2, 0)]  # NaN rows and pairs carry no preference
    # the oracle's candidate is chosen in every pair it is part of
    best = oracle_choice(ade)
    for b in (0, 1, 2, 4):
        mine = (s == b) & ((c == best[b]) | (r == best[b]))
        assert (c[mine] == best[b]).all()
    s2, _, _ = preference_pairs(ade, valid_sample=torch.tensor([True, False, True, True, False]))
    assert sorted(set(s2.tolist())) == [0, 2]


def test_ranking_random_pairs_agree_with_oracle():
    g = torch.Generator().manual_seed(3)
    ade = torch.randint(0, 3, (100, 4), generator=g).double()  # many ties
    s, c, r = preference_pairs(ade)
    wins = torch.zeros(100, 4)
    wins.index_put_((s, c), torch.ones_like(s, dtype=torch.float), accumulate=True)
    # the oracle wins all of its E - 1 pairs
    assert (wins[torch.arange(100), oracle_choice(ade)] == 3).all()
