"""Vehicle lives: epochs on the aged drive train, the OCM's state carried over, the commit
protocol (a run stopped at any step of an epoch's commit and resumed writes the same bytes),
a real kill -9 and resume through the CLI, Miner's rule, and bad folders named."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ocm.config import load_config
from ocm.evaluate.life import fatigue_damage
from ocm.jobs.life import run_life
from ocm.store.columns import EPOCH_COLUMNS
from ocm.store.life import ResumeError, read_epochs
from sim.config import StepsProfile

pytestmark = pytest.mark.slow  # the module's fixtures run lives, designs or user-plant compiles

ROOT = Path(__file__).resolve().parents[2]


def tiny(epochs=3, modes=("off", "fixed", "adaptive"), duration=6.0):
    """examples/aging.toml shortened: no test drive, a 6 s drive, a few epochs."""
    cfg = load_config(ROOT / "examples" / "aging.toml")
    sc = cfg.scenario[0].model_copy(update={"duration_s": duration, "driver": StepsProfile(
        points=[(0.0, 0.0), (1.0, 60.0), (2.5, -30.0), (4.0, 80.0), (5.0, 20.0)], ramp_s=0.04)})  # fmt: skip
    ag = cfg.aging.model_copy(update={"epochs": epochs, "modes": list(modes)})
    return cfg.model_copy(update={"identification": None, "aging": ag, "scenario": [sc]})


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("life") / "straight"
    res = run_life(tiny(), out, figures=True)
    return out, res


def _files(out: Path) -> dict[str, bytes]:
    """The epoch tables and the Zarr chunks: what must be identical after a resume."""
    fs = sorted((out / "epochs").glob("*.parquet")) + sorted(p for p in (out / "timeseries.zarr").rglob("*") if p.is_file())
    return {str(p.relative_to(out)): p.read_bytes() for p in fs}


def test_life_tables_follow_the_aging_laws(straight):
    out, res = straight
    ep = read_epochs(out)
    assert set(ep) == set(EPOCH_COLUMNS)
    assert ep["epoch"].size == 3 * 3
    for mode in ("off", "fixed", "adaptive"):
        sel = ep["mode"] == mode
        assert list(ep["epoch"][sel]) == [0, 1, 2]
        # identical lives: every mode drives the same aged drive train
        assert np.array_equal(ep["true_stiffness_Nm_per_rad"][sel], ep["true_stiffness_Nm_per_rad"][ep["mode"] == "off"])
        assert np.all(np.diff(ep["true_backlash_half_width_rad"][sel]) > 0)  # wear only grows
        assert np.all(np.diff(ep["transmitted_MJ"][sel]) > 0)
        assert np.all(np.diff(ep["damage_total"][sel]) > 0)
        assert np.all(np.diff(ep["km"][sel]) > 0)
    on = ep["mode"] == "fixed"
    assert np.all(ep["peak_reduction_db"][on] > 10.0)  # the damping works on the aged drive train
    # the damping lowers the shaft's fatigue damage
    assert ep["damage_total"][on][-1] < ep["damage_total"][ep["mode"] == "off"][-1]
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["committed_epochs"] == 3 and len(man["epoch_files"]) == 3
    assert res.summary["modes"]["fixed"]["peak_reduction_start_db"] > 10.0
    # the time split: the start of life (test drive, first design) and the epochs' simulated ticks a second
    assert res.summary["setup_s_this_session"] > 0.0 and res.summary["epoch_ticks_per_s_this_session"] > 0.0
    for f in ("summary.json", "report.html", "figures/life_parameters.png", "figures/life_kpis.png", "figures/life_damage.png"):
        assert (out / f).is_file(), f


def test_ocm_report_rebuilds_a_life_report(straight):
    from typer.testing import CliRunner

    from ocm.cli import app

    out, _ = straight
    (out / "report.html").unlink()
    r = CliRunner().invoke(app, ["report", str(out)])
    assert r.exit_code == 0, r.output
    html = (out / "report.html").read_text()
    assert "Vehicle life" in html and "life_kpis.png" in html


def test_zarr_time_series_hold_the_decimated_drive(straight):
    import zarr

    out, _ = straight
    g = zarr.open_group(str(out / "timeseries.zarr"), mode="r")
    a = g["adaptive"][:]
    sig = g.attrs["signals"]
    assert a.shape == (3, len(sig), 600) and np.isfinite(a).all()  # 6 s at 1 kHz, every 10th tick
    assert g.attrs["decimation"] == 10 and "T_gear_Nm" in sig
    ep = read_epochs(out)
    off = ep["mode"] == "off"
    # the stored drive is the one the epoch's KPIs come from: its oscillation shows in the band
    assert np.all(np.std(g["off"][:, sig.index("T_gear_Nm")], axis=1) > 0)
    assert ep["epoch"][off].tolist() == [0, 1, 2]


class Killed(Exception):
    pass


def _stopped(out: Path, when) -> None:
    """A tiny life into ``out`` stopped, as a kill would, at the first commit step (epoch,
    phase) for which ``when`` is true."""

    def hook(epoch, ph):
        if when(epoch, ph):
            raise Killed

    with pytest.raises(Killed):
        run_life(tiny(), out, figures=False, on_commit=hook)


@pytest.mark.parametrize("phase", ["data", "timeseries", "checkpoint", "manifest"])
def test_stopped_at_any_commit_step_and_resumed_gives_the_same_bytes(straight, tmp_path, phase):
    out0, _ = straight
    out = tmp_path / "run"
    _stopped(out, lambda epoch, ph: epoch == 1 and ph == phase)
    man = json.loads((out / "manifest.json").read_text())
    assert man["committed_epochs"] == (2 if phase == "manifest" else 1)  # nothing committed is lost
    run_life(None, out, resume=True, figures=False)
    assert _files(out) == _files(out0)


@pytest.mark.slow
def test_kill_9_and_resume_through_the_cli(straight, tmp_path):
    """A real kill: the ocm process is killed once an epoch is committed, then resumed."""
    out0, _ = straight
    cfg_path = tmp_path / "tiny.json"
    cfg_path.write_text(tiny().model_dump_json())
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "ocm.cli", "run", str(cfg_path), "--out", str(out), "--quiet", "--no-figures"]
    p = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and p.poll() is None:
        m = out / "manifest.json"
        if m.exists() and json.loads(m.read_text() or "{}").get("committed_epochs", 0) >= 1:
            break
        time.sleep(0.05)
    if p.poll() is None:
        p.send_signal(signal.SIGKILL)
    p.wait()
    r = subprocess.run([sys.executable, "-m", "ocm.cli", "run", "--resume", str(out), "--quiet", "--no-figures"], env=env,
                       cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert _files(out) == _files(out0)


def test_resume_before_the_first_commit_starts_again(straight, tmp_path):
    out0, _ = straight
    out = tmp_path / "early"
    _stopped(out, lambda epoch, ph: True)
    assert not (out / "manifest.json").exists()
    run_life(None, out, resume=True, figures=False)
    assert _files(out) == _files(out0)


def test_resume_refuses_what_it_cannot_continue(straight, tmp_path):
    out0, _ = straight
    with pytest.raises(ResumeError, match="another configuration"):
        run_life(tiny(epochs=4), out0, resume=True)
    with pytest.raises(ResumeError, match="no manifest"):
        run_life(None, tmp_path, resume=True)
    from ocm.store.files import ResultsFolderError

    with pytest.raises(ResultsFolderError, match="--resume"):
        run_life(tiny(), out0)
    from typer.testing import CliRunner

    from ocm.cli import app

    (tmp_path / "config.json").write_text('{"plant": {"J1_kgm2": -1}}')
    r = CliRunner().invoke(app, ["run", "--resume", str(tmp_path), "--quiet"])
    assert r.exit_code == 2 and "not a valid configuration" in r.output


def test_miners_rule_on_a_pure_cycle_load():
    from ocm.config import FatigueConfig

    f = FatigueConfig(sn_exponent=4.0, reference_amplitude_Nm=100.0, reference_cycles=1000.0)
    t = np.arange(0, 50.0, 0.001)
    x = 100.0 * np.sin(2 * np.pi * 2.0 * t)  # 100 full cycles at the reference amplitude
    assert fatigue_damage(x, f) == pytest.approx(0.1, rel=0.02)
    assert fatigue_damage(2.0 * x, f) == pytest.approx(0.1 * 2.0**4, rel=0.02)  # Basquin: (S/S_ref)^m
    assert fatigue_damage(x, f, repetitions=3.0) == pytest.approx(0.3, rel=0.02)
    assert fatigue_damage(np.full(100, 5.0), f) == 0.0
    assert math.isfinite(fatigue_damage(x + 1e-3 * np.random.default_rng(0).normal(size=x.size), f))
