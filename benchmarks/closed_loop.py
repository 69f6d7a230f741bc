"""Benchmark of the SPEC closed-loop workload (shared/bench/SPEC.md) through the public API.

Prints one JSON object: steps_per_s (single vehicle, 10^7 steps, best of 3), compile_s (first
call with an empty JIT cache, in a fresh process) and first_call_s_cached (the same once the
cache is filled), vehicle_steps_per_s (B = 1000, 10^4 steps),
the check values at n = 20,000 and their relative difference from the SPEC's reference values,
and the speed of the C reference (gcc -O2) measured here. Same as `ocm bench --json`.
Usage: python benchmarks/closed_loop.py [--quick]
"""

import json
import sys
from pathlib import Path

# the project first: this folder's cognitive.py and reflective.py would shadow the packages
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ocm.jobs.bench import run_benchmark  # noqa: E402

if __name__ == "__main__":
    print(json.dumps(run_benchmark(quick="--quick" in sys.argv)))
