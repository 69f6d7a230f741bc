"""Sweeps and fleets: the expansion into runs (ids from the resolved config, draws from the
seed), bad paths and values named, and a fleet on dask.distributed giving the same bytes on
one worker and on two."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ocm.cli import app
from ocm.config import ConfigError, load_config, parse_config
from ocm.jobs.fleet import expand, get_path, run_fleet
from sim.config import StepsProfile

ROOT = Path(__file__).resolve().parents[2]


def _base(**extra) -> dict:
    return {"scenario": [{"name": "a", "duration_s": 2.0}], **extra}


def test_sweep_times_vehicles_with_ids_from_the_resolved_config():
    cfg = parse_config(_base(sweep={"plant.stiffness_Nm_per_rad": [120.0, 180.0], "sensors.w2_delay_samples": [5, 10]},
                             monte_carlo={"vehicles": 3, "parameters": {
                                 "plant.J2_kgm2": {"kind": "lognormal", "rel_std": 0.1},
                                 "plant.damping_Nms_per_rad": {"kind": "uniform", "low": 0.01, "high": 0.1,
                                                               "relative": False}}}))  # fmt: skip
    runs = expand(cfg)
    assert len(runs) == 12
    assert [r.id for r in runs] == [r.id for r in expand(cfg)]  # deterministic
    assert len({r.id for r in runs}) == 12
    for r in runs:
        assert r.config.sweep is None and r.config.monte_carlo is None
        assert r.config.plant.stiffness_Nm_per_rad == r.labels["sweep"]["plant.stiffness_Nm_per_rad"]
        assert 0.01 <= r.config.plant.damping_Nms_per_rad <= 0.1
    # vehicle i has the same seed and draws at every grid point, and differs from vehicle j
    by_vehicle = {}
    for r in runs:
        by_vehicle.setdefault(r.labels["vehicle"], set()).add((r.config.seed, r.config.plant.J2_kgm2))
    assert all(len(v) == 1 for v in by_vehicle.values())
    assert len({next(iter(v)) for v in by_vehicle.values()}) == 3
    # the ids depend on the resolved configs only: not on a JSON round trip or the order of the paths
    again = parse_config(json.loads(json.dumps(cfg.model_dump(mode="json"), sort_keys=True)))
    assert [r.id for r in expand(again)] == [r.id for r in runs]
    params = dict(reversed(list(cfg.monte_carlo.parameters.items())))
    flipped = cfg.model_copy(update={"monte_carlo": cfg.monte_carlo.model_copy(update={"parameters": params})})
    assert [r.id for r in expand(flipped)] == [r.id for r in runs]


def test_bad_sweeps_are_named():
    with pytest.raises(ConfigError, match="plant.stiffnes_Nm_per_rad"):
        expand(parse_config(_base(sweep={"plant.stiffnes_Nm_per_rad": [1.0]})))
    with pytest.raises(ConfigError, match="stiffness_Nm_per_rad"):  # the value the sweep sets is out of range
        expand(parse_config(_base(sweep={"plant.stiffness_Nm_per_rad": [100.0, -5.0]})))
    with pytest.raises(ConfigError, match="relative distribution needs a number"):
        expand(parse_config(_base(monte_carlo={"vehicles": 2, "parameters": {"plant.model": {"kind": "normal"}}})))
    with pytest.raises(ConfigError, match="at least one value"):
        parse_config(_base(sweep={"plant.J1_kgm2": []}))
    with pytest.raises(ConfigError, match="identical runs"):
        expand(parse_config(_base(sweep={"plant.J1_kgm2": [0.1, 0.1]})))
    assert get_path({"a": [{"b": 3}]}, "a.0.b") == 3


def test_a_fleets_clock_is_checked_on_every_vehicle_and_said_once():
    """A fleet on 4 ms ticks: every vehicle's torque loop integrated 1.5 % off is one warning for
    the fleet (not one per vehicle); a vehicle whose drawn torque loop RK4 makes grow is a config
    error naming the vehicle and the substeps that fix it."""
    import warnings

    from sim.plant import IntegrationAccuracyWarning

    doc = _base(timing={"sample_time_s": 0.004},
                monte_carlo={"vehicles": 6, "parameters": {"plant.J2_kgm2": {"kind": "lognormal", "rel_std": 0.1}}})  # fmt: skip
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        cfg = parse_config(doc)  # the base config's own warning
        runs = expand(cfg)
    msgs = [str(w.message) for w in said if issubclass(w.category, IntegrationAccuracyWarning)]
    assert len(runs) == 6 and len(msgs) == 2
    assert msgs[1].startswith("6 of the 6 runs' drive trains are integrated inaccurately, the first (vehicle 0): [plant]: "
                              "sample_time_s = 0.004 s with rk4_substeps = 1 integrates the torque loop's 40.0 Hz mode")  # fmt: skip
    wild = _base(timing={"sample_time_s": 0.004}, plant={"motor": {"bandwidth_hz": 60.0}},
                 monte_carlo={"vehicles": 8, "parameters": {"plant.motor.bandwidth_hz": {"kind": "uniform", "low": 40.0,
                                                                                          "high": 200.0, "relative": False}}})  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IntegrationAccuracyWarning)
        with pytest.raises(ConfigError, match=r"vehicle \d+ is not a valid configuration:\n.*integrates the plant unstably "
                                              r"\(RK4 makes the torque loop's 1\d\d\.\d Hz mode grow.*rk4_substeps = \d"):  # fmt: skip
            expand(parse_config(wild))


def test_cli_rejects_a_bad_sweep_with_exit_2(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[sweep]\n"plant.nonsense" = [1.0, 2.0]\n')
    r = CliRunner().invoke(app, ["run", str(p), "--out", str(tmp_path / "o"), "--quiet"])
    assert r.exit_code == 2 and "plant.nonsense" in r.output


def _tiny_fleet():
    cfg = load_config(ROOT / "examples" / "fleet.toml")
    sc = cfg.scenario[0].model_copy(update={"duration_s": 3.0, "driver": StepsProfile(
        points=[(0.0, 0.0), (0.5, 60.0), (1.5, -30.0), (2.2, 40.0)], ramp_s=0.04)})  # fmt: skip
    return cfg.model_copy(update={"identification": None, "scenario": [sc],
                                  "aging": cfg.aging.model_copy(update={"epochs": 2, "modes": ["off", "fixed"]}),
                                  "monte_carlo": cfg.monte_carlo.model_copy(update={"vehicles": 2})})  # fmt: skip


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    """The tiny fleet on one local worker (with its figures and report), the reference of both
    tests below (they share an xdist group, so that one worker runs it once), and whether the
    environment was the same after it."""
    import os

    tmp = tmp_path_factory.mktemp("fleet")
    environ = dict(os.environ)
    res = run_fleet(_tiny_fleet(), tmp / "w1", workers=1)
    return tmp, res, dict(os.environ) == environ


@pytest.mark.slow
@pytest.mark.xdist_group("fleet")
def test_fleet_gives_the_same_bytes_on_one_worker_and_on_two(one_worker):
    import os

    tmp_path, r1, env_kept = one_worker
    cfg = _tiny_fleet()
    environ = dict(os.environ)
    r2 = run_fleet(cfg, tmp_path / "w2", workers=2)
    # dask's nanny sets OPENBLAS_NUM_THREADS=1 and more here for its workers: not left behind
    assert env_kept and dict(os.environ) == environ
    assert [r.id for r in r1.runs] == [r.id for r in r2.runs]
    for r in r1.runs:
        a = sorted((tmp_path / "w1" / "runs" / r.id / "epochs").glob("*.parquet"))
        b = sorted((tmp_path / "w2" / "runs" / r.id / "epochs").glob("*.parquet"))
        assert len(a) == 2 and [x.read_bytes() for x in a] == [x.read_bytes() for x in b]
    s1, s2 = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("w1", "w2"))
    for s in (s1, s2):
        s.pop("wall_s"), s.pop("run_wall_s_total")
    assert s1 == s2 and s1["runs"] == 2
    assert s1["life"]["fixed"]["peak_reduction_start_db"]["median"] > 10.0
    assert (tmp_path / "w1" / "report.html").is_file() and (tmp_path / "w1" / "figures" / "fleet.png").is_file()
    fleet = json.loads((tmp_path / "w1" / "fleet.json").read_text())
    assert [f["vehicle"] for f in fleet] == [0, 1]
    from ocm.report import write_report

    (tmp_path / "w1" / "report.html").unlink()
    assert "Fleet" in write_report(tmp_path / "w1").read_text()  # ocm report DIR on a fleet


@pytest.mark.slow
@pytest.mark.xdist_group("fleet")
def test_fleet_on_a_scheduler_address_and_resumed(tmp_path, one_worker):
    """The same code on a scheduler given by address (a cluster started here, as a real one
    would be), and --resume: complete runs are kept, a lost run is done again, the same bytes
    (as the fleet on one local worker)."""
    import shutil

    from distributed import LocalCluster

    cfg = _tiny_fleet()
    local, ref, _ = one_worker
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        r = run_fleet(cfg, tmp_path / "remote", scheduler=cluster.scheduler_address, figures=False)
        assert [x.id for x in r.runs] == [x.id for x in ref.runs]
        lost = r.runs[1].id
        shutil.rmtree(tmp_path / "remote" / "runs" / lost)
        again = run_fleet(cfg, tmp_path / "remote", scheduler=cluster.scheduler_address, resume=True, figures=False)
    for x in ref.runs:
        a = sorted((local / "w1" / "runs" / x.id / "epochs").glob("*.parquet"))
        b = sorted((tmp_path / "remote" / "runs" / x.id / "epochs").glob("*.parquet"))
        assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]

    def steady(summaries):  # the wall clock of a run (its *_this_session timings) is the one thing that may differ
        return {k: {n: v for n, v in d.items() if not n.endswith("_this_session")} for k, d in summaries.items()}

    assert steady(again.summaries) == steady(r.summaries)
    with pytest.raises(Exception, match="--resume"):
        run_fleet(cfg, tmp_path / "remote", workers=1)  # a non-empty folder without --overwrite or --resume
