"""Waymo AP / mAP / Soft mAP: the two test vectors from Waymo's tests and hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest

from apekit.errors import InvalidValueError
from apekit.metrics import average_precision, mean_average_precision
from apekit.metrics.bucket_ap import sorted_average_precision


def _waymo_style_ap(conf, tp, n_gt):
    """Independent reference: Waymo's reverse sweep over the PR curve (ties: FP first)."""
    samples = sorted(zip(conf, tp), key=lambda s: (-s[0], s[1]))
    prec, rec, ctp = [], [], 0
    for i, (_, t) in enumerate(samples):
        ctp += bool(t)
        prec.append(ctp / (i + 1))
        rec.append(ctp / n_gt)
    if not samples:
        return 0.0
    hp, hr, area = prec[-1], rec[-1], 0.0
    for i in range(len(samples) - 1, -1, -1):
        if prec[i] > hp:
            area += hp * (hr - rec[i])
            hp, hr = prec[i], rec[i]
    return area + hr * hp


@pytest.mark.parametrize(
    "samples, n_gt, expected",
    [
        # Waymo motion_metrics_test.cc vectors (motion-metrics.md §3).
        ([(.3, True), (.7, True), (.4, False), (.8, True), (.5, False), (.2, False)], 4, 0.65),
        ([(.8, True), (.5, False), (.5, True), (.5, True), (.5, False), (.5, False)], 6, 1 / 3),
        # Ties rank false positives first: (0.5, F) then (0.5, T) -> precision 0.5 at recall 1.
        ([(.5, True), (.5, False)], 1, 0.5),
        ([(.9, True), (.5, False)], 1, 1.0),
        # Unmatched ground truths keep recall below 1.
        ([(.9, True)], 2, 0.5),
        ([(.9, False), (.8, False)], 3, 0.0),
        ([], 0, 0.0),
        ([], 5, 0.0),
    ],
)
def test_average_precision_vectors(samples, n_gt, expected):
    conf = [c for c, _ in samples]
    tp = [t for _, t in samples]
    assert average_precision(conf, tp, n_gt) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    "conf, tp, n_gt",
    [
        ([.5, .4], [True, True], 1),  # more TPs than ground truths
        ([.5], [True, False], 2),  # lengths differ
        ([np.nan], [True], 1),
        ([np.inf], [False], 1),
    ],
)
def test_average_precision_rejects(conf, tp, n_gt):
    with pytest.raises(InvalidValueError):
        average_precision(conf, tp, n_gt)


def test_grouped_ap_matches_reference_per_group():
    rng = np.random.default_rng(3)
    M, G = 400, 7
    group = rng.integers(0, G, M)
    conf = np.round(rng.random(M), 1)  # many ties
    tp = rng.random(M) < 0.4
    n_gt = np.bincount(group[tp], minlength=G) + rng.integers(0, 3, G)
    n_gt[n_gt == 0] = 1
    order = np.lexsort((-conf, group))
    g, c, t = group[order], conf[order], tp[order]
    run = np.cumsum(np.r_[True, (g[1:] != g[:-1]) | (c[1:] != c[:-1])]) - 1
    # Labels inside a tie run in arbitrary order: the result must not depend on it.
    shuffle = np.lexsort((rng.random(M), run))
    ap, n_samples = sorted_average_precision(g, run, t[shuffle], n_gt.astype(float))
    for j in range(G):
        sel = group == j
        assert n_samples[j] == sel.sum()
        assert ap[j] == pytest.approx(_waymo_style_ap(conf[sel], tp[sel], n_gt[j]), abs=1e-9)


# ---- end-to-end mAP on hand-built scenes --------------------------------------------------
F30 = 30  # a 3 s future: only the 3 s measurement fits


def _scene(offsets_per_object, confs):
    """Objects moving along +x at 20 m/s (scale 1.0: box 1.0 m lat x 2.0 m lon at 3 s).

    offsets_per_object[n][m] = (dx, dy) error of mode m at every step (metres).
    """
    n = len(offsets_per_object)
    k = max(len(o) for o in offsets_per_object)
    t = np.arange(1, F30 + 1) * 0.1
    gt = np.zeros((n, F30, 2))
    gt[:, :, 0] = 20.0 * t
    pred = np.repeat(gt[:, None], k, axis=1).copy()
    for i, offs in enumerate(offsets_per_object):
        for m, (dx, dy) in enumerate(offs):
            pred[i, m, :, 0] += dx
            pred[i, m, :, 1] += dy
    heading = np.zeros((n, F30))
    vel = np.tile([20.0, 0.0], (n, 1))
    return pred, np.asarray(confs, float), gt, heading, vel


HIT, MISS = (0.5, 0.0), (5.0, 0.0)


def test_map_and_soft_map_differ_on_later_hits():
    # A: modes (.9 hit), (.8 hit); B: (.85 miss), (.7 hit); same bucket and type.
    # mAP samples .9T .85F .8F .7T, n_gt 2 -> 0.75; Soft drops (.8): .9T .85F .7T -> 5/6.
    pred, conf, gt, h, v = _scene([[HIT, HIT], [MISS, HIT]], [[.9, .8], [.85, .7]])
    m, soft = mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=[1, 1])
    assert m.value == pytest.approx(0.75)
    assert soft.value == pytest.approx(5 / 6)
    assert m.convention == "waymo" and m.measurement_times_s == (3.0,)
    assert m.breakdown == {"VEHICLE@3s": pytest.approx(0.75)}


def test_map_uses_confidence_order_not_submission_order():
    # The hit is submitted second but is the most confident: it is the first (TP) sample.
    pred, conf, gt, h, v = _scene([[MISS, HIT]], [[.2, .8]])
    m, _ = mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=[1])
    assert m.value == pytest.approx(1.0)
    pred, conf, gt, h, v = _scene([[MISS, HIT]], [[.8, .2]])
    m, _ = mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=[1])
    assert m.value == pytest.approx(0.5)


@pytest.mark.parametrize(
    "types, expected",
    [
        # separate buckets: (.9T .1F) -> 1.0 and (.8F .2T) -> 0.5; mean over buckets
        ([1, 7], 0.75),
        # one bucket: .9T .8F .2T .1F, n_gt 2 -> 0.5 * 1 + 0.5 * 2/3
        ([5, 5], 5 / 6),
        ([4, 5], 5 / 6),  # right U-turn (4) is binned with right turn (5)
        ([4, 7], 0.75),
        ([1, -1], 1.0),  # the unclassifiable object is left out
    ],
)
def test_map_buckets(types, expected):
    # Object 0: its most confident mode hits. Object 1: only its less confident mode hits.
    pred, conf, gt, h, v = _scene([[HIT, MISS], [MISS, HIT]], [[.9, .1], [.8, .2]])
    m, _ = mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=types)
    assert m.value == pytest.approx(expected)


def test_map_means_over_present_types_and_zero_without_samples():
    # Vehicle: AP 1. Pedestrian: its only step is invalid -> no samples -> mAP 0 for that type.
    pred, conf, gt, h, v = _scene([[HIT], [HIT]], [[.9], [.9]])
    valid = np.ones((2, F30), bool)
    valid[1, -1] = False
    m, soft = mean_average_precision(
        pred, conf, gt, valid, h, v, trajectory_type=[1, 1], object_type=[1, 2]
    )
    assert m.breakdown == {"VEHICLE@3s": 1.0, "PEDESTRIAN@3s": 0.0}
    assert m.value == pytest.approx(0.5)
    assert m.count == 1  # one measured (object, step)


def test_map_classifies_when_no_types_given():
    pred, conf, gt, h, v = _scene([[HIT, MISS], [MISS, HIT]], [[.9, .1], [.8, .2]])
    # Both go straight at 20 m/s: one STRAIGHT bucket, pooled as in test_map_buckets([5, 5]).
    m, _ = mean_average_precision(pred, conf, gt, None, h, v)
    assert m.value == pytest.approx(5 / 6)


def test_map_needs_heading_and_velocity():
    pred, conf, gt, h, v = _scene([[HIT]], [[1.0]])
    with pytest.raises(InvalidValueError, match="heading"):
        mean_average_precision(pred, conf, gt, None, None, v)
    with pytest.raises(InvalidValueError, match="velocity"):
        mean_average_precision(pred, conf, gt, None, h, None)


def test_map_rejects_bad_trajectory_type():
    pred, conf, gt, h, v = _scene([[HIT]], [[1.0]])
    with pytest.raises(InvalidValueError, match="trajectory_type"):
        mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=[9])
    with pytest.raises(InvalidValueError, match=r"\[1\]"):
        mean_average_precision(pred, conf, gt, None, h, v, trajectory_type=[1, 1])
