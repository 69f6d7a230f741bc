"""A life's oracle and its probe: the oracle's set is the design method's for the true aged
drive train, re-designed exactly when the truth has moved beyond the threshold; every mode's
loss against it is the difference of the table's own KPIs; the clean tip-in probe reads the
damping of a known mode; the shipped aging example takes the drive train out of the first
design's range (the fixed design loses damping the oracle keeps); and a life with an oracle
resumes to the same bytes."""

import json
import math

import numpy as np
import pytest

from cognitive import design as ds
from controller.params import Envelope
from ocm.evaluate.life import SETTLING_LEVEL, equivalent_damping_ratio, life_summary, tip_in_probe
from ocm.jobs.life import moved, run_life
from ocm.layers.methods import with_w2_deadband
from ocm.store.life import read_epochs
from reflective.supervisor import off_set
from sim.aging import plant_at, vehicle_spread
from sim.config import PlantConfig, SensorConfig, TimingConfig
from tests.ocm.test_life import Killed, _files, tiny

pytestmark = pytest.mark.slow  # lives with designs

MODES = ("off", "fixed", "oracle")


@pytest.fixture(scope="module")
def oracle_life(tmp_path_factory):
    # two epochs of the shipped example: the middle of years 0 - 7.5 and 7.5 - 15, the second
    # after the damper's failure at 220,000 km
    out = tmp_path_factory.mktemp("oracle") / "straight"
    cfg = tiny(epochs=2, modes=MODES)
    return out, cfg, run_life(cfg, out, figures=True)


def test_oracle_designs_for_the_truth_when_it_moved(oracle_life):
    out, cfg, _ = oracle_life
    ep = read_epochs(out)
    orc = ep["mode"] == "oracle"
    assert ep["oracle_designs"][orc].tolist()[0] == 1  # its first design, on the first epoch's truth
    assert np.all(ep["oracle_designs"][~orc] == 0)
    ag = cfg.aging
    truths = [plant_at(cfg.plant, ag, vehicle_spread(ag.spread, cfg.seed), a, W) for a, W in
              zip(ep["age_years"][orc], ep["transmitted_MJ"][orc] - _epoch_work(ep, orc))]  # fmt: skip
    for t, J2, C in zip(truths, ep["true_J2_kgm2"][orc], ep["true_stiffness_Nm_per_rad"][orc]):
        assert (ds.NominalPlant.from_plant(t).J2_kgm2, t.stiffness_Nm_per_rad) == pytest.approx((J2, C), rel=1e-12)
    shift = moved(ds.NominalPlant.from_plant(truths[0]), ds.NominalPlant.from_plant(truths[1]))
    assert shift > ag.oracle_threshold  # the damper failed between the epochs
    assert ep["oracle_designs"][orc].tolist()[1] == 1
    # the first epoch's oracle set is the convex design for that truth, in a fresh call
    env = Envelope(T_ctrl_max_Nm=cfg.ocm.T_ctrl_max_Nm, rate_limit_Nm_per_s=cfg.ocm.rate_limit_Nm_per_s)
    r = ds.design_convex(ds.NominalPlant.from_plant(truths[0]), cfg.timing.sample_time_s, cfg.sensors.w2_delay_samples,
                         envelope=env)  # fmt: skip
    if cfg.w2_deadband_quantum is not None:  # as the OCM's sets get it (on by default with a quantum)
        r = with_w2_deadband(r, ds.NominalPlant.from_plant(truths[0]), cfg.w2_deadband_quantum)
    ps = r.parameter_set if r.report.dead_zone.get("met", True) else off_set(r.parameter_set)
    assert ep["active_set"][orc][0] == ps.id


def _epoch_work(ep, sel):
    """Each epoch's own transmitted work (the table holds the total after it)."""
    tot = ep["transmitted_MJ"][sel]
    return np.diff(np.concatenate(([0.0], tot)))


def test_losses_are_the_differences_to_the_oracle(oracle_life):
    out, _, res = oracle_life
    ep = read_epochs(out)
    for e in (0, 1):
        at = ep["epoch"] == e
        ref = {c: ep[c][at & (ep["mode"] == "oracle")][0] for c in ("peak_reduction_db", "probe_settling_s", "probe_damping_ratio")}
        for m in MODES:
            row = at & (ep["mode"] == m)
            assert ep["loss_probe_settling_s"][row][0] == pytest.approx(ep["probe_settling_s"][row][0] - ref["probe_settling_s"])
            assert ep["loss_damping_ratio"][row][0] == pytest.approx(ref["probe_damping_ratio"] - ep["probe_damping_ratio"][row][0])
            if m == "off":
                assert math.isnan(ep["loss_peak_reduction_db"][row][0])  # no peak reduction without damping
            else:
                assert ep["loss_peak_reduction_db"][row][0] == pytest.approx(ref["peak_reduction_db"] - ep["peak_reduction_db"][row][0])
            assert ep["probe_damping_ratio"][row][0] == pytest.approx(equivalent_damping_ratio(ep["probe_settling_s"][row][0],
                                                                                              ep["true_f0_hz"][row][0]))  # fmt: skip
        # the probe reads no damping as long and damping as short
        off, fixed = (ep["probe_settling_s"][at & (ep["mode"] == m)][0] for m in ("off", "fixed"))
        assert off > 2.0 and fixed < 0.6
    s = res.summary["modes"]
    assert s["oracle"]["loss_end_damping_ratio"] == 0.0 and s["oracle"]["oracle_designs"] == 2
    assert "regret" not in res.summary  # it needs the adaptive mode beside fixed and oracle
    html = (out / "report.html").read_text()
    assert "loss of damping ratio against the oracle" in html and "What self-optimisation is worth" not in html
    from ocm.report.text import life_table

    rows = life_table(res.summary).splitlines()
    assert "loss vs oracle" in rows[0] and [r.split()[0] for r in rows[2:5]] == list(MODES)
    assert float(rows[4].split()[5]) == 0.0  # the oracle's own loss


def test_the_shipped_aging_takes_the_fixed_design_out_of_its_range(oracle_life):
    """After the damper's failure (second epoch, first mode about 4 Hz from 7) the fixed
    start-of-life design keeps much less damping than the design for the truth."""
    out, _, _ = oracle_life
    ep = read_epochs(out)
    late = ep["epoch"] == 1
    z = {m: ep["probe_damping_ratio"][late & (ep["mode"] == m)][0] for m in MODES}
    f0 = ep["true_f0_hz"][late][0]
    assert f0 < 0.75 * ep["true_f0_hz"][ep["epoch"] == 0][0]
    assert z["fixed"] < 0.85 * z["oracle"], z
    assert z["off"] < 0.2 * z["oracle"], z


def test_a_life_with_an_oracle_resumes_to_the_same_bytes(oracle_life, tmp_path):
    out0, cfg, _ = oracle_life
    out = tmp_path / "run"

    def hook(epoch, ph):
        if epoch == 1 and ph == "data":
            raise Killed

    with pytest.raises(Killed):
        run_life(cfg, out, figures=False, on_commit=hook)
    # the second epoch resumes from the checkpoint: the oracle's design and its count with it
    assert json.loads((out / "manifest.json").read_text())["committed_epochs"] == 1
    run_life(None, out, resume=True, figures=False)
    assert _files(out) == _files(out0)


def test_the_probe_reads_the_damping_of_a_known_mode():
    """Without control, a two-mass drive train without backlash whose shaft damping gives the
    mode a damping ratio of 0.05, 0.15 and 0.3: the probe's equivalent damping ratio is within
    10 % of it."""
    assert SETTLING_LEVEL == 0.05
    sensors, timing = SensorConfig(), TimingConfig()
    off = off_set(ds.template_set(ds.NominalPlant.from_plant(PlantConfig()), timing.sample_time_s, sensors.w2_delay_samples))
    for zeta in (0.05, 0.15, 0.3):
        p0 = PlantConfig(backlash_half_width_rad=0.0)
        J1, J2, C = p0.J1_kgm2, p0.J2_kgm2, p0.stiffness_Nm_per_rad
        d = 2.0 * zeta * math.sqrt(C * J1 * J2 / (J1 + J2))
        p = p0.model_copy(update={"damping_Nms_per_rad": d})
        f0 = ds.NominalPlant.from_plant(p).f0_hz
        st = tip_in_probe(p, sensors, timing, {"off": off}, f0)["off"]
        assert equivalent_damping_ratio(st, f0) == pytest.approx(zeta, rel=0.1), (zeta, st)


def test_regret_in_the_summary():
    """With fixed, adaptive and oracle the summary has the adaptive mode's damping ratio of the
    oracle's and the share of the fixed mode's loss it recovers (here a table written by hand)."""
    cfg = tiny(epochs=2, modes=("fixed", "adaptive", "oracle"))
    from ocm.store.columns import EPOCH_COLUMNS

    rows = {c: [] for c in EPOCH_COLUMNS}
    z = {"fixed": (0.4, 0.2), "adaptive": (0.4, 0.36), "oracle": (0.42, 0.4)}
    for e in (0, 1):
        for m in ("fixed", "adaptive", "oracle"):
            for c in EPOCH_COLUMNS:
                rows[c].append({"epoch": e, "mode": m, "active_set": "x", "probe_damping_ratio": z[m][e],
                                "loss_damping_ratio": z["oracle"][e] - z[m][e]}.get(c, 0.0))  # fmt: skip
    ep = {c: np.array(v) for c, v in rows.items()}
    r = life_summary(cfg, ep)["regret"]
    assert r["adaptive_of_oracle_damping_ratio"] == pytest.approx(0.9)
    assert r["fixed_of_oracle_damping_ratio"] == pytest.approx(0.5)
    assert r["fixed_loss_recovered"] == pytest.approx(1.0 - 0.04 / 0.2)


def test_fleet_summary_gives_the_regret_over_the_vehicles():
    from ocm.jobs.fleet import fleet_summary
    from ocm.store.fleet import Run

    lives = {f"v{i}": {"kind": "life", "modes": {m: {"damping_ratio_end": z} for m, z in
                                                 (("fixed", 0.2 + 0.01 * i), ("adaptive", 0.5), ("oracle", 0.5))},
                       "regret": {"adaptive_of_oracle_damping_ratio": 0.9 + 0.01 * i, "fixed_of_oracle_damping_ratio": 0.5,
                                  "fixed_loss_recovered": 0.8}} for i in range(11)}  # fmt: skip
    runs = [Run(id=k, config=None, labels={}) for k in lives]
    s = fleet_summary(runs, lives)
    q = s["regret"]["adaptive_of_oracle_damping_ratio"]
    assert q["n"] == 11 and q["min"] == pytest.approx(0.9) and q["median"] == pytest.approx(0.95) and q["max"] == pytest.approx(1.0)
    assert s["life"]["fixed"]["damping_ratio_end"]["median"] == pytest.approx(0.25)


def test_a_folder_of_another_format_is_refused_by_name(oracle_life, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from ocm.cli import app
    from ocm.store.life import ResumeError

    out0, _, _ = oracle_life
    old = tmp_path / "old"
    shutil.copytree(out0, old)
    man = old / "manifest.json"
    man.write_text(man.read_text().replace('"ocm-life/4"', '"ocm-life/3"'))
    with pytest.raises(ResumeError, match=r"format 'ocm-life/3', expected 'ocm-life/4': the folder was written by another"):
        read_epochs(old)
    r = CliRunner().invoke(app, ["run", "--resume", str(old)])
    assert r.exit_code == 2 and "ocm-life/3" in r.output


def test_the_oracle_keeps_its_set_while_the_truth_is_within_the_threshold():
    from types import SimpleNamespace

    from ocm.jobs.life import OracleDesign, oracle_design

    cfg = tiny(epochs=2, modes=MODES)
    truth = cfg.plant
    model = ds.NominalPlant.from_plant(truth)
    prev = OracleDesign(off_set(ds.template_set(model, 0.001, 10)), model, designs=3)
    asked = []

    def design(nominal, ts, N, envelope):  # a stand-in for the setup's method: what it is asked for
        asked.append(nominal)
        return prev.parameter_set.model_copy(update={"id": "new"}), None

    su = SimpleNamespace(config=cfg, design=design, envelope="stand-in")
    for f in (0.92, 1.09):  # stiffness within the 10 % threshold, either way: the set is kept
        near = truth.model_copy(update={"stiffness_Nm_per_rad": truth.stiffness_Nm_per_rad * f})
        assert moved(model, ds.NominalPlant.from_plant(near)) <= cfg.aging.oracle_threshold
        assert oracle_design(su, near, prev) is prev
    assert asked == []
    far = truth.model_copy(update={"backlash_half_width_rad": truth.backlash_half_width_rad * 1.2})
    assert moved(model, ds.NominalPlant.from_plant(far)) == pytest.approx(0.2)
    new = oracle_design(su, far, prev)  # beyond it: a design for the truth (from scratch: prev is off)
    assert asked == [ds.NominalPlant.from_plant(far)]
    assert new.parameter_set.id == "new" and new.model == asked[0] and new.designs == 4
