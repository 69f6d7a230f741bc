"""Bad configs are rejected before anything runs, with the key path, the value and the bound."""

import json
import math
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from ocm.cli import app
from ocm.config import ConfigError, ExperimentConfig, load_config, parse_config
from sim.config import PlantConfig

runner = CliRunner()


def error_of(data) -> str:
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    return str(e.value)


def test_negative_inertia_names_field_value_and_bound():
    msg = error_of({"plant": {"J1_kgm2": -0.1}})
    assert "plant.J1_kgm2" in msg and "-0.1" in msg and "greater than 0" in msg


def test_nan_backlash_is_rejected():
    msg = error_of({"plant": {"backlash_half_width_rad": math.nan}})
    assert "plant.backlash_half_width_rad" in msg and "nan" in msg and "finite" in msg


@pytest.mark.parametrize("bad", [10.5, 10.0, "10"])
def test_non_integer_delay_is_rejected(bad):
    msg = error_of({"sensors": {"w2_delay_samples": bad}})
    assert "sensors.w2_delay_samples" in msg and "integer" in msg


def test_unknown_key_lists_the_allowed_keys():
    msg = error_of({"plant": {"J3_kgm2": 1.0}})
    assert "plant.J3_kgm2: unknown key" in msg and "J2_kgm2" in msg
    msg = error_of({"plant": {"motor": {"bandwith_hz": 40}}})
    assert "plant.motor.bandwith_hz: unknown key" in msg and "bandwidth_hz" in msg


def test_out_of_range_and_duplicate_scenarios():
    assert "sensors.w2_frame_loss_probability" in error_of({"sensors": {"w2_frame_loss_probability": 1.0}})
    msg = error_of({"scenario": [{"name": "a"}, {"name": "a"}]})
    assert "unique" in msg and "'a'" in msg
    assert "scenario[0].driver.ramp_s" in error_of({"scenario": [{"name": "a", "driver": {"kind": "tip_in", "ramp_s": -1}}]})


def test_models_are_frozen_and_derived_values_are_not_fields():
    p = PlantConfig()
    with pytest.raises(Exception):
        p.J1_kgm2 = 1.0  # type: ignore[misc]
    assert "first_mode_hz" not in PlantConfig.model_fields


def test_json_schema_is_exported():
    schema = ExperimentConfig.model_json_schema()
    assert "plant" in schema["properties"] and "sensors" in schema["properties"]
    res = runner.invoke(app, ["schema"])
    assert res.exit_code == 0 and "w2_delay_samples" in res.output


def test_cli_validate_exit_codes(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[plant]\nJ2_kgm2 = 0.4\n[sensors]\nw2_delay_samples = 8\n[[scenario]]\nname = "tip"\n')
    res = runner.invoke(app, ["validate", str(good)])
    assert res.exit_code == 0, res.output
    assert "valid" in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nJ1_kgm2 = -1.0\n")
    res = runner.invoke(app, ["validate", str(bad)])
    assert res.exit_code == 2
    assert "plant.J1_kgm2" in res.output
    broken = tmp_path / "broken.toml"
    broken.write_text("[plant\n")
    assert runner.invoke(app, ["validate", str(broken)]).exit_code == 2
    assert runner.invoke(app, ["validate", str(tmp_path / "missing.toml")]).exit_code == 2


def test_cli_simulate_writes_and_refuses_to_overwrite(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sensors]\nw2_delay_samples = 4\n[[scenario]]\nname = "tip"\nduration_s = 0.5\n')
    out = tmp_path / "out"
    res = runner.invoke(app, ["simulate", str(cfg), "--out", str(out)])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["first_mode_hz"] == pytest.approx(7.0)
    header = (out / "tip.csv").read_text().splitlines()[0]
    assert header.startswith("t_s,T_driver_Nm")
    res = runner.invoke(app, ["simulate", str(cfg), "--out", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.output


def test_console_script_help_and_bad_input_exit_code(tmp_path):
    exe = [sys.executable, "-m", "ocm.cli"]
    out = subprocess.run([*exe, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "bench" in out.stdout
    # the config tables the help names keep their brackets (rich markup took them for style tags)
    out = subprocess.run([*exe, "run", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "With [aging]:" in out.stdout and "[monte_carlo]" in out.stdout
    out = subprocess.run([*exe, "design", "--help"], capture_output=True, text=True)
    assert "[nominal] is the model" in " ".join(out.stdout.split())
    # a long CAN delay is valid, and said with what a design will cost (a delay given in ms at 0.1 ms a tick)
    slow = tmp_path / "slow.toml"
    slow.write_text("[sensors]\nw2_delay_samples = 100\n[timing]\nsample_time_s = 0.0001\n")
    out = subprocess.run([*exe, "validate", str(slow)], capture_output=True, text=True)
    assert out.returncode == 0 and "valid" in out.stdout
    assert "warning: a CAN delay of 100 ticks (10 ms at 0.0001 s a tick" in out.stderr and "about 3 min" in out.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensors]\nw2_delay_samples = 2.5\n")
    out = subprocess.run([*exe, "validate", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2 and "sensors.w2_delay_samples" in out.stderr


def test_examples_and_readme_config_validate():
    import pathlib
    import re
    import tomllib

    root = pathlib.Path(__file__).resolve().parents[2]
    for path in sorted((root / "examples").glob("*.toml")):
        load_config(path)
    readme = (root / "README.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", readme, re.S)
    assert blocks
    for b in blocks:
        parse_config(tomllib.loads(b), "README")


@pytest.mark.slow
def test_bench_quick_runs_and_reports_agreeing_check_values():
    from ocm.jobs.bench import run_benchmark

    res = run_benchmark(quick=True, cold_compile=False)
    assert res["checks_pass"], res["check_rel_diff"]
    for key in ("steps_per_s", "vehicle_steps_per_s", "w1_end", "max_abs_T_gear", "batch_sum_w1_end"):
        assert res[key] > 0


def test_bench_builds_the_tuned_c_reference_it_finds(tmp_path, monkeypatch):
    """``OCM_TUNED_C_DIR``: its sim_c.c is built and run, its best time read from the JSON it
    prints; one that prints something else is left out, not a crash; none there: None."""
    import shutil

    from ocm.jobs.bench import _tuned_c_reference

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    good, bad = tmp_path / "good", tmp_path / "bad"
    for d, text in ((good, '{\\"t_min\\": 0.25, \\"w1_end\\": 1.5}'), (bad, "no json")):
        d.mkdir()
        (d / "sim_c.c").write_text(f'#include <stdio.h>\nint main(void) {{ printf("{text}\\n"); return 0; }}\n')
    monkeypatch.setenv("OCM_TUNED_C_DIR", str(good))
    r = _tuned_c_reference(1000)
    assert r["tuned_c_steps_per_s"] == pytest.approx(4000.0) and r["tuned_c_w1_end"] == 1.5
    monkeypatch.setenv("OCM_TUNED_C_DIR", str(bad))
    assert _tuned_c_reference(1000) is None
    monkeypatch.setenv("OCM_TUNED_C_DIR", str(tmp_path / "none"))
    assert _tuned_c_reference(1000) is None
