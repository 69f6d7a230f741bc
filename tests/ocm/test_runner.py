"""The supervisor in the compiled loop: candidates validated, shadowed and switched bumplessly;
bad ones rejected; injected faults fall back within 20 ms, T_ctrl finite and in the envelope."""

import dataclasses

import numpy as np
import pytest

from cognitive import design as ds
from controller.params import Envelope
from ocm.evaluate.paper import paper_drive, paper_setup
from ocm.layers import FAULTS, Injection, ModelAnalysis, run_layers
from reflective import faults
from reflective.gate import Candidate, GateLimits
from reflective.monitor import MonitorConfig
from reflective.supervisor import Mode, Supervisor, SupervisorConfig

# the module's fixtures run lives, designs or user-plant compiles; the module on one xdist worker,
# so that they are built once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("runner")]

TS = 0.001


@pytest.fixture(scope="module")
def setup():
    plant, sensors, timing = paper_setup()
    N = sensors.w2_delay_samples
    p = ds.NominalPlant.from_plant(plant)
    env = Envelope(T_ctrl_max_Nm=100.0, rate_limit_Nm_per_s=2.0e4)
    ps = ds.design_convex(p, TS, N, zeta_ref=1.4, envelope=env).parameter_set
    alt = ds.design_convex(p, TS, N, zeta_ref=1.0, envelope=env).parameter_set
    sup = Supervisor(SupervisorConfig(limits=GateLimits(sample_time_s=TS, delay_samples=N, max_T_ctrl_Nm=100.0),
                                      min_dwell_ticks=1000), ModelAnalysis(p, plant, sensors, timing))  # fmt: skip
    mon = MonitorConfig(ts=TS, f0_hz=p.f0_hz, J1_kgm2=p.J1_kgm2)
    return plant, sensors, timing, ps, alt, sup, mon


def test_candidates_are_validated_shadowed_switched_and_bad_ones_rejected(setup):
    plant, sensors, timing, ps, alt, sup, mon = setup
    good = Candidate.from_parameter_set(alt)
    bad_gc1 = dataclasses.replace(good, id="bad-gc1", b=good.b[:3] + (good.b[3] + 0.5,))
    bad_loop = dataclasses.replace(good, id="bad-loop", b=tuple(10.0 * x for x in good.b))
    inj = (Injection(1.0, candidate=bad_gc1), Injection(1.5, candidate=bad_loop), Injection(3.0, candidate=good))
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=8.0), ps, sup, mon, inj)
    assert {"bad-gc1", "bad-loop"} <= r.rejected and alt.id in r.validated
    assert "bad-gc1" not in r.active_ids and "bad-loop" not in r.active_ids
    assert r.active_ids[-1] == alt.id and r.final_mode == Mode.NOMINAL
    path = [t.dst for t in r.transitions if t.candidate_id == alt.id or t.src == "CROSSFADE"]
    assert path == ["CANDIDATE_VALIDATION", "SHADOW", "CROSSFADE", "NOMINAL"]
    gate_msgs = [t.reason for t in r.transitions if t.reason.startswith("gate failed")]
    assert any("G_c(1)" in m for m in gate_msgs) and any("closed loop" in m for m in gate_msgs)
    Tc = r.signals["T_ctrl_Nm"]
    assert np.all(np.isfinite(Tc)) and np.max(np.abs(Tc)) <= 100.0
    # bumpless: T_ctrl never moves faster than the rate limit, switch included
    assert np.max(np.abs(np.diff(Tc))) <= 2.0e4 * TS * (1 + 1e-9)


def test_a_candidate_equal_to_the_active_set_passes_its_shadow_run(setup):
    """The shadow run replays the candidate's observer from the live one's state; a twin of the
    active set must see the same innovations. Started at the end of its first period and fed
    that period's signals, the replay was a period behind its state: with the slow observer of
    the dead-zone design the twin's innovation was 1.5 times the active set's and it failed."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    twin = Candidate.from_parameter_set(ps.model_copy(update={"id": "twin"}))
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=5.0), ps, sup, mon, (Injection(3.0, candidate=twin),))
    assert [t.dst for t in r.transitions] == ["CANDIDATE_VALIDATION", "SHADOW", "CROSSFADE", "NOMINAL"]
    assert r.active_ids[-1] == "twin"


def test_a_twin_passes_its_shadow_with_supervisor_periods_longer_than_the_shadow_time(setup):
    """Supervisor periods of 1 s against a 0.5 s shadow: the twin is compared over a period
    before the verdict and switched in (before: rejected, "innovation RMS nan", so an OCM with
    such periods never adapted: the demo's drift kept its first set)."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    twin = Candidate.from_parameter_set(ps.model_copy(update={"id": "twin"}))
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=8.0), ps, sup, mon, (Injection(2.0, candidate=twin),),
                   period_ticks=1000)  # fmt: skip
    assert [t.dst for t in r.transitions] == ["CANDIDATE_VALIDATION", "SHADOW", "CROSSFADE", "NOMINAL"], r.transitions
    assert r.active_ids[-1] == "twin" and "twin" not in r.rejected


DETECTABLE = ("w2_lost", "w2_nan", "w1_nan", "w1_glitch", "w1_stuck", "T_mot_nan")


@pytest.mark.parametrize("fault", DETECTABLE)
def test_faults_fall_back_within_20_ms_and_recover(setup, fault):
    plant, sensors, timing, ps, alt, sup, mon = setup
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=9.0), ps, sup, mon,
                       (Injection(6.0, fault=fault, duration_s=0.5),))  # fmt: skip
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    assert fb and fb[0].tick >= 6000, r.transitions  # no false fallback before the fault
    assert fb[0].tick - 6000 <= 20
    assert r.final_mode == Mode.NOMINAL  # recovered once the fault cleared
    Tc = r.signals["T_ctrl_Nm"]
    assert np.all(np.isfinite(Tc)) and np.max(np.abs(Tc)) <= 100.0


@pytest.mark.parametrize("fault", faults.INJECTABLE, ids=lambda f: f.name)
def test_every_injectable_fault_reaches_the_fallback_its_table_row_names(setup, fault):
    """Injected from 6 s for 1 s (a stuck T_mot is seen once the torque reference moves away
    from it: the drive's step at 6.5 s; a stuck w2 once w1 has slipped away from it): the monitor
    raises the row's detected fault, and the supervisor goes to off for a wrong observer input,
    to the last good set for a failing set if that is another one (here the first set is the
    only one: off too, then back to it)."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=9.0), ps, sup, mon,
                       (Injection(6.0, fault=fault.name, duration_s=1.0),))  # fmt: skip
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    assert fb and 6000 <= fb[0].tick <= 7000, r.transitions
    assert fb[0].reason == f"fault: {[fault.detected_as]}"
    assert fb[0].active_id == "off"
    assert r.final_mode == Mode.NOMINAL and r.active_ids[-1] == ps.id


def _scaled(ps, k, name):
    c = ps.controller
    return ps.model_copy(update={"id": name, "controller": c.model_copy(update={"num": tuple(k * x for x in c.num)})})


def test_a_set_that_destabilises_the_drive_train_is_switched_off_and_not_back(setup):
    """The first set of a fixed OCM designed on a model far from the vehicle (here the design's
    G_c ten times too strong: the gate refuses it as a candidate, but a first set is the
    engineer's) makes the loop chatter at the envelope's limit (31 Hz, T_ctrl +-100 Nm):
    set_unstable falls back to off within a second and a half of the first saturation, rejects
    the set, asks for a re-identification and stays off. The good set on the same drive raises
    no fault (test_faults_fall_back_within_20_ms_and_recover: no fallback before the fault)."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=9.0), _scaled(ps, 10.0, "wild"), sup, mon)
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    assert len(fb) == 1 and "set_unstable" in fb[0].reason and fb[0].active_id == "off", r.transitions
    Tc = r.signals["T_ctrl_Nm"]
    sat = np.abs(Tc) >= 100.0 - 1e-9
    assert np.flatnonzero(sat)[0] >= fb[0].tick - 1500 and np.mean(sat[fb[0].tick - 500 : fb[0].tick]) > 0.3
    assert "wild" in r.rejected and r.final_mode == Mode.NOMINAL and r.active_ids[-1] == "off"
    assert fb[0].tick in r.reidentification_requests  # (and one when the objectives degraded before)
    assert np.all(Tc[fb[0].tick + 100 :] == 0.0)  # faded out over 20 ticks, off ever after


@pytest.mark.parametrize("limit", [2.0, 5.0])
def test_a_damper_at_its_limit_for_seconds_is_not_a_set_that_does_not_suit(setup, limit):
    """The default set with an envelope of 2 or 5 Nm (a small authority for 110 Nm tip-ins and
    tip-outs through the backlash): it saturates in most ticks for a second after a tip-out
    and takes the oscillation down slowly; that is no set_unstable (it was, before the
    fault read the oscillation's decay from its peak since the last excitation) and the set
    stays in, damping."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    small = ps.model_copy(update={"id": "small", "envelope": ps.envelope.model_copy(update={"T_ctrl_max_Nm": limit})})
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=12.0), small, sup, mon)
    assert not [t for t in r.transitions if t.dst == "FALLBACK"], r.transitions
    Tc = r.signals["T_ctrl_Nm"]
    sat = np.abs(Tc) >= limit - 1e-9
    # at the limit in most of a second (more than set_unstable's share: 0.66 at 5 Nm, more at 2 Nm)
    assert np.convolve(sat, np.ones(1000) / 1000, mode="valid").max() >= 0.6
    assert r.active_ids[-1] == "small"


def test_a_set_that_pumps_the_mode_is_switched_off_before_its_observer_diverges(setup):
    """A sign-flipped G_c pumps the mode from the drive's own uneven pedal (no excitation the
    oscillation gain could be read against): oscillation_growth falls back to off at 0.45 s and
    rejects the set; before, only the observer's divergence (|T_gear_hat| > 1000 Nm) caught it,
    at 0.62 s and again after each return, eight times in 9 s."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=4.0), _scaled(ps, -1.0, "flipped"), sup, mon)
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    assert len(fb) == 1 and "oscillation_growth" in fb[0].reason and fb[0].tick <= 500, r.transitions
    assert "flipped" in r.rejected and r.active_ids[-1] == "off" and np.all(r.signals["T_ctrl_Nm"][fb[0].tick + 100 :] == 0.0)
    assert np.max(np.abs(r.signals["T_gear_hat_Nm"])) < 1000.0  # caught before the divergence bound


def test_a_set_whose_observer_diverges_again_after_its_return_is_switched_off(setup):
    """Two w1 glitches 1.8 s apart: the first makes the observer diverge (a set's failure: off,
    since no other set proved itself, then back once it cleared); the second, within the
    set's watch (rollback_window_ticks) after its return, rejects it: damping stays off."""
    plant, sensors, timing, ps, alt, sup, mon = setup
    inj = (Injection(3.0, fault="w1_glitch", duration_s=0.2), Injection(4.8, fault="w1_glitch", duration_s=0.2))
    r = run_layers(plant, sensors, timing, paper_drive(duration_s=9.0), ps, sup, mon, inj)
    fb = [t for t in r.transitions if t.dst == "FALLBACK"]
    back = [t for t in r.transitions if t.reason == "faults cleared"]
    assert len(fb) == 2 and all("observer_divergence" in t.reason for t in fb), r.transitions
    assert fb[0].tick < back[0].tick < fb[1].tick <= back[0].tick + sup.cfg.rollback_window_ticks
    assert "again within" in fb[1].reason and fb[1].tick in r.reidentification_requests and "again" not in fb[0].reason
    assert ps.id in r.rejected and r.active_ids[-1] == "off" and np.all(r.signals["T_ctrl_Nm"][fb[1].tick + 100 :] == 0.0)


def test_fault_kinds_are_named_and_bad_injections_refused():
    import typing

    from ocm.config import FaultKind

    assert set(DETECTABLE) <= set(FAULTS) and tuple(FAULTS) == faults.INJECTABLE_NAMES
    assert typing.get_args(FaultKind) == faults.INJECTABLE_NAMES  # the config takes what can be injected
    with pytest.raises(ValueError, match="fault must be one of"):
        Injection(1.0, fault="gremlins")
    with pytest.raises(ValueError, match="exactly one"):
        Injection(1.0)
