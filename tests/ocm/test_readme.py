"""The README's Python examples run as written (they are part of the docs' promise)."""

import pathlib
import re


def test_readme_python_blocks_run():
    root = pathlib.Path(__file__).resolve().parents[2]
    blocks = re.findall(r"```python\n(.*?)```", (root / "README.md").read_text(), re.S)
    assert len(blocks) >= 2
    ns: dict = {}
    exec(compile("\n".join(blocks), "README.md", "exec"), ns)
    assert ns["res"].stats["max_abs_T_gear_Nm"][0] > 0
    assert abs(ns["T_ctrl"]) <= 50.0
