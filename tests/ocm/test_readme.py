"""The README's Python examples run as written (they are part of the docs' promise)."""

import pathlib
import re

import pytest


@pytest.mark.slow
def test_readme_python_blocks_run():
    root = pathlib.Path(__file__).resolve().parents[2]
    blocks = re.findall(r"```python\n(.*?)```", (root / "README.md").read_text(), re.S)
    assert len(blocks) >= 2
    ns: dict = {}
    exec(compile("\n".join(blocks), "README.md", "exec"), ns)
    assert ns["res"].stats["max_abs_T_gear_Nm"][0] > 0
    assert abs(ns["T_ctrl"]) <= 50.0
    ident = ns["ident"]
    assert ident.identifiable and abs(ident.params["stiffness_Nm_per_rad"] / 150.45663598105114 - 1) < 0.01
    assert ns["report"].modulus_margin[0] >= 0.49 and ns["report"].drive_train_damping[0] >= 0.5
    assert ns["front"].chosen in ns["front"].front
    assert ns["banded_dz"].met and ns["banded"].observer.w2_deadband_rad_s == 0.25
    assert abs(ns["sm"] - ns["report"].modulus_margin[0]) < 1e-4 and len(ns["poles"]) > 10
    fixed = ns["life"].summary["modes"]["fixed"]
    assert ns["ep"]["epoch"].size == 2 and fixed["loss_end_damping_ratio"] == pytest.approx(
        ns["life"].summary["modes"]["oracle"]["damping_ratio_end"] - fixed["damping_ratio_end"])  # fmt: skip
    assert ns["Gc"] == ns["designed"].controller or max(abs(a - b) for a, b in zip(ns["Gc"].num, ns["designed"].controller.num)) < 1e-9
