"""The same bits on any compile target and after any process history (the portability issue).

Each case runs tests/ocm/determinism_probe.py in a fresh process; the probe asserts what must
hold inside a process (straight = chunked = continued, batch = single, resumed = straight) and
returns digests of the compiled loop and of a short life, which are compared here:

- the host target in a process that first ran other vehicles (a fleet on a dask worker, whose
  nanny sets BLAS thread counts in the parent's environment, and an experiment on another
  plant) and ``NUMBA_CPU_NAME=generic`` (a generic x86-64 build of every kernel, in the dask
  workers too) in a fresh one: the same bits, loop, life and a fleet on two workers;
  so neither the compile target nor the process's history changes a bit (a difference of
  either fails the comparison);
- another CPU's numerics, as far as they can be had on this one: numpy's AVX-512 code paths off
  (``NPY_DISABLE_CPU_FEATURES``, as on an AVX2 machine such as an AMD EPYC) and OpenBLAS on other
  kernels (``OPENBLAS_CORETYPE``). The loop still gives the same bits (it is compiled code with
  no library call whose result depends on the CPU). A design may come out with other bits, for
  a documented reason: numpy's float64 exp, log, power, arctan2, ... are other implementations
  on AVX-512 than on AVX2 (each within an ulp), OpenBLAS's kernels sum in another order, and the
  iterative designs turn last bits into other parameter sets. So only the loop's digest is
  compared there; the design's independence of the BLAS thread count in those numerics is the
  second test below.

On an AMD EPYC, a life run by the CLI in a process started after a fleet test gave another first
design than the same life in the test process: dask's nanny had left ``OPENBLAS_NUM_THREADS=1``
in the parent's environment, and OpenBLAS's threaded kernels sum in another order than its
single-threaded ones. The design now runs on one BLAS thread (cognitive.blas; tested below
with 1 and 2 threads), and run_fleet restores the environment (tests/ocm/test_fleet.py).
"""

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _other_numerics() -> dict:
    """Environment for numerics of another CPU: numpy's AVX-512 dispatch off where this CPU has
    it, OpenBLAS on its Prescott (SSE3) kernels, which every x86-64 runs."""
    from cognitive.blas import numpy_avx512_off

    env = numpy_avx512_off()
    if platform.machine() in ("x86_64", "AMD64"):
        env["OPENBLAS_CORETYPE"] = "Prescott"
    return env


def _start(tmp_path, name: str, env: dict, *args: str):
    out = tmp_path / f"{name}.json"
    e = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    p = subprocess.Popen([sys.executable, "-m", "tests.ocm.determinism_probe", str(out), *args], cwd=ROOT, env=e,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    return name, p, out


def _results(started) -> dict:
    res = {}
    for name, p, out in started:
        log, _ = p.communicate(timeout=600)
        assert p.returncode == 0, f"{name}: {log[-3000:]}"
        res[name] = json.loads(out.read_text())
    return res


def test_the_same_bits_for_a_generic_target_another_cpus_numerics_and_after_other_vehicles(tmp_path):
    r = _results([_start(tmp_path, "host_after_others", {}, "--fleet", "--after-others"),
                  _start(tmp_path, "generic", {"NUMBA_CPU_NAME": "generic"}, "--fleet")])  # fmt: skip
    r |= _results([_start(tmp_path, "other", _other_numerics(), "--loop-only")])
    assert set(r["generic"]) == {"loop", "life", "fleet"}
    assert r["generic"] == r["host_after_others"]
    assert r["other"]["loop"] == r["generic"]["loop"]


def test_the_design_does_not_depend_on_the_blas_thread_count(tmp_path):
    """OpenBLAS's threaded kernels (here its Prescott ones) sum in another order than its
    single-threaded ones; without cognitive.blas this design came out with other bits on 1 and
    on 2 threads."""
    code = ("import sys; from cognitive import design as ds; from controller.params import Envelope; "
            "from tests.conftest import two_mass; p = ds.NominalPlant.from_plant(two_mass(7.0, backlash_half_width_rad=0.02)); "
            "ps = ds.design_convex(p, 0.001, 10, zeta_ref=1.4, envelope=Envelope(T_ctrl_max_Nm=100.0)).parameter_set; "
            "print(ps.model_dump_json())")  # fmt: skip
    env = {k: v for k, v in _other_numerics().items() if k == "OPENBLAS_CORETYPE"}
    runs = []
    for n in ("1", "2"):
        e = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS=n, **env)
        runs.append(subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=e, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True))  # fmt: skip
    outs = []
    for p in runs:
        o, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(o.strip().splitlines()[-1]))
    assert outs[0] == outs[1]
    assert np.isfinite(outs[0]["controller"]["num"]).all()
