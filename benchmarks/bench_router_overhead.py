"""What the APE adds on top of its deep expert, on CPU: inference latency and training-step time.

Inference: the deep expert alone (``MTRExpert.predict``: encoder + decoder, eval mode, no grad)
against the APE (``APE.predict``: the same encoder run once and shared, decoder, constant
velocity, candidate stacking, the learned router's scores and the argmax), at batch 1 and 64.
Target: router overhead <= 5 %.

Training: a plain deep-expert step (forward + MTR loss + backward + AdamW, ``apekit.optim.adamw``
for every optimiser here, as ``fit_ape`` trains) against Algorithm 1's
full step (:meth:`apekit.routing.concurrent.ConcurrentTrainer.step`: the same deep update, constant
velocity, ranking by minADE_K, footprint-buffer push, and ``TrainingConfig``'s default
``router_updates_per_step`` (4) Bradley–Terry router updates, each on the fresh batch plus a
replayed minibatch, with the router's own AdamW; ``--router-updates`` to try another count).
Target: <= 15 %.

How: random UniTraj batches (:func:`apekit.testing.random_batch`) of the configuration's data
sizes; each (A, B) pair is timed back to back, alternating which goes first, after warm-up, and
the reported time is the median over repetitions (the ratio is the ratio of the medians; the
median of per-pair ratios is printed too). On a shared, loaded machine end-to-end ratios of two
nearly equal times are noisy, so the benchmark also times the APE's *extra work alone* many
times (inference: constant velocity + candidate stacking + router scoring/argmax on the
encoder's features, 5 timings inside every deep/APE repetition so that both are measured under
the same load; training: those plus ranking, buffer push and the router update) and reports
``extra / deep`` — the verdict against the target uses this component estimate.

Configurations (both past 11 / future 80 steps, the paper's 8 s horizon):

- ``small``: MTR small preset, 32 agents, 128 polylines x 20 points (``builder_config("small")``);
- ``paper``: MTR paper preset, 64 agents, 768 polylines x 20 points (``builder_config("paper")``).

Router: the learned router at its default width (``default_width``: 128 beside the small MTR,
the paper's 256 beside the paper MTR; ``--router-width`` to try another), on the encoder's
centre embedding.

    python benchmarks/bench_router_overhead.py                      # both configs
    python benchmarks/bench_router_overhead.py --configs small --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, Dict, List, Optional, Tuple

import torch

CONFIGS = {
    "small": dict(variant="small", agents=32, roads=128, points=20),
    "paper": dict(variant="paper", agents=64, roads=768, points=20),
}
PAST, FUTURE = 11, 80


#: Width of the learned router's dense layers (``--router-width``; None: the router's default).
ROUTER_WIDTH: Dict[str, Optional[int]] = {"width": None}
#: ``TrainingConfig`` override of the training benchmark (``--router-updates``; empty: the default).
ROUTER_UPDATES: Dict[str, int] = {}


def build(variant: str, seed: int = 0):
    import apekit
    from apekit.routing.ensemble import APE

    torch.manual_seed(seed)
    mtr = apekit.create_expert("mtr", variant=variant, future_len=FUTURE, num_input_attr_agent=18 + PAST)
    cv = apekit.create_expert("constvel", future_len=FUTURE)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=FUTURE,
                                  num_modes=mtr.num_modes, num_experts=2, width=ROUTER_WIDTH["width"])
    return mtr, APE([mtr, cv], router)


def batch_of(cfg: Dict, size: int, seed: int = 0):
    from apekit.testing import random_batch

    return random_batch(size, num_agents=cfg["agents"], past_len=PAST, future_len=FUTURE, num_roads=cfg["roads"],
                        num_points=cfg["points"], seed=seed)


def paired(a: Callable[[], None], b: Callable[[], None], reps: int, warmup: int,
           after_pair: Optional[Callable[[], None]] = None) -> Tuple[List[float], List[float]]:
    """Time a and b ``reps`` times each, back to back, alternating the order, after ``warmup``
    untimed pairs; ``after_pair`` (untimed) runs after every pair, warm-up ones included."""
    for _ in range(warmup):
        a()
        b()
        if after_pair is not None:
            after_pair()
    ta, tb = [], []
    for i in range(reps):
        order = [(a, ta), (b, tb)] if i % 2 == 0 else [(b, tb), (a, ta)]
        for fn, out in order:
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
        if after_pair is not None:
            after_pair()
    return ta, tb


def timed(fn: Callable[[], None], reps: int, warmup: int = 3) -> List[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def interleaved(a: Callable[[], None], b: Callable[[], None], extra: Callable[[], None], reps: int, warmup: int,
                extra_per_rep: int = 5) -> Tuple[List[float], List[float], List[float]]:
    """Like :func:`paired`, with ``extra_per_rep`` timings of ``extra`` inside every repetition,
    so that ``extra / a`` compares timings taken in the same stretch of a fluctuating load."""
    for _ in range(warmup):
        a()
        b()
        extra()
    ta, tb, te = [], [], []
    for i in range(reps):
        order = [(a, ta, 1), (b, tb, 1), (extra, te, extra_per_rep)]
        for fn, out, n in (order if i % 2 == 0 else order[::-1]):
            for _ in range(n):
                t0 = time.perf_counter()
                fn()
                out.append(time.perf_counter() - t0)
    return ta, tb, te


def report(label: str, ta: List[float], tb: List[float], extra: List[float], target: float) -> Dict[str, float]:
    ma, mb, me = statistics.median(ta), statistics.median(tb), statistics.median(extra)
    pair = statistics.median([y / x for x, y in zip(ta, tb)])
    comp = 100.0 * me / ma
    verdict = "OK" if comp <= target else "ABOVE TARGET"
    print(f"  {label:<26} deep {ma * 1e3:10.2f} ms | APE {mb * 1e3:10.2f} ms | end-to-end ratio {mb / ma:.3f} "
          f"(pair median {pair:.3f}) | APE extra alone {me * 1e3:8.2f} ms = {comp:5.1f} % of deep "
          f"(target <= {target:.0f} %: {verdict})")
    return {"deep_s": ma, "ape_s": mb, "ratio": mb / ma, "pair_ratio": pair, "extra_s": me, "extra_pct": comp}


def bench_inference(cfg: Dict, size: int, reps: int, warmup: int) -> Dict[str, float]:
    from apekit.routing.base import stack_candidates

    mtr, ape = build(cfg["variant"])
    mtr.eval()
    ape.eval()
    batch = batch_of(cfg, size)
    with torch.no_grad():
        feats = mtr.encode(batch)
        deep = mtr.decode(feats, batch).detach()
        rule = ape.rule_experts[0]

    def extra() -> None:
        with torch.no_grad():
            cands = stack_candidates([deep, rule.predict(batch)])
            ape.router.select(feats, batch, cands)

    ta, tb, te = interleaved(lambda: mtr.predict(batch), lambda: ape.predict(batch), extra, reps, warmup)
    return report(f"inference B={size} (n={reps})", ta, tb, te, 5.0)


def bench_training(cfg: Dict, size: int, reps: int, warmup: int) -> Dict[str, float]:
    from apekit.optim import adamw
    from apekit.routing.concurrent import ConcurrentTrainer
    from apekit.routing.config import TrainingConfig
    from apekit.routing.base import stack_candidates
    from apekit.routing.buffer import FootprintBuffer

    mtr, ape = build(cfg["variant"])
    plain_mtr, _ = build(cfg["variant"])  # a twin with its own optimiser for the baseline
    batch = batch_of(cfg, size)
    # apekit's AdamW for all three (apekit.optim.adamw, what fit_ape trains with), so that the
    # baseline's deep update and Algorithm 1's are the same update
    plain_opt = adamw(plain_mtr.parameters(), lr=1e-4, weight_decay=0.01)
    deep_opt = adamw(mtr.parameters(), lr=1e-4, weight_decay=0.01)
    router_opt = adamw(ape.router.parameters(), lr=1e-4, weight_decay=0.01)
    core = ConcurrentTrainer(ape, TrainingConfig(**ROUTER_UPDATES), deep_optimizer=deep_opt, router_optimizer=router_opt,
                             buffer=FootprintBuffer(10000))
    plain_mtr.train()
    ape.train()

    def plain_step() -> None:
        losses = plain_mtr.loss(batch, plain_mtr(batch))
        plain_opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        plain_opt.step()

    ta, tb = paired(plain_step, lambda: core.step(batch), reps, warmup)
    with torch.no_grad():
        feats = mtr.encode(batch)
        deep = mtr.decode(feats, batch).detach()
    rule = ape.rule_experts[0]

    def extra() -> None:  # Algorithm 1's additions to the deep step
        cands = stack_candidates([deep, rule.predict(batch)])
        fresh = core.router_trainer.record(batch, feats.center, cands)
        core.router_trainer.update(size, fresh)

    te = timed(extra, max(10, 3 * reps))
    return report(f"train step B={size} (n={reps})", ta, tb, te, 15.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["small", "paper"], choices=sorted(CONFIGS))
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared machine more threads mostly measure contention)")
    ap.add_argument("--train-batch", type=int, default=16)
    ap.add_argument("--reps", type=float, default=1.0, help="scale every repetition count")
    ap.add_argument("--router-width", type=int, default=None,
                    help="the learned router's width (default: its default_width, 128 for small MTR, 256 for paper)")
    ap.add_argument("--router-updates", type=int, default=None,
                    help="router updates per deep step in the training benchmark (default: TrainingConfig's)")
    args = ap.parse_args()
    ROUTER_WIDTH["width"] = args.router_width
    if args.router_updates is not None:
        ROUTER_UPDATES["router_updates_per_step"] = args.router_updates
    torch.set_num_threads(args.threads)
    # (reps B=1, reps B=64, reps train, warm-up) per configuration
    plan = {"small": (30, 7, 5, 2), "paper": (10, 3, 3, 1)}
    print(f"APE router overhead on CPU: torch {torch.__version__}, torch threads={torch.get_num_threads()}, "
          f"past {PAST} / future {FUTURE} steps, random batches; medians over n timed repetitions after warm-up, "
          f"deep and APE timed back to back, alternating")
    for name in args.configs:
        cfg = CONFIGS[name]
        r1, r64, rt, wu = plan[name]
        r1, r64, rt = (max(1, round(v * args.reps)) for v in (r1, r64, rt))
        mtr, ape = build(cfg["variant"])
        n_deep = sum(p.numel() for p in mtr.parameters()) / 1e6
        n_router = sum(p.numel() for p in ape.router.parameters()) / 1e6
        print(f"{name}: MTR {cfg['variant']} ({n_deep:.2f} M params) + constvel + learned router "
              f"({n_router:.2f} M params), {cfg['agents']} agents, {cfg['roads']} polylines x {cfg['points']} points, "
              f"warm-up {wu}")
        bench_inference(cfg, 1, r1, wu)
        bench_inference(cfg, 64, r64, wu)
        bench_training(cfg, args.train_batch, rt, wu)


if __name__ == "__main__":
    main()
