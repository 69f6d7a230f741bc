"""Quiet periods in one compiled call (ocm.layers.runner): the OCM's drives with the quiet
chunks give the very transitions, active sets, jobs, recorded bits and end state of the
per-period path (the specification), on the demo's drift scenario (the cognitive layer
re-identifies, re-designs and switches), on the fault matrix (each fault its own signal), and on
a vehicle's next drive started from where the last one ended."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ocm.config import load_config
from ocm.jobs.experiment import _injections
from ocm.jobs.setup import drifted, setup

pytestmark = pytest.mark.slow  # test drives and first designs

ROOT = Path(__file__).resolve().parents[2]


def _same(a, b) -> None:
    n = len(a.active_ids)
    assert a.quiet_periods == 0 and b.quiet_periods > n // 4, (b.quiet_periods, n)  # the chunks did run
    assert a.transitions == b.transitions
    assert a.active_ids == b.active_ids
    assert a.final_mode == b.final_mode and a.counters == b.counters
    assert a.rejected == b.rejected and a.validated == b.validated and a.ignored == b.ignored
    assert a.reidentification_requests == b.reidentification_requests
    assert [(j.reason, j.requested, j.start, j.done, j.proposed, j.candidate_id) for j in a.jobs] == \
        [(j.reason, j.requested, j.start, j.done, j.proposed, j.candidate_id) for j in b.jobs]  # fmt: skip
    assert set(a.signals) == set(b.signals)
    for k in a.signals:  # bit for bit (NaN where NaN)
        assert np.array_equal(a.signals[k], b.signals[k], equal_nan=True), k
    assert a.end.tick == b.end.tick and a.end.supervisor_state == b.end.supervisor_state
    assert np.array_equal(a.end.monitor_state.x, b.end.monitor_state.x, equal_nan=True)
    assert np.array_equal(a.end.monitor_state.z, b.end.monitor_state.z, equal_nan=True)


def _runs(cfg, su, sc, ocm, **kw):
    changes = tuple((d.time_s, drifted(cfg.plant, d)) for d in sc.drift)
    return [ocm.run(cfg.plant, cfg.sensors, cfg.timing, sc, seed=cfg.seed, plant_changes=changes, quiet_chunks=q, **kw)
            for q in (False, True)]  # fmt: skip


def test_drift_scenario_is_the_same_with_quiet_chunks():
    cfg = load_config(ROOT / "examples" / "paper.toml")
    su = setup(cfg)
    sc = next(s for s in cfg.scenario if s.name == "drift")
    ocm = dataclasses.replace(su.fixed_ocm(), cognitive=su.cognitive())
    spec, fast = _runs(cfg, su, sc, ocm)
    assert any(t.reason.startswith("switched to") for t in spec.transitions)  # the scenario does switch
    _same(spec, fast)
    # the vehicle's next drive from where this one ended (a life's next epoch)
    spec2, fast2 = (ocm.run(cfg.plant, cfg.sensors, cfg.timing, cfg.scenario[0], seed=cfg.seed + 1, start=r.end,
                            quiet_chunks=q) for r, q in ((spec, False), (fast, True)))  # fmt: skip
    _same(spec2, fast2)


def test_fault_matrix_is_the_same_with_quiet_chunks():
    cfg = load_config(ROOT / "examples" / "faults.toml")
    su = setup(cfg)
    for i, sc in enumerate(cfg.scenario):
        inj = tuple(_injections(cfg, su, i, sc, {}, {}))
        spec, fast = _runs(cfg, su, sc, su.fixed_ocm(), injections=inj)
        assert sum(t.dst == "FALLBACK" for t in spec.transitions) >= 4  # the faults are seen
        _same(spec, fast)
