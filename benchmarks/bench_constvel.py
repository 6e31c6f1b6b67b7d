"""Constant-velocity family throughput: centre agents predicted per second on CPU.

Builds one batch of B centre agents (N = 1 agent slot, T = 11 past steps, F = 80 future steps)
with ``apekit.testing.random_batch`` and times ``predict`` (median of ``--reps`` after a
warm-up) for each rule expert, with 1 torch thread. Target: >= 1,000,000 agents/s for constant
velocity.

``constvel`` is timed alternating with ``plain``, the written-out reference it must match bit
for bit (:func:`apekit.data.layout.centre_state`, a ``[B, F]`` time tensor, ``torch.baddbmm``
and a contiguous copy of the mode expansion: constant velocity as first implemented), so the
ratio of the two is measured in the same run, under the same load.

Most of what is left is the output itself: a fresh ``[B, K, F, 2]`` float32 tensor is 128 MB
at the default size and the first write to each of its 4 KiB pages is a page fault. Running
with ``THP_MEM_ALLOC_ENABLE=1`` (PyTorch's CPU allocator then asks for transparent huge pages)
removes most of that cost where the kernel allows it (``/sys/kernel/mm/transparent_hugepage``).
So the two are timed twice in one process: first under glibc's default allocation (a fresh
``mmap`` per large tensor, page faults on every call), then after
:func:`apekit.data.memory.reuse_freed_memory` — what any process that assembles apekit batches
runs with (``apekit.data.collate`` applies it; ``APEKIT_NO_MALLOPT=1`` turns it off) — where a
freed output's pages are reused by the next call.

Usage: python benchmarks/bench_constvel.py [--batch 200000] [--reps 7]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

import apekit
from apekit.testing import random_batch


def plain_constvel(batch, future_len: int, num_modes: int = 1, default_dt_s: float = 0.1) -> torch.Tensor:
    """Constant velocity written out (the reference of ``tests/experts/test_constvel.py``)."""
    from apekit.data.layout import centre_state, dt_s

    st = centre_state(batch)
    obj = batch["input_dict"]["obj_trajs"]
    dt = dt_s(batch, default=default_dt_s, dtype=obj.dtype, device=obj.device)
    gap = st.gap.to(obj.dtype)
    k = torch.arange(1, future_len + 1, dtype=dt.dtype, device=dt.device)
    t = torch.addcmul((gap * dt)[:, None], k[None, :], dt[:, None])
    traj = torch.baddbmm(st.position[:, None, :], t[..., None], st.velocity[:, None, :])
    return traj[:, None].expand(-1, num_modes, future_len, 2).contiguous().float()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=200_000)
    ap.add_argument("--future", type=int, default=80)
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    batch = random_batch(args.batch, num_agents=1, past_len=11, future_len=args.future, num_roads=1, num_points=2)
    print(f"B={args.batch} centre agents, T=11, F={args.future}, 1 torch thread, median of {args.reps} after "
          f"warm-up; THP_MEM_ALLOC_ENABLE={os.environ.get('THP_MEM_ALLOC_ENABLE', '(unset)')}; 1-min load "
          f"{os.getloadavg()[0]:.2f}")
    cv = apekit.create_expert("constvel", future_len=args.future)
    if not torch.equal(cv.predict(batch).trajectories, plain_constvel(batch, args.future)):
        raise SystemExit("constvel differs from the plain reference")
    fns = {"plain": lambda: plain_constvel(batch, args.future), "constvel": lambda: cv.predict(batch)}
    fresh = None
    for allocation in ("glibc default (fresh pages per call)", "apekit.data.memory.reuse_freed_memory()"):
        if fresh is not None:
            from apekit.data.memory import reuse_freed_memory

            if not reuse_freed_memory():
                print("reuse_freed_memory is off here (not glibc, or APEKIT_NO_MALLOPT=1): one condition only")
                break
        times = {name: [] for name in fns}
        for name in fns:  # warm-up under this allocation policy
            fns[name]()
        for i in range(args.reps):  # alternating: A, B, B, A, ...
            for name in (("plain", "constvel") if i % 2 == 0 else ("constvel", "plain")):
                t0 = time.perf_counter()
                fns[name]()
                times[name].append(time.perf_counter() - t0)
        print(f"allocation: {allocation}")
        for name in ("plain", "constvel"):
            med = statistics.median(times[name])
            print(f"{name:<10} {med * 1e3:8.1f} ms  {args.batch / med:12,.0f} agents/s")
        ratio = statistics.median(times["constvel"]) / statistics.median(times["plain"])
        print(f"{'':<10} constvel / plain = {ratio:.3f} (same run, alternating)")
        if fresh is None:
            fresh = statistics.median(times["constvel"])
        else:
            print(f"{'':<10} constvel with reuse / constvel with fresh pages = "
                  f"{statistics.median(times['constvel']) / fresh:.3f} (same process)")
    for name in ("constacc", "constturn"):
        expert = apekit.create_expert(name, future_len=args.future)
        expert.predict(batch)
        ts = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            expert.predict(batch)
            ts.append(time.perf_counter() - t0)
        med = statistics.median(ts)
        print(f"{name:<10} {med * 1e3:8.1f} ms  {args.batch / med:12,.0f} agents/s")
    print(f"1-min load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
