"""The OCM's cognitive choices: which re-design is proposed, and the identified model keeps
the vehicle data it was identified with."""

import math

import numpy as np
import pytest

from controller.params import Envelope
from cognitive.design import NominalPlant
from ocm.layers.cognitive import Reidentify, identified_plant, rise_time
from ocm.evaluate.paper import paper_setup


def _opt(settle, margin=0.55, cross=0.1, stat=1e-4, rise=0.2):
    return {"modulus_margin": margin, "damping_ratio": 0.6, "tip_in_settling_time_s": settle, "crossing_growth": cross,
            "stationary_torque_change": stat, "rise_time_s": rise}  # fmt: skip


@pytest.fixture(scope="module")
def cog():
    plant, sensors, timing = paper_setup()
    return Reidentify(plant, sensors, timing, design=None, envelope=Envelope())


def test_a_healthy_active_set_stays_unless_an_option_is_clearly_better(cog):
    assert cog.choose({"design": _opt(0.30), "active": _opt(0.31)}) == "active"  # 3 %: not enough
    assert cog.choose({"design": _opt(0.20), "active": _opt(0.31)}) == "design"
    # better settling bought with a slower response or more oscillation at zero crossings: no
    assert cog.choose({"design": _opt(0.20, rise=0.5), "active": _opt(0.31)}) == "active"
    assert cog.choose({"design": _opt(0.20, cross=0.3), "active": _opt(0.31)}) == "active"
    # more oscillation at zero crossings in proportion to a faster settling: yes (twice as fast,
    # 0.341 against 0.29: a re-design after a damper tore), beyond it no
    assert cog.choose({"design": _opt(0.288, cross=0.341), "active": _opt(0.564, cross=0.29)}) == "design"
    assert cog.choose({"design": _opt(0.288, cross=0.75), "active": _opt(0.564, cross=0.29)}) == "active"
    # nor with a slow tail (stationary torque change beyond 0.1 % and 1.5 x the active's)
    assert cog.choose({"design": _opt(0.20, stat=5e-3), "active": _opt(0.31)}) == "active"
    # below the margin: never
    assert cog.choose({"design": _opt(0.10, margin=0.4), "active": _opt(0.31)}) == "active"


def test_on_a_moved_model_the_active_set_re_based_on_it_replaces_it_where_it_is_no_worse(cog):
    """The identified model moved (the job's change >= min_change): the re-design from the
    active set, on that model, replaces the active set without the 10 % improvement a fresh
    design needs, where it qualifies and settles no slower; not otherwise."""
    opts = {"from_active": _opt(0.30), "active": _opt(0.31)}
    assert cog.choose(opts) == "active" and cog.choose(opts, moved=True) == "from_active"
    assert cog.choose({"design": _opt(0.30), "active": _opt(0.31)}, moved=True) == "active"  # a fresh design: 10 %
    assert cog.choose({"from_active": _opt(0.32), "active": _opt(0.31)}, moved=True) == "active"  # slower
    assert cog.choose({"from_active": _opt(0.30, cross=0.3), "active": _opt(0.31)}, moved=True) == "active"
    # the best by 10 % still wins over the re-based set
    assert cog.choose({"design": _opt(0.20), "from_active": _opt(0.30), "active": _opt(0.31)}, moved=True) == "design"


def test_on_a_moved_model_a_fresh_design_is_asked_for_only_when_the_active_set_would_stay():
    """choose_or_design: the fresh design (seconds) only where the choice among the local
    re-design and the active set keeps the active set on a moved model; taken where it beats
    the active set by 10 %."""
    plant, sensors, timing = paper_setup()

    class Counted(Reidentify):
        calls = 0

        def _add_design(self, options, scores, nominal, model):
            Counted.calls += 1
            options["design"], scores["design"] = ("ps-fresh", None), _opt(self.fresh)

    cog = Counted(plant, sensors, timing, design=None, envelope=Envelope())
    nominal = NominalPlant.from_plant(plant)
    cog.fresh = 0.2
    opts = lambda: {"from_active": None, "active": None}  # noqa: E731
    assert cog.choose_or_design(opts(), {"from_active": _opt(0.30), "active": _opt(0.31)}, nominal, plant, moved=True)[0] \
        == "from_active" and Counted.calls == 0  # the re-based set does: no fresh design  # fmt: skip
    name, scores = cog.choose_or_design(opts(), {"from_active": _opt(0.40), "active": _opt(0.31)}, nominal, plant, moved=True)
    assert (name, Counted.calls, list(scores)) == ("design", 1, ["design", "from_active", "active"])
    cog.fresh = 0.30  # 3 % faster only: the active set stays
    assert cog.choose_or_design(opts(), {"from_active": _opt(0.40), "active": _opt(0.31)}, nominal, plant, moved=True)[0] \
        == "active" and Counted.calls == 2  # fmt: skip
    assert cog.choose_or_design(opts(), {"from_active": _opt(0.40), "active": _opt(0.31)}, nominal, plant, moved=False)[0] \
        == "active" and Counted.calls == 2  # not moved: nothing asked  # fmt: skip


def test_an_active_set_out_of_its_margin_is_replaced_even_by_a_slower_one(cog):
    sick = _opt(1.3, margin=0.43, rise=0.25, stat=5e-3)
    assert cog.choose({"design": _opt(0.4, rise=0.8, stat=2e-3), "from_active": _opt(0.34, rise=0.9, stat=4e-3),
                       "active": sick}) == "from_active"  # fmt: skip
    assert cog.choose({"design": _opt(0.4, margin=0.3), "active": sick}) is None  # nothing holds the margin
    assert cog.choose({"design": _opt(math.nan), "active": _opt(0.3)}) == "active"  # unknown is not better


def test_rise_time():
    import numpy as np

    t = np.arange(3000) * 0.001
    T = np.where(t < 0.5, 0.0, 60.0 * (1 - np.exp(-(t - 0.5) / 0.1)))
    assert rise_time(T, 0.5, 0.001) == pytest.approx(0.1 * math.log(10), abs=2e-3)


def test_identified_plant_keeps_the_vehicle():
    plant, _, _ = paper_setup()
    eff = NominalPlant.from_plant(plant).J2_kgm2
    m = identified_plant(plant, {"J2_kgm2": eff * 1.1, "stiffness_Nm_per_rad": 90.0, "backlash_half_width_rad": 0.03})
    assert m.load == plant.load and NominalPlant.from_plant(m).J2_kgm2 == pytest.approx(eff * 1.1)
    assert m.stiffness_Nm_per_rad == 90.0 and m.backlash_half_width_rad == 0.03
    # an inertia below the vehicle's own contradicts the vehicle data: the load-free model, J2 as estimated
    low = identified_plant(plant, {"J2_kgm2": 0.5 * (eff - plant.J2_kgm2)})
    assert low.load.kind == "coefficients" and low.J2_kgm2 == pytest.approx(0.5 * (eff - plant.J2_kgm2))


@pytest.mark.slow
def test_a_vehicle_drive_continues_where_the_last_left_the_layers():
    """run_layers(start=end): the supervisor's clock runs on, the monitor keeps its baselines,
    a set switched to stays active in the next drive, and a cross-fade under way at the end of
    a drive is complete when the next starts."""

    import dataclasses

    import numpy as np

    from ocm.config import parse_config
    from ocm.jobs.setup import setup
    from ocm.layers.records import Injection
    from reflective.supervisor import Mode

    cfg = parse_config({"plant": {"stiffness_Nm_per_rad": 183.08, "load": {"kind": "road"}}, "ocm": {"mode": "fixed"},
                        "scenario": [{"name": "d", "duration_s": 12.0, "driver": {"kind": "steps", "ramp_s": 0.04,
                                      "points": [[0.0, 0.0], [1.0, 60.0], [4.0, 20.0], [7.0, 80.0], [10.0, 20.0]]}}]})  # fmt: skip
    su = setup(cfg)
    ocm_ = su.fixed_ocm()
    sc = cfg.scenario[0]
    first = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, sc)
    n = first.signals["T_ref_Nm"].size
    assert first.end.tick == n
    base = first.end.monitor_state["drift_baseline"]
    assert math.isfinite(base)
    second = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, sc, start=first.end)
    assert second.end.tick == 2 * n
    assert second.end.monitor_state["drift_baseline"] == base  # learnt once, kept
    assert second.transitions == ()  # nothing happened in the second drive: none of the first's is repeated
    # a redesign proposed late in the first drive: the cross-fade may run into the next one
    half = su.ps0.controller.model_copy(update={"num": tuple(0.5 * x for x in su.ps0.controller.num)})
    cand = su.ps0.model_copy(update={"id": "ps-test-redesign", "controller": half})  # half the gain
    from reflective.gate import Candidate

    # proposed 0.6 s before the end: validation, 0.5 s of shadow, then the 0.2 s cross-fade
    # starts at a low-torque moment and is still running when the drive ends
    late = (Injection(sc.duration_s - 0.6, candidate=Candidate.from_parameter_set(cand)),)
    r1 = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, sc, injections=late)
    assert r1.end.supervisor_state.mode == Mode.CROSSFADE
    r2 = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, sc, start=r1.end)
    assert r2.end.supervisor_state.mode == Mode.NOMINAL and r2.end.supervisor_state.active.id == "ps-test-redesign"
    assert [t.dst for t in r2.transitions] == ["NOMINAL"] and r2.transitions[0].tick >= n  # on the life's clock
    # the loop ran the new set from the drive's start: as a drive that starts with it
    fresh = dataclasses.replace(ocm_, initial=cand).run(cfg.plant, cfg.sensors, cfg.timing, sc)
    assert np.array_equal(r2.signals["T_ctrl_Nm"], fresh.signals["T_ctrl_Nm"])
    assert not np.array_equal(r2.signals["T_ctrl_Nm"], second.signals["T_ctrl_Nm"])


def test_the_cognitive_layer_is_configuration_and_its_job_a_pure_step(cog):
    """Reidentify holds no state: a job takes the state and returns one (here, a window with
    no excitation: nothing identified, the state handed back as it was); the state's updates
    make new values and leave the old ones as they were."""
    import copy

    from cognitive.design import template_set
    from ocm.layers.cognitive import ReidentifyState

    plant, sensors, timing = paper_setup()
    ps = template_set(NominalPlant.from_plant(plant), 0.001, 10).model_copy(update={"id": "ps-a"})
    known = Reidentify(plant, sensors, timing, design=None, envelope=Envelope(), known=((ps, None, plant),))
    s0 = known.initial_state()
    assert isinstance(s0, ReidentifyState) and s0.model == plant and set(s0.designs) == {"ps-a"}
    before = copy.deepcopy(cog.__dict__)
    n = cog.window_ticks
    flat = {k: np.zeros(n) for k in ("T_ref_Nm", "T_mot_est_Nm", "w1_meas_rad_s", "w2_meas_rad_s")} | {"w2_valid": np.ones(n)}
    state = cog.initial_state()
    after, res = cog.job(state, n, flat, ps)
    assert after is state and res.candidate is None and res.info["outcome"] in ("no identification", "not identifiable")
    assert cog.__dict__.keys() == before.keys() and cog.window_ticks == before["window_ticks"]
    assert cog.nominal == before["nominal"] and cog.known == before["known"]
    moved = plant.model_copy(update={"stiffness_Nm_per_rad": 100.0})
    s1 = s0.with_design(ps.model_copy(update={"id": "ps-b"}), None, moved)
    assert set(s1.designs) == {"ps-a", "ps-b"} and s1.model == moved
    assert set(s0.designs) == {"ps-a"} and s0.model == plant  # the old value is as it was


@pytest.mark.slow
def test_with_w2_deadband_the_re_designs_carry_it_too():
    """``[ocm] w2_deadband``: the re-design from the active set (a convex iteration started
    from its controller) gets the deadband the dead-zone condition allows, as the first
    design did (ocm.layers.methods.with_w2_deadband), on the identified model."""
    from cognitive import design as ds
    from ocm.layers.methods import design_method

    plant, sensors, timing = paper_setup()
    method = design_method("convex", w2_quantum_rad_s=sensors.w2_quantisation_rad_s)
    nominal = NominalPlant.from_plant(plant)
    first = method(nominal, timing.sample_time_s, sensors.w2_delay_samples, Envelope(T_ctrl_max_Nm=100.0))
    active = first.parameter_set
    assert active.observer.w2_deadband_depth == 0.5 and first.diagnostics["w2_deadband"]["depth"] == 0.5
    assert active.id == ds.parameter_set_id(active) and "w2 deadband 0.25 rad/s" in active.provenance
    cog = Reidentify(plant, sensors, timing, design=method, envelope=Envelope(T_ctrl_max_Nm=100.0))
    model = plant.model_copy(update={"stiffness_Nm_per_rad": 0.8 * plant.stiffness_Nm_per_rad})
    options, scores = cog._options(NominalPlant.from_plant(model), model, active)
    redesign = options["from_active"][0]
    assert redesign.id != active.id and redesign.observer.w2_deadband_depth > 0.0
    assert options["from_active"][1].dead_zone["met"] and "from_active" in scores


@pytest.mark.slow
def test_a_drive_that_starts_without_the_sets_drift_baseline_checks_the_model_first():
    """A drive ended before the drift check learnt the active set's baseline (here: a drive
    shorter than its learning time): the next drive starts with a re-identification job from
    its first tick; a drive that starts with the baseline learnt does not."""
    import dataclasses

    from ocm.config import parse_config
    from ocm.jobs.setup import setup

    drive = lambda d: {"name": "d", "duration_s": d, "driver": {"kind": "steps", "ramp_s": 0.04,  # noqa: E731
                       "points": [[0.0, 0.0], [1.0, 60.0], [4.0, 20.0], [7.0, 80.0], [10.0, 20.0]]}}  # fmt: skip
    cfg = parse_config({"plant": {"stiffness_Nm_per_rad": 183.08, "load": {"kind": "road"}}, "ocm": {"mode": "fixed"},
                        "scenario": [drive(4.0), ]})  # fmt: skip
    su = setup(cfg)
    ocm_ = dataclasses.replace(su.fixed_ocm(), cognitive=su.cognitive())
    short = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, cfg.scenario[0])
    assert not math.isfinite(short.end.monitor_state["drift_baseline"])  # 4 s: not learnt
    long_sc = parse_config({"scenario": [drive(12.0)]}).scenario[0]
    nxt = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, long_sc, start=short.end)
    assert nxt.jobs and nxt.jobs[0].reason.startswith("the drift check's baseline was not learnt")
    assert nxt.jobs[0].requested == short.end.tick and nxt.jobs[0].done >= 0  # identified within the drive
    assert nxt.jobs[0].info["outcome"] in ("not identifiable", "no drift (all changes < 5%)")  # nothing to re-design
    learnt = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, long_sc)
    assert math.isfinite(learnt.end.monitor_state["drift_baseline"])
    again = ocm_.run(cfg.plant, cfg.sensors, cfg.timing, long_sc, start=learnt.end)
    assert not [j for j in again.jobs if j.reason.startswith("the drift check's baseline")]
