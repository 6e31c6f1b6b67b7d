"""benchmarks/bench_flops.py counts the CPU attention kernels FlopCounterMode's own table lacks."""

from __future__ import annotations


import torch
import torch.nn.functional as F

from _scripts import load_script


def _bench():
    return load_script("benchmarks/bench_flops.py", "bench_flops")


def test_counts_matmuls_and_cpu_sdpa_forward_and_backward():
    bench = _bench()
    torch.set_num_threads(1)
    b, h, L, S, d = 2, 3, 5, 7, 8
    q = torch.randn(b, h, L, d, requires_grad=True)
    k, v = torch.randn(b, h, S, d, requires_grad=True), torch.randn(b, h, S, d, requires_grad=True)
    mask = torch.ones(b, 1, 1, S, dtype=torch.bool)
    total, by_op = bench.count_flops(lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=mask))
    assert total == 4 * b * h * L * S * d  # q kᵀ and p v, 2 FLOPs per multiply-add
    total, by_op = bench.count_flops(
        lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=mask).sum().backward())
    assert total == 4 * b * h * L * S * d * 3.5  # backward = 2.5 x forward (FlopCounterMode's formula)
    x, w = torch.randn(10, 4), torch.randn(6, 4)
    assert bench.count_flops(lambda: F.linear(x, w))[0] == 2 * 10 * 4 * 6
