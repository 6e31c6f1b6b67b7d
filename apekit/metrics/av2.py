"""Argoverse 2's view of the inputs: top-K by probability, renormalised, k* by final FDE.

Stable sort by probability, keep the top ``min(K, k)``, renormalise; ``k*`` is the kept mode of
smallest FDE at the final step (the more probable mode wins exact ties); minADE = ADE(k*) over the
valid steps (not the smallest ADE), minFDE = FDE(k*), brier-minFDE = FDE(k*) + (1 − p_k*)².
Samples whose final ground-truth step is invalid are skipped (NaN): k* is not defined there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.displacement import ade_at_horizons
from apekit.metrics.inputs import TrajectoryInputs, sort_modes
from apekit.metrics.result import MetricValue, mean_defined, skip_note
from apekit.metrics.waymo import as_complex
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclass(frozen=True)
class Av2Selection:
    """The AV2 view of the inputs (top-K by probability, renormalised, k* by final FDE).

    Attributes:
        order: ``[N, K']`` kept mode indices by descending probability.
        probs: ``[N, K']`` renormalised probabilities in that order.
        fde: ``[N, K']`` final-step errors of the kept modes (metres).
        best: ``[N]`` position of k* within ``order``.
        best_mode: ``[N]`` k* as an index into the input modes.
        final_valid: ``[N]`` True where the final ground-truth step is valid (else skipped).
        min_fde: ``[N]`` FDE(k*), NaN where skipped; ``min_ade``: ``[N]`` ADE(k*) over the valid
            steps, NaN where skipped; ``p_best``: ``[N]`` renormalised probability of k*.
    """

    order: NDArrayInt
    probs: NDArrayFloat
    fde: NDArrayFloat
    best: NDArrayInt
    best_mode: NDArrayInt
    final_valid: NDArrayBool
    min_fde: NDArrayFloat
    min_ade: NDArrayFloat
    p_best: NDArrayFloat

    @property
    def brier_min_fde(self) -> NDArrayFloat:
        """``[N]`` FDE(k*) + (1 − p_k*)², NaN where skipped."""
        return self.min_fde + (1.0 - self.p_best) ** 2


def check_av2_probabilities(probs: NDArrayFloat) -> None:
    """AV2's probability checks (before renormalisation): every p in [0, 1]."""
    bad = (probs < 0.0) | (probs > 1.0)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidValueError(
            f"av2 convention needs probabilities in [0, 1]; {int(bad.sum())} outside, first at "
            f"{first} = {float(probs[first])}",
            field="probabilities",
        )


def renormalised_top_k(probs: NDArrayFloat, k: int) -> Tuple[NDArrayInt, NDArrayFloat]:
    """``(order [N, K'], p [N, K'])``: top-``k`` modes by probability (stable) and their
    probabilities renormalised to sum to 1 (float64)."""
    check_av2_probabilities(probs)
    order = sort_modes(probs, k)
    p = np.take_along_axis(probs, order, axis=1).astype(np.float64)
    total = p.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        first = int(np.flatnonzero(total[:, 0] <= 0)[0])
        raise InvalidValueError(
            f"the kept probabilities of sample {first} sum to 0; cannot renormalise",
            field="probabilities",
        )
    return order, p / total


def select_av2(inputs: TrajectoryInputs, k: int = 6) -> Av2Selection:
    """AV2 mode selection: top-K by probability (stable), renormalise, k* = argmin final FDE."""
    order, p = renormalised_top_k(inputs.probs, k)
    N, K, F = inputs.pred.shape[:3]
    n_idx = np.arange(N)
    pc = as_complex(inputs.pred)  # [N, K, F]
    gc = as_complex(inputs.gt)  # [N, F]
    last = np.take_along_axis(pc[:, :, -1], order, axis=1)  # [N, K']
    fde = np.abs(last.astype(np.complex128) - gc[:, -1:].astype(np.complex128))
    best = np.argmin(fde, axis=1)  # first minimum: the more probable mode wins ties
    best_mode = order[n_idx, best]
    final_valid = inputs.valid[:, -1].copy()
    min_fde = np.where(final_valid, fde[n_idx, best], np.nan)
    traj = np.take(pc.reshape(N * K, F), n_idx * K + best_mode, axis=0)  # [N, F], k* only
    ade = ade_at_horizons(np.abs(traj - gc)[:, None, :], inputs.valid)[:, 0, 0]
    min_ade = np.where(final_valid, ade, np.nan)
    p_best = p[n_idx, best]
    return Av2Selection(order, p, fde, best, best_mode, final_valid, min_fde, min_ade, p_best)


def av2_metric(name: str, values: NDArrayFloat, selection: Av2Selection, dt_s: float, F: int) -> MetricValue:
    """Wrap an AV2 per-sample array (mean over samples with a valid final step)."""
    value, n = mean_defined(values)
    return MetricValue(
        name=name,
        convention="av2",
        value=value,
        per_sample=values,
        count=n,
        measurement_times_s=(round(F * dt_s, 6),),
        notes=skip_note(int((~selection.final_valid).sum()), "ground truth invalid at the final step"),
    )
