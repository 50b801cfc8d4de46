#!/usr/bin/env python3
"""The training peer for hobble's `bench model`: mbrl-lib 0.2.0's GaussianMLP ensemble (PyTorch,
CPU) at hobble's shape, timed the way `hobble bench model` times its own training.

Shape: 5 members x 4 hidden layers of 200 swish units, input 40, output 2 x 26 (mean and
log-variance), batch 256 per member, Adam at lr 1e-3, mbrl-lib's own Gaussian NLL `loss`.
Two rates, as hobble reports them:
  - raw: the gradient step alone, on batches built beforehand;
  - with assembly: each step first draws every member's 256 rows from a 4,000-transition numpy
    replay (bootstrap indices per member) and builds the tensors, as hobble gathers its batches.

Set-up (Python 3.10; hydra-core 1.0.3, which mbrl 0.2.0 pins, breaks on 3.11):
    python3.10 -m venv /tmp/mbrl-venv && /tmp/mbrl-venv/bin/pip install "pip<24.1" \
      && /tmp/mbrl-venv/bin/pip install torch mbrl==0.2.0
(pip 24.1 and later refuse the metadata of the omegaconf 2.0.x that mbrl 0.2.0 requires.)
Run: /tmp/mbrl-venv/bin/python deploy/peers/mbrl-train.py [--steps 200] [--threads 2] [--json]
Side by side with hobble, alternating: deploy/peers/train-ab (see BENCHMARKS.md).
"""

import argparse
import json
import time

import numpy as np
import torch
import mbrl
from mbrl.models import GaussianMLP

MEMBERS, HIDDEN, LAYERS, INPUT, STATE, BATCH, REPLAY = 5, 200, 4, 40, 26, 256, 4000


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="timed gradient steps per rate")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    model = GaussianMLP(
        in_size=INPUT,
        out_size=STATE,
        device="cpu",
        num_layers=LAYERS,
        ensemble_size=MEMBERS,
        hid_size=HIDDEN,
        deterministic=False,
        propagation_method=None,
        learn_logvar_bounds=True,
        activation_fn_cfg={"_target_": "torch.nn.SiLU"},
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    inputs = rng.standard_normal((REPLAY, INPUT)).astype(np.float32)
    targets = rng.standard_normal((REPLAY, STATE)).astype(np.float32)

    def assemble():
        picks = rng.integers(0, REPLAY, size=(MEMBERS, BATCH))
        return torch.from_numpy(inputs[picks]), torch.from_numpy(targets[picks])

    def step(x, y):
        model.train()
        optimizer.zero_grad()
        loss, _ = model.loss(x, y)
        loss.backward()
        optimizer.step()

    for _ in range(10):  # warm-up: allocator, thread pool, kernels chosen
        step(*assemble())

    batches = [assemble() for _ in range(args.steps)]
    began = time.perf_counter()
    for x, y in batches:
        step(x, y)
    raw = args.steps / (time.perf_counter() - began)

    began = time.perf_counter()
    for _ in range(args.steps):
        step(*assemble())
    assembled = args.steps / (time.perf_counter() - began)

    report = {
        "peer": f"mbrl-lib {mbrl.__version__} GaussianMLP, torch {torch.__version__}",
        "threads": torch.get_num_threads(),
        "steps": args.steps,
        "raw_steps_per_s": raw,
        "steps_per_s": assembled,
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{report['peer']}, {report['threads']} threads: {assembled:.1f} steps/s, "
            f"{raw:.1f} steps/s without assembling the batch"
        )


if __name__ == "__main__":
    main()
