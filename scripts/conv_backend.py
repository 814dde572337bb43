"""Time one draw of the shipped model per batch size with oneDNN (torch's threads), and with
ATen's kernels in 2 and in 1 thread: the evidence for diffusion/networks.py SMALL_BATCH and
SMALL_BATCH_THREADS. Interleaved rounds, medians, so the variants share the machine's minutes.

    .venv/bin/python scripts/conv_backend.py [--rounds 5] [--steps 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from trajdiffuser.diffusion import TrajDiffuser
from trajdiffuser.diffusion import networks
from trajdiffuser.problem import sample_problem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batches", default="1,2,4,8,12,16,32,100")
    ap.add_argument("--model", default=None)
    args = ap.parse_args()
    model = TrajDiffuser.load(args.model)
    problems = [sample_problem(2, i) for i in range(5)]
    batches = [int(b) for b in args.batches.split(",")]
    defaults = networks.SMALL_BATCH, networks.SMALL_BATCH_THREADS
    # (SMALL_BATCH, SMALL_BATCH_THREADS); SMALL_BATCH 0 leaves every batch on oneDNN with torch's threads
    variants = {"onednn": (0, 1), "native_2_threads": (10**9, 2), "native_1_thread": (10**9, 1)}
    times: dict[tuple[int, str], list[float]] = {}
    for rnd in range(args.rounds + 1):  # round 0 warms up every shape and variant
        for n in batches:
            for name, (networks.SMALL_BATCH, networks.SMALL_BATCH_THREADS) in variants.items():
                for p in problems[: 1 if rnd == 0 else None]:
                    t0 = time.perf_counter()
                    model.sample(p, n=n, steps=args.steps)
                    if rnd:
                        times.setdefault((n, name), []).append(time.perf_counter() - t0)
    networks.SMALL_BATCH, networks.SMALL_BATCH_THREADS = defaults
    rows = [{"batch": n, "steps": args.steps, **{f"{v}_median_s": float(np.median(times[(n, v)]))
                                                 for v in variants}} for n in batches]
    print(json.dumps({"torch_threads": torch.get_num_threads(), "small_batch": defaults[0],
                      "small_batch_threads": defaults[1], "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
