"""The first design of every example config and the numerics it was computed with.

A design is a long floating-point computation (numpy, scipy and OpenBLAS, Clarabel through
cvxpy, differential evolution) whose iterations turn last bits into other parameter sets. With
the locked versions (requirements.lock) it is the same on every run of one machine, whatever the
process did before (tests/ocm/test_determinism.py); on another CPU it can differ: numpy's
float64 exp, log, power, arctan2 have other implementations on AVX-512 than on AVX2, and
OpenBLAS picks its kernels by CPU. This prints the ids with what decides them, for the README's
table; ``--check`` compares with that table and exits 1 where an id differs.

``--cpu avx2`` runs it under an AVX2 machine's numerics on an AVX-512 one: numpy's AVX-512
dispatch off (``NPY_DISABLE_CPU_FEATURES``) and OpenBLAS on its Zen kernels
(``OPENBLAS_CORETYPE``). Checked against a real AVX2 AMD EPYC: the ids it gave on 2026-12-22
(the README's "Haswell Zen" column then) came out the same for every example, so both columns
can be measured on one machine.

    python benchmarks/design_ids.py [--check] [--cpu avx2]
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script: the project before this folder (cognitive.py here)

from ocm.config import load_config  # noqa: E402
from ocm.jobs.setup import setup  # noqa: E402

EXAMPLES = ("paper", "aging", "fleet", "faults", "identification", "robustness", "three_mass")


def numerics() -> dict:
    try:  # numpy 2
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy 1.26
        from numpy.core._multiarray_umath import __cpu_features__
    from threadpoolctl import threadpool_info

    # (X86_V3 / X86_V4: numpy 2's dispatch levels, AVX2 and AVX-512; off where disabled)
    simd = sorted(f for f, on in __cpu_features__.items() if on and (f.startswith(("AVX512", "X86_V")) or f in ("AVX2", "FMA3")))
    blas = sorted({str(i.get("architecture")) for i in threadpool_info() if i.get("user_api") == "blas"})
    return {"numpy_simd": " ".join(simd), "openblas_kernels": " ".join(blas)}


def avx2_env() -> dict:
    """The environment that gives an AVX2 machine's numerics here (see the module docstring)."""
    from cognitive.blas import numpy_avx512_off

    return numpy_avx512_off() | {"OPENBLAS_CORETYPE": "Zen", "OCM_DESIGN_IDS_CPU": "avx2"}


def main(argv: list[str]) -> int:
    if "--cpu" in argv and os.environ.get("OCM_DESIGN_IDS_CPU") is None:
        cpu = argv[argv.index("--cpu") + 1]
        if cpu != "avx2":
            print(f"--cpu: only avx2 can be had here, not {cpu!r}", file=sys.stderr)
            return 2
        return subprocess.call([sys.executable, __file__, *argv], env=dict(os.environ, **avx2_env()))
    out = {"numerics": numerics(), "designs": {}}
    for name in EXAMPLES:
        cfg = load_config(ROOT / "examples" / f"{name}.toml")
        t0 = time.perf_counter()
        su = setup(cfg)
        out["designs"][name] = {"design": cfg.ocm.design, "mode": cfg.ocm.mode, "id": su.ps0.id,
                                "s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print(json.dumps(out, indent=1))
    if "--check" in argv:
        text = (ROOT / "README.md").read_text()
        head = re.search(r"^\| example \| design, mode \|(.*)\|$", text, flags=re.M)
        columns = [c.strip() for c in head.group(1).split("|")] if head else []
        kernels = out["numerics"]["openblas_kernels"]
        if kernels not in columns:
            print(f"the README's table has no column for OpenBLAS's {kernels} kernels ({columns}): add one",
                  file=sys.stderr)  # fmt: skip
            return 1
        j = columns.index(kernels)
        rows = re.findall(r"^\| `examples/(\w+)\.toml` \| [^|]+ \|(.*)\|$", text, flags=re.M)
        table = {n: cells.split("|")[j].strip().strip("`") for n, cells in rows}
        bad = {n: (table.get(n), d["id"]) for n, d in out["designs"].items() if table.get(n) != d["id"]}
        if bad:
            print(f"design ids differ from the README's {kernels} column (README, here): {bad}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
