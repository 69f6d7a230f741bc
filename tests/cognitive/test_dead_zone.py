"""The dead-zone condition (cognitive.design.dead_zone): the loop for every stiffness the
backlash leaves, computed right (batched poles = the loop's own eigenvalues, the plant swap =
a fresh open loop), met by the default design, broken by the design that does not look at it,
and refused by the OCM (damping off) where no design meets it."""

import math

import numpy as np
import pytest

from cognitive import design as ds
from cognitive import linear as lin
from cognitive.design.dead_zone import KAPPAS, MIN_DAMPING, DeadZoneCheck, band, reference_damper
from tests.conftest import two_mass

TS, N = 0.001, 10


def _paper(f0=7.0):
    """The paper's drive (the vehicle lumped into J2), its first mode moved to ``f0``."""
    from ocm.evaluate.paper import paper_setup

    p = ds.NominalPlant.from_plant(paper_setup()[0])
    return p.scaled(C=(f0 / p.f0_hz) ** 2)


def test_the_plant_swap_gives_the_open_loop_of_that_plant():
    p = _paper()
    ps = ds.with_parts(ds.template_set(p, TS, N), L=ds.default_kalman_gains(p, TS, N))
    base = lin.open_loop(p.linear(TS), ps)
    for q in (p.scaled(C=0.05), p.scaled(J2=1.3, C=0.7), p.scaled(C=2.0)):
        a, b = lin.with_plant(base, q.linear(TS)), lin.open_loop(q.linear(TS), ps)
        for x, y in ((a.A, b.A), (a.B, b.B), (a.C, b.C), (a.E, b.E)):
            assert np.array_equal(x, y)
        assert a.f0_hz == b.f0_hz


@pytest.mark.parametrize("frames", [1, 10])
def test_batched_poles_are_the_closed_loops_eigenvalues_and_the_figures_follow(frames):
    """Also for an observer designed for frames every 10 ticks: the batched poles are the
    lifted poles of each loop (cognitive.linear.loop_poles)."""
    p = _paper()
    L = ds.default_kalman_gains(p, TS, N, frame_period_samples=frames)
    ps = ds.with_parts(ds.template_set(p, TS, N, frames=frames), L=L)
    c = reference_damper(p, TS, 0.3)
    chk = DeadZoneCheck(ps, ds.with_corners(p))
    lo, hi = band(p.f0_hz, TS)
    radius, zmin = [], []
    for j, loops in enumerate(chk.loops):
        batched = chk._poles(c, j)
        r_j, z_j = 0.0, 1.0
        for k, ol in enumerate(loops):
            z = lin.loop_poles(ol, c)
            # (the delay lines' poles at 0 are defective: rounding moves them by 1e-4 either way,
            # and a frame period's P-th root lifts that rounding to ~0.2)
            big = lambda x: np.sort_complex(x[np.abs(x) > (0.05 if frames == 1 else 0.5)])  # noqa: E731
            assert np.allclose(big(batched[k]), big(z), atol=1e-9)
            r_j = max(r_j, lin.stability_radius(z))
            b = ds.band_poles(z, TS, lo, hi)
            z_j = min(z_j, float(np.min(lin.damping_ratio(b, TS)))) if b.size else z_j
        radius.append(r_j)
        zmin.append(z_j)
    res = chk(c)
    assert np.allclose(res.radius, radius, rtol=0, atol=1e-12) and np.allclose(res.min_damping, zmin, atol=1e-9)
    assert res.met == (max(radius) < 1.0 and min(zmin) >= MIN_DAMPING) == chk.holds(c)


@pytest.mark.parametrize("frames, load", [(1, False), (10, False), (1, True)])
def test_the_check_without_the_estimate_ring_gives_the_full_loops_figures(frames, load, monkeypatch):
    """DeadZoneCheck drops the observer's ring of past w2 estimates (ring_reduction: it enters
    only against the plant-side delay line, so in d = m - r it drives nothing): the order is
    8 + N (+1 with a load estimate) instead of 8 + 2N, and radius, damping and worst kappa are
    the full loops' (to rounding; the full loop's own defective zero poles aside). Where the
    rings do not cancel exactly (a perturbed map) or there is no delay, no reduction."""
    import cognitive.design.dead_zone as dz

    p = _paper()
    if load:
        L = next(x for x in ds.kalman_observer_candidates(p, TS, N, 0.05, 0.5 / math.sqrt(12.0)) if x.shape[0] == 4)
    else:
        L = ds.default_kalman_gains(p, TS, N, frame_period_samples=frames)
    ps = ds.with_parts(ds.template_set(p, TS, N, frames=frames), L=L)
    assert lin.has_load_estimate(ps) == load
    c = reference_damper(p, TS, 0.3)
    reduced = DeadZoneCheck(ps, ds.with_corners(p))
    assert reduced._B[0].shape[-1] == 8 + N + load
    with monkeypatch.context() as mp:
        mp.setattr(dz, "ring_reduction", lambda *a, **k: None)
        full = DeadZoneCheck(ps, ds.with_corners(p))
    assert full._B[0].shape[-1] == 8 + 2 * N + load
    a, b = reduced(c), full(c)
    assert np.allclose(a.radius, b.radius, rtol=0, atol=1e-12) and np.allclose(a.min_damping, b.min_damping, rtol=0, atol=1e-10)
    assert a.worst_kappa == b.worst_kappa and a.met == b.met
    # the guard: rings that do not cancel (an observer row reading the estimate ring on its own)
    bad = [tuple(M.copy() for M in maps) for maps in full._A]
    m, r = lin.delay_rings(N, load)
    bad[0][0][..., m[-1] + 1, r[0]] += 1e-3  # the first observer state reads the ring's first entry
    assert dz.ring_reduction(bad, full._B, full.C, N, load) is None
    assert dz.ring_reduction(full._A, full._B, full.C, 0, load) is None


def test_band_and_kappa_grid():
    assert band(7.0, TS) == (1.0, 40.0) and band(30.0, TS) == (1.0, 60.0) and band(300.0, TS) == (1.0, 400.0)
    assert KAPPAS[0] == pytest.approx(0.02) and KAPPAS[-1] == 1.0
    p = _paper()
    with pytest.raises(ValueError, match="end at 1"):
        DeadZoneCheck(ds.template_set(p, TS, N), {"n": p}, np.array([0.1, 0.5]))


@pytest.mark.slow
def test_the_default_design_meets_it_and_the_blind_one_breaks_it():
    """The paper drive: the default convex design holds the condition; the same design without
    it (the default Kalman gains) has a slow mode of the softened shaft outside the unit circle
    (benchmarks/dead_zone.py: |z| 1.0004 at kappa <= 0.1), which its report says."""
    p = _paper()
    good = ds.design_convex(p, TS, N)
    blind = ds.design_convex(p, TS, N, dead_zone=False)
    assert good.report.dead_zone["met"] and min(good.report.dead_zone["min_damping"]) >= MIN_DAMPING
    assert max(good.report.dead_zone["radius"]) < 1.0
    assert not blind.report.dead_zone["met"] and max(blind.report.dead_zone["radius"]) > 1.0
    assert min(blind.report.dead_zone["worst_kappa"]) <= 0.15
    # what the report says is what the check computes
    chk = DeadZoneCheck(good.parameter_set, ds.with_corners(p))
    assert chk(good.parameter_set.controller).as_dict() == good.report.dead_zone
    assert good.report.modulus_margin[0] >= 0.5 - 0.005 and good.report.drive_train_damping[0] >= 0.5
    # a deadband on the quantised w2 adds its sector: the same plants with the w2 gains scaled
    from cognitive.design.dead_zone import w2_gain_scaled

    ps, plants = good.parameter_set, ds.with_corners(p)
    obs = ps.observer.model_copy(update={"w2_deadband_rad_s": 0.25, "w2_deadband_depth": 1.0})
    deaf = ps.model_copy(update={"observer": obs})
    res = DeadZoneCheck(deaf, plants)(ps.controller)
    assert res.plants == tuple(plants) + tuple(f"{n} w2 x{g:g}" for g in (0.5, 0.0) for n in plants)
    assert list(res.radius[:5]) == good.report.dead_zone["radius"]  # the plants themselves as before
    alone = DeadZoneCheck(w2_gain_scaled(ps, 0.0), plants)(ps.controller)
    assert res.radius[10:] == alone.radius and res.min_damping[10:] == alone.min_damping
    assert not res.met and max(alone.radius) > 1.0  # without w2 correction the softened shaft runs away
    half, r = ds.w2_deadband_set(ps, 0.5, plants)  # the depth the condition allows: half
    assert (half.observer.w2_deadband_rad_s, half.observer.w2_deadband_depth) == (0.25, 0.5) and r.met
    assert ds.design_report(half, plants).dead_zone["plants"][-1] == "corner3 w2 x0.5"
    with pytest.raises(ValueError, match="quantum"):
        ds.w2_deadband_set(ps, 0.0, plants)


@pytest.mark.slow
def test_the_w2_deadband_lets_a_framed_stiff_drive_settle():
    """A 20 Hz drive whose wheel speed (quantised to 0.5 rad/s) arrives in 10 ms frames: the
    default design damps the tip-in's ring but the quantised speed's sawtooth, aliased onto the
    mode, keeps the shaft oscillating, so the clean tip-in never settles in its probe; with the
    deadband the condition allows (half depth) it settles within a quarter second, the band's
    reduction kept (benchmarks/results: 3.4 s against 0.24 s)."""
    import warnings

    from controller.params import Envelope
    from ocm.evaluate.paper import paper_setup, tip_in_drive, tip_in_residual, with_and_without
    from sim.plant import effective_J2, first_mode_hz

    plant0, sensors0, timing = paper_setup()
    plant = plant0.model_copy(update={"stiffness_Nm_per_rad": plant0.stiffness_Nm_per_rad * (20.0 / first_mode_hz(plant0)) ** 2})
    sensors = sensors0.model_copy(update={"w2_frame_period_samples": 10})
    nom = ds.NominalPlant.from_plant(plant)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ds.DampingInfeasibleWarning)
        lin_ps = ds.design_convex(nom, TS, N, envelope=Envelope(T_ctrl_max_Nm=100.0), frame_period_samples=10).parameter_set
    db_ps, res = ds.w2_deadband_set(lin_ps, sensors.w2_quantisation_rad_s, ds.with_corners(nom))
    assert res.met and db_ps.observer.w2_deadband_depth == 0.5
    k, left = {}, {}
    for name, ps in (("linear", lin_ps), ("deadband", db_ps)):
        _, on, k[name] = with_and_without(plant, sensors, timing, tip_in_drive(), ps, f0_hz=20.0)
        left[name] = tip_in_residual(on, TS, 20.0, (plant.J1_kgm2, effective_J2(plant)))
    assert k["linear"]["settling_time_s"] > 3.0 and k["deadband"]["settling_time_s"] < 0.4
    assert left["deadband"] < 0.5 * left["linear"]
    assert k["deadband"]["peak_reduction_db"] >= k["linear"]["peak_reduction_db"] - 1.0


@pytest.mark.slow
def test_a_drive_no_design_can_damp_safely_is_said_so_and_left_undamped(tmp_path):
    """A 50 Hz drive behind the 40 Hz torque loop and a 10 ms CAN delay: no design holds the
    condition. `ocm design` writes the set and says so (in its document and on stderr, exit 0:
    not a bad input); the design warns and notes it, and the OCM starts and stays with damping
    off (T_ctrl = 0) rather than add oscillation at the backlash."""
    import json

    from typer.testing import CliRunner

    import ocm
    from ocm.cli import app
    from ocm.config import parse_config

    plant = two_mass(50.0, 0.1, 0.35, damping_Nms_per_rad=0.05, backlash_half_width_rad=0.02)
    (tmp_path / "stiff.toml").write_text(
        "[plant]\n" + "".join(f"{k} = {getattr(plant, k)!r}\n" for k in ("J1_kgm2", "J2_kgm2", "stiffness_Nm_per_rad",
                                                                         "damping_Nms_per_rad", "backlash_half_width_rad"))
        + f"[sensors]\nw2_delay_samples = {N}\n[[scenario]]\nname = \"tip\"\nduration_s = 1.0\n")  # fmt: skip
    r = CliRunner().invoke(app, ["design", str(tmp_path / "stiff.toml"), "--out", str(tmp_path / "set.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output[: r.output.rindex("}") + 1])
    assert doc["dead_zone"]["met"] is False and "dead-zone condition" in doc["warning"]
    assert "warning: the set does not hold the dead-zone condition" in r.output
    assert (tmp_path / "set.json").is_file()
    cfg = parse_config({"plant": plant.model_dump(mode="json"), "sensors": {"w2_delay_samples": N},
                        "ocm": {"mode": "fixed"}, "scenario": [{"name": "tip", "duration_s": 1.0}]})  # fmt: skip
    # (no other test designs this plant: a first design kept from one in this process would not warn)
    with pytest.warns(ds.DampingInfeasibleWarning, match="dead-zone condition"):
        res = ocm.run(cfg, tmp_path / "out")
    assert "dead-zone condition" in res.summary["damping_off"]
    assert res.summary["initial_set"] == "off"
    assert any("dead-zone condition" in n for n in res.summary["design_report"]["notes"])
    assert res.summary["design_report"]["dead_zone"]["met"] is False
    assert np.all(res.scenarios["tip"].signals["T_ctrl_Nm"] == 0.0)
    assert math.isfinite(res.summary["design_report"]["dead_zone"]["radius"][0])
    from ocm.report.text import life_table, summary_table

    assert f"damping off: {res.summary['damping_off']}" in summary_table(res.summary).splitlines()
    # a life of the same drive train says it too (the first design kept from the run above)
    from ocm.jobs.life import run_life

    life_cfg = cfg.model_copy(update={"aging": parse_config({"plant": plant.model_dump(mode="json"), "aging": {
        "epochs": 1, "modes": ["off", "fixed"]}, "scenario": [{"name": "tip", "duration_s": 1.0}]}).aging})  # fmt: skip
    life = run_life(life_cfg, tmp_path / "life", figures=False)
    assert "dead-zone condition" in life.summary["damping_off"]
    assert life_table(life.summary).splitlines()[-1] == f"damping off: {life.summary['damping_off']}"


def test_the_command_line_says_a_warning_by_its_message(monkeypatch):
    """`ocm` prints a warning (a design that cannot damp safely) as one line with its message,
    not as the library's source line that raised it."""
    import sys
    import warnings

    from ocm import cli

    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # restored after the test
    monkeypatch.setattr(sys, "argv", ["ocm", "--help"])
    with pytest.raises(SystemExit):
        cli.main()
    line = warnings.formatwarning(ds.DampingInfeasibleWarning("no design holds it"), ds.DampingInfeasibleWarning,
                                  "/x/cognitive/blas.py", 56, "return fn(*args, **kwargs)")  # fmt: skip
    assert line == "warning: no design holds it\n"


@pytest.mark.slow
def test_ocm_design_with_frames_designs_for_them(tmp_path):
    """`ocm design` of a drive whose wheel speed arrives every 10 ms: the set's observer is for
    those frames (it corrects at their arrivals), holds the dead-zone condition judged on the
    loop over a frame period, and the report says so."""
    import json

    from typer.testing import CliRunner

    from controller.params import ParameterSet
    from ocm.cli import app

    plant = two_mass(7.0, 0.1, 0.35, damping_Nms_per_rad=0.05, backlash_half_width_rad=0.02)
    (tmp_path / "framed.toml").write_text(
        "[plant]\n" + "".join(f"{k} = {getattr(plant, k)!r}\n" for k in ("J1_kgm2", "J2_kgm2", "stiffness_Nm_per_rad",
                                                                         "damping_Nms_per_rad", "backlash_half_width_rad"))
        + f"[sensors]\nw2_delay_samples = {N}\nw2_frame_period_samples = 10\n"
        + "[[scenario]]\nname = \"tip\"\nduration_s = 1.0\n")  # fmt: skip
    r = CliRunner().invoke(app, ["design", str(tmp_path / "framed.toml"), "--out", str(tmp_path / "set.json"), "--no-w2-deadband"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output[: r.output.rindex("}") + 1])
    ps = ParameterSet.model_validate_json((tmp_path / "set.json").read_text())
    assert ps.observer.w2_frame_period_samples == 10 and ps.id == doc["parameter_set"] and ps.observer.w2_deadband_depth == 0.0
    assert doc["dead_zone"]["met"] is True and "warning" not in doc
    chk = DeadZoneCheck(ps, ds.with_corners(ds.NominalPlant.from_plant(plant)))
    assert chk.frames == 10 and chk(ps.controller).met
    # with the deadband of half the quantum (0.5 rad/s by default), as deep as the condition allows
    r = CliRunner().invoke(app, ["design", str(tmp_path / "framed.toml"), "--out", str(tmp_path / "db.json"), "--w2-deadband"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output[: r.output.rindex("}") + 1])
    db = ParameterSet.model_validate_json((tmp_path / "db.json").read_text())
    assert doc["w2_deadband"] == {"rad_s": 0.25, "depth": db.observer.w2_deadband_depth} and db.observer.w2_deadband_depth > 0
    assert db.id == doc["parameter_set"] != ps.id and "w2 deadband 0.25 rad/s" in db.provenance
    # the default ([ocm] w2_deadband unset, a quantum in [sensors]): the same set
    r = CliRunner().invoke(app, ["design", str(tmp_path / "framed.toml"), "--out", str(tmp_path / "default.json")])
    assert r.exit_code == 0 and json.loads(r.output[: r.output.rindex("}") + 1])["parameter_set"] == db.id, r.output
    assert doc["dead_zone"]["met"] is True and DeadZoneCheck(db, ds.with_corners(ds.NominalPlant.from_plant(plant)))(
        db.controller).met  # fmt: skip
    (tmp_path / "exact.toml").write_text((tmp_path / "framed.toml").read_text().replace(
        "[sensors]\n", "[sensors]\nw2_quantisation_rad_s = 0.0\n"))  # fmt: skip
    r = CliRunner().invoke(app, ["design", str(tmp_path / "exact.toml"), "--out", str(tmp_path / "no.json"), "--w2-deadband"])
    assert r.exit_code == 2 and "w2_quantisation_rad_s is 0" in r.output and not (tmp_path / "no.json").exists()


@pytest.mark.slow
def test_the_ocm_with_w2_deadband_designs_every_set_with_it(tmp_path):
    """``[ocm] w2_deadband = true`` on the 20 Hz drive with 10 ms frames: the first design
    carries the deadband the condition allows (half the 0.5 rad/s quantum, half depth), the
    clean tip-in at the end settles (the linear set's does not: the test above), and a life's
    oracle designs with it too. Without a quantum it is a config error (exit 2 from the CLI)."""
    import ocm
    from ocm.config import ConfigError, parse_config
    from ocm.evaluate.paper import paper_setup
    from ocm.jobs.life import run_life
    from sim.plant import first_mode_hz

    plant0 = paper_setup()[0]
    plant = plant0.model_copy(update={"stiffness_Nm_per_rad": plant0.stiffness_Nm_per_rad * (20.0 / first_mode_hz(plant0)) ** 2})
    doc = {"plant": plant.model_dump(mode="json"), "sensors": {"w2_delay_samples": N, "w2_frame_period_samples": 10},
           "ocm": {"mode": "fixed", "w2_deadband": True},
           "scenario": [{"name": "tip", "duration_s": 2.0, "driver": {"kind": "steps", "points": [[0.0, 0.0], [0.5, 60.0]]}}]}  # fmt: skip
    res = ocm.run(parse_config(doc), tmp_path / "run")
    from controller.params import ParameterSet

    ps = ParameterSet.model_validate_json((tmp_path / "run" / "paramsets" / f"{res.summary['initial_set']}.json").read_text())
    assert (ps.observer.w2_deadband_rad_s, ps.observer.w2_deadband_depth) == (0.25, 0.5)
    assert "w2 x0.5" in res.summary["design_report"]["dead_zone"]["plants"][-1]
    truth = res.summary["scenarios"]["tip"]["final_truth"]
    assert truth["tip_in_settled"] is True and truth["tip_in_settling_time_s"] < 0.4
    life = run_life(parse_config(doc | {"aging": {"epochs": 1, "modes": ["oracle"]}}), tmp_path / "life", figures=False)
    from ocm.store.life import read_epochs

    oracle_id = str(read_epochs(tmp_path / "life")["active_set"][0])
    assert oracle_id != "off" and life.summary["modes"]["oracle"]["oracle_designs"] == 1
    from ocm.jobs.life import _ORACLE_DESIGNS  # the oracle's designs of this process, by what they depend on

    oracle = next(p for p in _ORACLE_DESIGNS.values() if p.id == oracle_id)
    assert oracle.observer.w2_deadband_depth == 0.5 and oracle.observer.w2_deadband_rad_s == 0.25
    with pytest.raises(ConfigError, match="w2_quantisation_rad_s is 0"):
        ocm.run(parse_config(doc | {"sensors": doc["sensors"] | {"w2_quantisation_rad_s": 0.0}}), tmp_path / "bad")
