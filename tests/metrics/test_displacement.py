"""minADE / minFDE / brier-minFDE under both conventions; AV2 per-mode values against ``av2``."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from apekit.errors import InvalidValueError
from apekit.metrics import (
    ade_per_mode,
    brier_minfde,
    fde_per_mode,
    min_ade,
    min_fde,
    official_min_ade,
    official_min_fde,
    waymo_steps,
)

torch.set_num_threads(1)


def _import_av2_metrics():
    """``av2.datasets.motion_forecasting.eval.metrics`` (numpy only), installed by
    ``scripts/install.sh`` with ``--no-deps``; its absence is an error, not a skip."""
    try:
        return importlib.import_module("av2.datasets.motion_forecasting.eval.metrics")
    except ImportError as err:
        pytest.fail(f"the AV2 cross-checks need the av2 package ({err}); install it with "
                    "`bash scripts/install.sh` (av2==0.3.6 with --no-deps, as the script does)")


@pytest.fixture(scope="module")
def av2m():
    return _import_av2_metrics()


def _random(n=40, k=6, f=60, seed=0):
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(size=(n, f, 2)), axis=1)
    pred = gt[:, None] + np.cumsum(rng.normal(scale=0.5, size=(n, k, f, 2)), axis=2)
    probs = rng.random((n, k))
    probs /= probs.sum(1, keepdims=True)
    return pred, probs, gt


# ---- AV2 against the av2 package ----------------------------------------------------------
@pytest.mark.parametrize("K, k", [(6, 6), (6, 1), (3, 6), (8, 6), (6, 3)])
def test_av2_matches_av2_package(av2m, K, k):
    pred, probs, gt = _random(k=K, seed=K * 10 + k)
    probs[0, :2] = probs[0, 0]  # a tie: the stable sort keeps submission order
    ade = official_min_ade(pred, probs, gt, convention="av2", k=k)
    fde = official_min_fde(pred, probs, gt, convention="av2", k=k)
    brier = brier_minfde(pred, probs, gt, k=k)
    from apekit.metrics import av2_miss_rate

    miss = av2_miss_rate(pred, probs, gt, k=k)
    exp_ade, exp_fde, exp_brier, exp_miss = [], [], [], []
    for i in range(len(gt)):  # reference: per sample, with av2's per-mode functions
        order = np.argsort(-probs[i], kind="stable")[:k]
        p = probs[i, order] / probs[i, order].sum()
        modes = pred[i, order]
        fdes = av2m.compute_fde(modes, gt[i])
        best = int(np.argmin(fdes))
        exp_fde.append(fdes[best])
        exp_ade.append(av2m.compute_ade(modes, gt[i])[best])
        exp_brier.append(av2m.compute_brier_fde(modes, gt[i], p)[best])
        exp_miss.append(float(av2m.compute_is_missed_prediction(modes, gt[i])[best]))
    np.testing.assert_allclose(ade.per_sample, exp_ade, rtol=1e-12)
    np.testing.assert_allclose(fde.per_sample, exp_fde, rtol=1e-12)
    np.testing.assert_allclose(brier.per_sample, exp_brier, rtol=1e-12)
    assert miss.per_sample.tolist() == exp_miss
    assert ade.value == pytest.approx(np.mean(exp_ade))
    assert fde.value == pytest.approx(np.mean(exp_fde))
    assert brier.value == pytest.approx(np.mean(exp_brier))
    assert ade.convention == fde.convention == brier.convention == "av2"
    assert ade.measurement_times_s == (6.0,)


def test_per_mode_values_match_av2_package(av2m):
    pred, probs, gt = _random(n=10, k=5, f=60, seed=7)
    ade = ade_per_mode(pred, gt)
    fde = fde_per_mode(pred, gt)
    for i in range(len(gt)):
        np.testing.assert_allclose(ade[i], av2m.compute_ade(pred[i], gt[i]), rtol=1e-12)
        np.testing.assert_allclose(fde[i], av2m.compute_fde(pred[i], gt[i]), rtol=1e-12)


def test_av2_minade_is_ade_of_min_fde_mode_not_smallest_ade():
    gt = np.zeros((1, 60, 2))
    pred = np.zeros((1, 2, 60, 2))
    pred[0, 0, :, 1] = 1.0  # ADE 1, FDE 1
    pred[0, 1, :59, 1] = 3.0  # ADE ~2.95, FDE 0.5
    pred[0, 1, 59, 1] = 0.5
    probs = np.array([[0.5, 0.5]])
    assert official_min_fde(pred, probs, gt, convention="av2").value == pytest.approx(0.5)
    assert official_min_ade(pred, probs, gt, convention="av2").value == pytest.approx((59 * 3 + 0.5) / 60)
    assert min_ade(pred, gt)[0] == pytest.approx(1.0)  # UniTraj: chosen on its own
    # k = 1: the single most probable mode
    probs = np.array([[0.6, 0.4]])
    assert official_min_fde(pred, probs, gt, convention="av2", k=1).value == pytest.approx(1.0)


def test_brier_uses_renormalised_top_k_probability():
    gt = np.zeros((1, 10, 2))
    pred = np.zeros((1, 3, 10, 2))
    pred[0, 0, -1] = [1.0, 0.0]
    pred[0, 1, -1] = [2.0, 0.0]
    pred[0, 2, -1] = [3.0, 0.0]
    probs = np.array([[0.3, 0.2, 0.5]])
    # top-2: modes 2 (0.5) and 0 (0.3) -> renormalised 0.625 / 0.375; k* = mode 0, FDE 1
    r = brier_minfde(pred, probs, gt, k=2)
    assert r.value == pytest.approx(1.0 + (1 - 0.375) ** 2)


@pytest.mark.parametrize(
    "probs, match",
    [([[1.2, 0.1]], r"\[0, 1\]"), ([[-0.1, 0.5]], r"\[0, 1\]"), ([[0.0, 0.0]], "sum to 0")],
)
def test_av2_probability_checks(probs, match):
    gt = np.zeros((1, 10, 2))
    pred = np.zeros((1, 2, 10, 2))
    with pytest.raises(InvalidValueError, match=match):
        official_min_ade(pred, probs, gt, convention="av2")


def test_av2_invalid_final_step_skipped_and_partial_ade():
    gt = np.zeros((2, 10, 2))
    pred = np.zeros((2, 1, 10, 2))
    pred[:, 0, :5, 0] = 2.0  # error 2 m on steps 0-4, 0 on 5-9
    valid = np.ones((2, 10), bool)
    valid[0, -1] = False  # sample 0: no k*, skipped
    valid[1, 5:9] = False  # sample 1: ADE over steps 0-4 and 9 -> 10 / 6
    gt[1, 5:9] = np.nan  # invalid steps may hold anything
    r = official_min_ade(pred, np.ones((2, 1)), gt, valid, convention="av2")
    assert np.isnan(r.per_sample[0])
    assert r.per_sample[1] == pytest.approx(10 / 6)
    assert r.value == pytest.approx(10 / 6) and r.count == 1


# ---- Waymo --------------------------------------------------------------------------------
def test_waymo_steps():
    s = waymo_steps(80)
    assert s.point_index.tolist() == list(range(4, 80, 5))
    assert s.measurement_points.tolist() == [5, 9, 15]
    assert s.future_index.tolist() == [29, 49, 79]
    assert s.measurement_times_s == (3.0, 5.0, 8.0) and s.dropped_times_s == ()
    s = waymo_steps(60)
    assert s.measurement_times_s == (3.0, 5.0) and s.dropped_times_s == (8.0,)
    assert waymo_steps(16, dt_s=0.5).future_index.tolist() == [5, 9, 15]  # 2 Hz input
    with pytest.raises(InvalidValueError, match="dt_s"):
        waymo_steps(80, dt_s=0.3)


def _two_mode_case(F=80):
    """Mode A: exact until index 39 then 10 m off; mode B: 2 m off everywhere."""
    gt = np.zeros((1, F, 2))
    pred = np.zeros((1, 2, F, 2))
    pred[0, 0, 40:, 0] = 10.0
    pred[0, 1, :, 1] = 2.0
    return pred, np.array([[0.5, 0.5]]), gt


def test_waymo_independent_minima_and_subsampling():
    pred, probs, gt = _two_mode_case()
    ade = official_min_ade(pred, probs, gt, convention="waymo")
    fde = official_min_fde(pred, probs, gt, convention="waymo")
    # 2 Hz points j at indices 4, 9, ...; A is 0 for j <= 7 (index 39), 10 after.
    # 3 s (j <= 5): A 0, B 2 -> 0.  5 s (j <= 9): A 20/10 = 2, B 2 -> 2.  8 s: A 5, B 2 -> 2.
    assert ade.per_sample[0].tolist() == pytest.approx([0.0, 2.0, 2.0])
    # FDE at 3 s: A 0; 5 s and 8 s: A 10, B 2 -> 2.
    assert fde.per_sample[0].tolist() == pytest.approx([0.0, 2.0, 2.0])
    assert ade.value == pytest.approx(4 / 3) and fde.value == pytest.approx(4 / 3)
    assert ade.breakdown == {"VEHICLE@3s": 0.0, "VEHICLE@5s": 2.0, "VEHICLE@8s": 2.0}
    # Errors at 10 Hz steps between the 2 Hz points do not count.
    pred[0, :, 0:4] += 100.0
    pred[0, :, 5:9] += 100.0
    assert official_min_ade(pred, probs, gt).per_sample[0].tolist() == pytest.approx([0.0, 2.0, 2.0])


def test_waymo_invalid_measurement_step():
    pred, probs, gt = _two_mode_case()
    valid = np.ones((1, 80), bool)
    valid[0, 79] = False  # τ(8 s): minFDE skipped there, minADE on the valid subset
    valid[0, 4] = False
    ade = official_min_ade(pred, probs, gt, valid)
    fde = official_min_fde(pred, probs, gt, valid)
    assert np.isnan(fde.per_sample[0, 2]) and fde.count == 2
    # 3 s: j = 1..5 valid, A 0.  8 s: j = 1..14 valid: A = 10 * 7 / 14 = 5, B 2 -> 2.
    assert ade.per_sample[0].tolist() == pytest.approx([0.0, 2.0, 2.0])
    valid[0, 4::5] = False  # nothing valid at 2 Hz: skipped everywhere
    assert official_min_ade(pred, probs, gt, valid).value is None


def test_waymo_short_future_and_none_fitting():
    pred, probs, gt = _two_mode_case(F=60)
    r = official_min_ade(pred, probs, gt)
    assert r.measurement_times_s == (3.0, 5.0)
    assert any("8 s" in n and "3, 5 s only" in n for n in r.notes)
    pred, probs, gt = _two_mode_case(F=20)
    r = official_min_fde(pred, probs, gt)
    assert r.value is None and r.measurement_times_s == () and r.per_sample.shape == (1, 0)


def test_waymo_type_aggregation_is_mean_of_pooled_means():
    n = 5
    gt = np.zeros((n, 30, 2))
    pred = np.zeros((n, 1, 30, 2))
    pred[:3, 0, :, 0] = 1.0  # three vehicles at 1 m
    pred[3, 0, :, 0] = 5.0  # one pedestrian at 5 m
    pred[4, 0, :, 0] = 100.0  # an OTHER object: not scored by Waymo
    r = official_min_fde(pred, np.ones((n, 1)), gt, object_type=[1, 1, 1, 2, 4])
    assert r.value == pytest.approx(3.0)  # (1 + 5) / 2, not the pooled 2.0
    assert r.breakdown == {"VEHICLE@3s": 1.0, "PEDESTRIAN@3s": 5.0}
    assert r.per_sample[4, 0] == pytest.approx(100.0)
    assert any("left out" in note for note in r.notes)


def test_waymo_keeps_top_k_by_confidence():
    gt = np.zeros((1, 30, 2))
    pred = np.zeros((1, 8, 30, 2))
    pred[0, :7, :, 0] = 10.0
    probs = np.full((1, 8), 0.1)
    probs[0, 7] = 0.05  # the exact mode is the least confident: dropped at k = 6
    assert official_min_fde(pred, probs, gt).value == pytest.approx(10.0)
    assert official_min_fde(pred, probs, gt, k=8).value == pytest.approx(0.0)
    probs[0, 7] = 0.3
    assert official_min_fde(pred, probs, gt).value == pytest.approx(0.0)


# ---- UniTraj per-sample minima ------------------------------------------------------------
def test_unitraj_min_ade_and_min_fde_at_last_valid_step():
    gt = np.zeros((2, 10, 2))
    pred = np.zeros((2, 2, 10, 2))
    pred[:, 0, :, 0] = np.arange(10)  # error grows: ADE 4.5
    pred[:, 1, :, 0] = 3.0  # ADE 3, FDE 3
    valid = np.ones((2, 10), bool)
    valid[1, 3:] = False  # sample 1: last valid step 2 -> mode 0 error 2
    assert min_ade(pred, gt, valid).tolist() == pytest.approx([3.0, 1.0])
    assert min_fde(pred, gt, valid).tolist() == pytest.approx([3.0, 2.0])
    valid[1] = False
    assert np.isnan(min_ade(pred, gt, valid)[1]) and np.isnan(min_fde(pred, gt, valid)[1])


def test_torch_inputs_match_numpy():
    pred, probs, gt = _random(n=6, f=80, seed=3)
    valid = np.ones((6, 80), bool)
    valid[2, 50:] = False
    tp, tpr, tg = (torch.tensor(a, dtype=torch.float32, requires_grad=True) for a in (pred, probs, gt))
    tv = torch.tensor(valid.astype(np.float32))  # UniTraj's float mask
    for conv in ("waymo", "av2"):
        a = official_min_ade(tp, tpr, tg, tv, convention=conv)
        f32 = [a.astype(np.float32) for a in (pred, probs, gt)]
        b = official_min_ade(*f32, valid, convention=conv)
        np.testing.assert_allclose(a.per_sample, b.per_sample, rtol=1e-6)
    np.testing.assert_allclose(min_ade(tp, tg, tv), min_ade(pred, gt, valid), rtol=1e-5)


# ---- input checks -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "where, field",
    [("pred", "predictions"), ("probs", "probabilities"), ("gt", "ground_truth")],
)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("convention", ["waymo", "av2"])
def test_non_finite_rejected(where, field, bad, convention):
    pred, probs, gt = _random(n=4, f=30, seed=1)
    arrays = {"pred": pred, "probs": probs, "gt": gt}
    arrays[where].reshape(-1)[5] = bad
    with pytest.raises(InvalidValueError) as e:
        official_min_ade(arrays["pred"], arrays["probs"], arrays["gt"], convention=convention)
    assert e.value.field == field and "non-finite" in str(e.value)


def test_non_finite_ground_truth_at_invalid_step_is_fine():
    pred, probs, gt = _random(n=4, f=30, seed=1)
    valid = np.ones((4, 30), bool)
    valid[1, 7] = False
    gt[1, 7] = np.nan
    assert np.isfinite(official_min_ade(pred, probs, gt, valid).value)


@pytest.mark.parametrize(
    "shapes, field, shown",
    [
        ({"pred": (4, 6, 30)}, "predictions", "[4, 6, 30]"),
        ({"pred": (4, 6, 30, 1)}, "predictions", "[4, 6, 30, 1]"),
        ({"probs": (4, 5)}, "probabilities", "[4, 5]"),
        ({"probs": (4,)}, "probabilities", "[4]"),
        ({"gt": (4, 29, 2)}, "ground_truth", "[4, 29, 2]"),
        ({"gt": (3, 30, 2)}, "ground_truth", "[3, 30, 2]"),
        ({"valid": (4, 29)}, "gt_valid", "[4, 29]"),
        ({"types": (3,)}, "object_type", "[3]"),
    ],
)
def test_shape_errors_name_field_and_shapes(shapes, field, shown):
    dims = {"pred": (4, 6, 30, 2), "probs": (4, 6), "gt": (4, 30, 2), "valid": (4, 30), "types": (4,)}
    dims.update(shapes)
    with pytest.raises(InvalidValueError) as e:
        official_min_ade(np.zeros(dims["pred"]), np.ones(dims["probs"]), np.zeros(dims["gt"]),
               np.ones(dims["valid"], bool), object_type=np.ones(dims["types"], int))
    assert e.value.field == field and shown in str(e.value)


@pytest.mark.parametrize(
    "kwargs, field", [({"k": 0}, "k"), ({"k": 2.5}, "k"), ({"convention": "nuscenes"}, "convention")]
)
def test_bad_options(kwargs, field):
    pred, probs, gt = _random(n=2, f=30)
    with pytest.raises(InvalidValueError) as e:
        official_min_fde(pred, probs, gt, **kwargs)
    assert e.value.field == field


def test_extra_columns_are_ignored():
    pred, probs, gt = _random(n=3, f=30, seed=5)
    gmm = np.concatenate([pred, np.zeros(pred.shape[:3] + (3,))], -1)  # μx, μy, log σ, ρ
    gt4 = np.concatenate([gt, np.ones(gt.shape[:2] + (2,))], -1)  # x, y, vx, vy
    assert official_min_ade(gmm, probs, gt4).value == pytest.approx(official_min_ade(pred, probs, gt).value)
    assert min_ade(gmm, gt4).tolist() == pytest.approx(min_ade(pred, gt).tolist())


def test_horizons_inside_the_future_are_accepted_and_beyond_it_refused():
    from apekit.metrics.displacement import check_horizons

    assert check_horizons([1, 5], 10).tolist() == [1, 5]  # a maximum below the future length
    assert check_horizons(None, 10).tolist() == [10]
    for bad in ([11], [0, 3], [2, 10, 12]):
        with pytest.raises(InvalidValueError, match=r"1\.\.10"):
            check_horizons(bad, 10)


def test_last_valid_index_is_minus_one_before_any_valid_step():
    from apekit.metrics.displacement import last_valid_index

    valid = np.array([[False, False, True, False, True], [False] * 5])
    assert last_valid_index(valid).tolist() == [[-1, -1, 2, 2, 4], [-1] * 5]
