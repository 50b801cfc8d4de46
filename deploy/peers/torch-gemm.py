#!/usr/bin/env python3
"""The best fp32 GEMM this machine has at hand, for hobble's ceilings: PyTorch's CPU matmul
(MKL / oneDNN inside libtorch) on the ensemble's layer shapes, timed as `hobble bench`'s
`gemm_ceiling_gflops` times the `gemm` crate: the forward pass of 5 members x 4x200 (input 40,
output 52) over R rows per member, best of N passes, FLOPs = 2 x rows x in x out summed over
layers; plus a square 1024^3 product. bf16 too where the CPU has a bf16 matrix unit (AMX) or
bf16 dot products (avx512_bf16); elsewhere torch emulates bf16 and the figure says nothing.

Set-up: the venv of deploy/peers/mbrl-plan.py (only torch is used).
Run: /tmp/mbrl-venv/bin/python deploy/peers/torch-gemm.py [--rows 800] [--threads 2] [--json]
Side by side with hobble's own ceilings, alternating: deploy/peers/ceiling-ab (BENCHMARKS.md).
"""

import argparse
import json
import time

import torch

MEMBERS, INPUT, HIDDEN, LAYERS, OUTPUT = 5, 40, 200, 4, 52


def best_of(repeats, f):
    f()
    best = float("inf")
    for _ in range(repeats):
        began = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - began)
    return best


def layer_dims():
    dims = [(INPUT, HIDDEN)] + [(HIDDEN, HIDDEN)] * (LAYERS - 1) + [(HIDDEN, OUTPUT)]
    return dims


def ensemble_gflops(rows, dtype, repeats):
    """One batched product per layer over all members (torch.bmm), the fastest way to use it."""
    dims = layer_dims()
    gen = torch.Generator().manual_seed(2)
    weights = [torch.rand(MEMBERS, i, o, generator=gen).to(dtype) * 0.2 - 0.1 for i, o in dims]
    x = torch.rand(MEMBERS, rows, INPUT, generator=gen).to(dtype)
    # The activations between layers are inputs, not computed (as hobble's ceiling: GEMMs alone).
    hidden = torch.rand(MEMBERS, rows, HIDDEN, generator=gen).to(dtype)
    inputs = [x] + [hidden] * LAYERS

    def forward():
        for a, w in zip(inputs, weights):
            torch.bmm(a, w)

    seconds = best_of(repeats, forward)
    flops = sum(2 * MEMBERS * rows * i * o for i, o in dims)
    return flops / seconds / 1e9


def square_gflops(n, dtype, repeats):
    gen = torch.Generator().manual_seed(3)
    a = torch.rand(n, n, generator=gen).to(dtype)
    seconds = best_of(repeats, lambda: a @ a)
    return 2 * n**3 / seconds / 1e9


def cpu_flags():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=800, help="rows per member (the paper preset's 200 x 20 / 5)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    flags = cpu_flags()
    bf16_native = bool({"amx_bf16", "avx512_bf16"} & flags)
    out = {
        "peer": f"torch {torch.__version__}",
        "threads": args.threads,
        "rows_per_member": args.rows,
        "fp32_ensemble_gflops": ensemble_gflops(args.rows, torch.float32, args.repeats),
        "fp32_1024_gflops": square_gflops(1024, torch.float32, 5),
        "bf16_native": bf16_native,
    }
    if bf16_native:
        out["bf16_ensemble_gflops"] = ensemble_gflops(args.rows, torch.bfloat16, args.repeats)
        out["bf16_1024_gflops"] = square_gflops(1024, torch.bfloat16, 5)
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:>24}: {value:.1f}" if isinstance(value, float) else f"{key:>24}: {value}")


if __name__ == "__main__":
    main()
