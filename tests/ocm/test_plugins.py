"""Extension points: a design method, an aging law and a Pareto objective from a user's module
(``package.module:function``), used without editing the package; bad names are named."""

import math
import textwrap

import numpy as np
import pytest

from ocm.config import ConfigError, parse_config
from ocm.plugins import PluginError, load_callable
from tests.conftest import import_user_module

USER_MODULE = textwrap.dedent('''
    from cognitive import design as ds

    CALLS = []

    def design(nominal, ts, N, envelope):
        """the convex design with a looser margin: the user's own method"""
        CALLS.append(nominal.f0_hz)
        found = ds.design_convex(nominal, ts, N, envelope=envelope)
        ps, rep = found.parameter_set, found.report
        return ps, rep

    def stiff_law(base, aging, vehicle, age_years, transmitted_MJ):
        """an aging law of the user: the shaft stiffens 10 % a year, nothing else"""
        return base.model_copy(update={"stiffness_Nm_per_rad": base.stiffness_Nm_per_rad * (1.0 + 0.1 * age_years)})

    def not_a_plant(base, aging, vehicle, age_years, transmitted_MJ):
        return 3.0

    def b0_size(ps, plants):
        """a user objective: the size of the controller's first coefficient"""
        return abs(ps.controller.num[0])
''')


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    return import_user_module("my_study", USER_MODULE, tmp_path, monkeypatch)


@pytest.mark.slow
def test_user_design_method_is_called(user_module):
    import ocm

    cfg = parse_config({"plant": {"stiffness_Nm_per_rad": 183.08, "load": {"kind": "road"}},
                        "ocm": {"mode": "fixed", "design": "my_study:design"},
                        "scenario": [{"name": "tip", "duration_s": 3.0,
                                      "driver": {"kind": "steps", "points": [[0.0, 0.0], [1.0, 60.0]], "ramp_s": 0.04}}]})  # fmt: skip
    res = ocm.run(cfg, figures=False)
    assert len(user_module.CALLS) == 1
    assert res.summary["scenarios"]["tip"]["kpis"]["peak_reduction_db"] > 10.0


@pytest.mark.slow
def test_user_aging_law_moves_the_drive_train(user_module, tmp_path):
    from tests.ocm.test_life import tiny

    from ocm.jobs.life import run_life
    from ocm.store.life import read_epochs

    cfg = tiny(epochs=2, modes=("off",))
    cfg = cfg.model_copy(update={"aging": cfg.aging.model_copy(update={"law": "my_study:stiff_law"})})
    run_life(cfg, tmp_path / "life", figures=False)
    ep = read_epochs(tmp_path / "life")
    ages = ep["age_years"]
    assert np.allclose(ep["true_stiffness_Nm_per_rad"], cfg.plant.stiffness_Nm_per_rad * (1.0 + 0.1 * ages))
    bad = cfg.model_copy(update={"aging": cfg.aging.model_copy(update={"law": "my_study:not_a_plant"})})
    with pytest.raises(PluginError, match="not_a_plant.*not a sim.config.PlantConfig"):
        run_life(bad, tmp_path / "bad", figures=False)


@pytest.mark.slow
def test_user_objective_joins_the_pareto_choice(user_module):
    from cognitive import design as ds
    from cognitive.pareto import OBJECTIVES, TargetVector, design_pareto
    from sim.config import PlantConfig

    nominal = ds.NominalPlant.from_plant(PlantConfig())
    ps = design_pareto(nominal, 0.001, 10, margins=(0.45, 0.6), zeta_refs=(0.7,), target=TargetVector(),
                       objectives={"b0": (user_module.b0_size, 1.0e3)})  # fmt: skip
    assert ps.names == OBJECTIVES + ("b0",) and ps.F.shape[1] == 5
    assert np.allclose(ps.F[:, 4], [abs(s.controller.num[0]) for s in ps.sets])
    # with the user objective weighed far above the others, the front's smallest b0 is chosen
    front = ps.front
    assert ps.chosen == front[np.argmin(ps.F[front, 4])]


def test_bad_plugins_are_named(user_module):
    with pytest.raises(PluginError, match="no_such_module"):
        load_callable("no_such_module:f", "design method")
    with pytest.raises(PluginError, match="has no attribute|cannot be imported"):
        load_callable("my_study:missing", "aging law")
    with pytest.raises(PluginError, match="expected 'package.module:function'"):
        load_callable("my_study", "objective")
    with pytest.raises(ConfigError, match="aging.law"):
        parse_config({"aging": {"law": "not a path"}})
    with pytest.raises(ConfigError, match="objectives are objectives of the Pareto design"):
        parse_config({"ocm": {"objectives": {"b0": {"function": "my_study:b0_size"}}}})
    with pytest.raises(ConfigError, match="built in"):
        parse_config({"ocm": {"design": "pareto", "objectives": {"comfort": {"function": "my_study:b0_size"}}}})
    assert math.isfinite(parse_config({"ocm": {"design": "pareto", "objectives": {"b0": {"function": "my_study:b0_size"}}}}
                                      ).ocm.objectives["b0"].weight)  # fmt: skip
