#!/usr/bin/env python
"""Time and peak memory of :func:`nacnet.estimate_relative_pose` on 100,000 matches, with the
default ``max_matches`` cap (8192) and without it (issue 27: these limits were asserts inside the
test suite; the suite keeps the structural check that the network never sees more than
``max_matches`` columns, ``tests/test_hostile_inputs.py::test_api_100k_matches_subsampled_with_a_warning``).

    OMP_NUM_THREADS=1 python benchmarks/large_n_memory.py [--n 100000] [--dim 128]

Each measurement runs in a fresh child process, so its peak RSS (``ru_maxrss``) belongs to the
one call: a random-init NACNet(dim, 1 res block, 1 NAC block), one warm-up call on 2,000
matches, then one call on ``--n`` uniform random matches. Prints one Markdown table row per
setting (peak RSS growth over the warm-up, wall time, result).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

CHILD = """
import json, resource, sys, time, warnings
import numpy as np, torch
from nacnet import NACNet
from nacnet.api import estimate_relative_pose
n, dim, cap = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
cap = None if cap == "none" else int(cap)
torch.manual_seed(0)
m = NACNet(dim=dim, num_res_blocks=1, num_nac_blocks=1).eval()
K = np.array([[1000.0, 0, 500], [0, 1000, 400], [0, 0, 1]])
rng = np.random.default_rng(0)
estimate_relative_pose(rng.uniform(0, 1000, (2000, 2)), rng.uniform(0, 1000, (2000, 2)), K, K, model=m)
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
a, b = rng.uniform(0, 1000, (n, 2)), rng.uniform(0, 1000, (n, 2))
t = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = estimate_relative_pose(a, b, K, K, model=m, max_matches=cap)
dt = time.perf_counter() - t
r1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"delta_mb": (r1 - r0) / 1024, "time_s": dt, "success": r["success"], "reason": r["reason"][:60]}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--dim", type=int, default=128)
    args = p.parse_args()
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    )
    print("| max_matches | matches | peak RSS growth (MB) | wall (s) | result |\n|---|---|---|---|---|")
    for cap in ("8192", "none"):
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(args.n), str(args.dim), cap], capture_output=True, text=True, check=True
        )
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        res = "pose" if out["success"] else f"no pose: {out['reason']}..."
        print(f"| {cap} | {args.n} | {out['delta_mb']:.0f} | {out['time_s']:.2f} | {res} |")


if __name__ == "__main__":
    main()
