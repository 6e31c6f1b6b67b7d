"""Per-mode ADE / FDE: numpy and torch twins against each other and a plain-loop reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from apekit.errors import InvalidValueError
from apekit.metrics import MAX_ABS_COORDINATE_M, beats, best_index, evaluate
from apekit.metrics import displacement as npd
from apekit.metrics import torch_displacement as thd

torch.set_num_threads(1)


def _reference(pred, gt, valid):
    """Plain loops: ``(ade [N, K], fde [N, K])``, NaN for a sample without a valid step."""
    N, K, F = pred.shape[:3]
    ade = np.full((N, K), np.nan)
    fde = np.full((N, K), np.nan)
    for n in range(N):
        steps = [t for t in range(F) if valid[n, t]]
        if not steps:
            continue
        for k in range(K):
            errs = [math.dist(pred[n, k, t, :2], gt[n, t, :2]) for t in steps]
            ade[n, k] = sum(errs) / len(errs)
            fde[n, k] = errs[-1]
    return ade, fde


def _case(n=30, k=4, f=25, seed=0):
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(size=(n, f, 2)), axis=1)
    pred = gt[:, None] + rng.normal(scale=2.0, size=(n, k, f, 2))
    valid = rng.random((n, f)) > 0.3
    valid[0] = False  # no valid step at all
    valid[1] = False
    valid[1, 0] = True  # only the first step
    valid[2, :] = True
    valid[3, :-1] = False  # only the last step
    gt[~valid] = np.nan  # invalid steps may hold anything
    pred[4, 1] = pred[4, 0]  # two modes tie exactly
    return pred, gt, valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numpy_torch_and_reference_agree(seed):
    pred, gt, valid = _case(seed=seed)
    ref_ade, ref_fde = _reference(pred, gt, valid)
    tp, tg, tv = torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid)
    pairs = [("ade_per_mode", ref_ade), ("fde_per_mode", ref_fde),
             ("min_ade", np.min(ref_ade, axis=1)), ("min_fde", np.min(ref_fde, axis=1))]
    for name, ref in pairs:
        got_np = getattr(npd, name)(pred, gt, valid)
        got_t = getattr(thd, name)(tp, tg, tv).numpy()
        np.testing.assert_allclose(got_np, ref, rtol=1e-12, atol=0, equal_nan=True, err_msg=name)
        np.testing.assert_allclose(got_t, ref, rtol=1e-12, atol=0, equal_nan=True, err_msg=name)
        assert np.isnan(got_np[0]).all() and np.isnan(got_t[0]).all()  # the NaN rule, both backends


def test_float32_and_float_mask_and_extra_columns():
    pred, gt, valid = _case(seed=4)
    gt4 = np.concatenate([np.nan_to_num(gt), np.ones(gt.shape[:2] + (2,))], -1)  # x, y, vx, vy
    tp = torch.tensor(pred, dtype=torch.float32)
    tg = torch.tensor(gt4, dtype=torch.float32)
    tv = torch.tensor(valid.astype(np.float32))  # UniTraj's float mask
    got = thd.min_ade(tp, tg, tv)
    assert got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), npd.min_ade(pred, gt4, valid), rtol=1e-5, equal_nan=True)
    np.testing.assert_allclose(thd.fde_per_mode(tp, tg, tv).numpy(), npd.fde_per_mode(pred, gt4, valid),
                               rtol=1e-5, equal_nan=True)


def test_fde_without_mask_is_final_step():
    pred, gt, _ = _case(seed=5)
    gt = np.nan_to_num(gt)
    final = np.linalg.norm(pred[:, :, -1] - gt[:, None, -1], axis=-1)
    np.testing.assert_allclose(npd.fde_per_mode(pred, gt), final, rtol=1e-12)
    np.testing.assert_allclose(thd.fde_per_mode(torch.from_numpy(pred), torch.from_numpy(gt)).numpy(), final,
                               rtol=1e-12)


def test_torch_leading_dimensions_broadcast():
    pred, gt, valid = _case(n=6, k=3, seed=6)
    cand = np.stack([pred, pred[:, ::-1] + 1.0], axis=1)  # [B, E=2, K, F, 2]
    got = thd.min_ade(torch.from_numpy(cand), torch.from_numpy(gt)[:, None], torch.from_numpy(valid)[:, None])
    for e in range(2):
        np.testing.assert_allclose(got[:, e].numpy(), npd.min_ade(cand[:, e], gt, valid), rtol=1e-12,
                                   equal_nan=True)


def test_horizons_equal_the_functions_on_cut_inputs():
    pred, gt, valid = _case(seed=7)
    horizons = [1, 2, 5, 13, 25]
    ade, fde = npd.min_ade_fde_at_horizons(pred, gt, valid, horizons)
    assert ade.shape == fde.shape == (len(pred), len(horizons))
    for j, h in enumerate(horizons):
        cut = (pred[:, :, :h], gt[:, :h], valid[:, :h])
        np.testing.assert_allclose(ade[:, j], npd.min_ade(*cut), rtol=1e-12, equal_nan=True)
        np.testing.assert_allclose(fde[:, j], npd.min_fde(*cut), rtol=1e-12, equal_nan=True)
    with pytest.raises(InvalidValueError) as e:
        npd.min_ade_fde_at_horizons(pred, gt, valid, [0, 3])
    assert e.value.field == "horizons"


def test_shape_errors_name_the_argument_in_both_backends():
    pred, gt, valid = _case(n=6, seed=8)
    with pytest.raises(InvalidValueError) as e:
        npd.min_ade(pred, gt[:, :-1], valid)
    assert e.value.field == "ground_truth"
    with pytest.raises(InvalidValueError) as e:
        thd.min_ade(torch.from_numpy(pred), torch.from_numpy(gt[:, :-1]), torch.from_numpy(valid))
    assert e.value.field == "ground_truth"
    with pytest.raises(InvalidValueError) as e:
        thd.min_fde(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid[:, :-1]))
    assert e.value.field == "gt_valid"


# ---- the tie rule -------------------------------------------------------------------------
def test_best_index_ties_to_the_later_candidate_and_nan_is_worst():
    errors = np.array([[1.0, 2.0, 3.0],
                       [2.0, 1.0, 1.0],  # tie between 1 and 2 -> 2
                       [1.0, 1.0, 1.0],  # all tie -> last
                       [np.nan, 5.0, np.nan],  # NaN is worse than any number
                       [np.nan, np.nan, np.nan]])  # all NaN -> last
    expected = [0, 2, 2, 1, 2]
    assert best_index(errors).tolist() == expected
    assert best_index(torch.from_numpy(errors)).tolist() == expected
    assert best_index(errors).dtype == np.int64


def test_best_index_is_the_candidate_nobody_beats_random():
    rng = np.random.default_rng(9)
    errors = rng.integers(0, 3, size=(200, 4)).astype(np.float64)  # many exact ties
    errors[rng.random(errors.shape) < 0.1] = np.nan
    best = best_index(errors)
    np.testing.assert_array_equal(best, best_index(torch.from_numpy(errors)).numpy())
    for n in range(len(errors)):  # reference: loop over candidates with `beats`
        winner = 0
        for e in range(1, errors.shape[1]):
            if not beats(errors[n, winner], errors[n, e]):
                winner = e
        assert best[n] == winner


# ---- hardening ------------------------------------------------------------------------------
@pytest.mark.parametrize("where, field", [("pred", "predictions"), ("gt", "ground_truth")])
def test_huge_coordinates_rejected_naming_the_argument(where, field):
    pred, gt, valid = _case(n=6, seed=10)
    gt = np.nan_to_num(gt)
    arrays = {"pred": pred, "gt": gt}
    arrays[where].reshape(-1)[3] = 1e308  # its square overflows to inf
    with pytest.raises(InvalidValueError) as e:
        npd.min_ade(arrays["pred"], arrays["gt"])
    assert e.value.field == field and f"{MAX_ABS_COORDINATE_M:g}" in str(e.value)
    arrays[where].reshape(-1)[3] = MAX_ABS_COORDINATE_M  # the bound itself is fine
    assert np.isfinite(npd.min_ade(arrays["pred"], arrays["gt"])).all()


def test_huge_ground_truth_at_an_invalid_step_is_ignored():
    pred, gt, valid = _case(n=6, seed=11)
    gt[2, 0] = 1e308
    valid[2, 0] = False
    assert np.isfinite(npd.min_ade(pred, gt, valid)[2])


def test_map_is_none_not_zero_when_every_step_is_invalid():
    pred, gt, valid = _case(n=5, k=2, f=30, seed=12)
    valid[:] = False
    r = evaluate(pred, np.ones((5, 2)), gt, valid, gt_heading=np.zeros((5, 30)),
                 current_velocity=np.ones((5, 2)), trajectory_type=np.ones(5, int))
    assert (r.minADE, r.minFDE, r.miss_rate, r.mAP, r.soft_mAP) == (None, None, None, None, None)
    assert any("no mAP" in n for n in r.notes)


def test_torch_mode_errors_take_one_mode_one_sample_or_no_batch_dimension():
    """The shape checks accept every legal shape: one mode ``[N, 1, F, 2]``, one sample
    ``[1, K, F, 2]``, no batch dimension ``[K, F, 2]`` with ``gt`` ``[F, 2]``."""
    g = torch.Generator().manual_seed(0)
    for pred_shape, gt_shape in (((3, 1, 4, 2), (3, 4, 2)), ((1, 2, 4, 2), (1, 4, 2)), ((2, 4, 2), (4, 2))):
        pred, gt = torch.randn(*pred_shape, generator=g), torch.randn(*gt_shape, generator=g)
        dist, valid = thd.mode_errors(pred, gt)
        assert dist.shape == pred_shape[:-1] and valid.shape == gt_shape[:-1] and valid.all()
        assert torch.allclose(dist, (pred - gt[..., None, :, :]).norm(dim=-1))


def test_torch_mode_errors_name_the_expected_shape_of_a_wrong_one():
    pred, gt = torch.zeros(3, 2, 4, 2), torch.zeros(3, 4, 2)
    with pytest.raises(InvalidValueError, match=r"gt_valid must have shape \[3, 4\], got \[3, 5\]"):
        thd.mode_errors(pred, gt, torch.ones(3, 5, dtype=torch.bool))
    with pytest.raises(InvalidValueError, match="predictions must have shape"):
        thd.mode_errors(torch.zeros(3, 2, 4, 1), gt)
    with pytest.raises(InvalidValueError, match="ground_truth must have shape"):
        thd.mode_errors(pred, torch.zeros(3, 4, 1))
