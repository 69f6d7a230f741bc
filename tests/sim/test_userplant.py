"""User-supplied plant dynamics (``[plant] model = "user"``, :mod:`sim.userplant`): a user's model
runs inside the compiled closed loop with the built-in models' bits, chunked and batched like
them; the shipped three-mass example keeps its physics; every broken model is named."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ocm.jobs import bench
from ocm import loop as lp
from sim.config import DriveConfig, PlantConfig, SensorConfig, StepsProfile, TimingConfig, UnevenPedal
from sim.plugins import PluginError
from sim.userplant import PlantModel
from tests.conftest import import_user_module

pytestmark = pytest.mark.slow  # the module's fixtures run lives, designs or user-plant compiles

ROOT = Path(__file__).resolve().parents[2]

# The built-in two-mass model written again by a user, in the user's own terms: the same
# equations in the same floating-point order, so the loop must give the same bits.
USER_MODULE = textwrap.dedent('''
    from numba import njit
    from sim.plant import effective_J2
    from sim.userplant import PlantModel
    import math

    @njit
    def _gear(dphi, dw, C, d, phiB):
        if dphi > phiB:
            return C * (dphi - phiB) + d * dw
        if dphi < -phiB:
            return C * (dphi + phiB) + d * dw
        return 0.0

    @njit
    def deriv(p, x, T_ref, T_load, T_brake):
        iJ1, iJ2, C, d, phiB, wm2, zw2, c1 = p
        w1, w2, dphi, Tm, dTm = x
        T = _gear(dphi, w1 - w2, C, d, phiB)
        return ((Tm - T) * iJ1, (T - T_load - c1 * w2) * iJ2, w1 - w2, dTm, wm2 * (T_ref - Tm) - zw2 * dTm)

    @njit
    def outs(p, x, T_load, T_brake):
        iJ1, iJ2, C, d, phiB, wm2, zw2, c1 = p
        w1, w2, dphi, Tm, dTm = x
        return _gear(dphi, w1 - w2, C, d, phiB), T_load + c1 * w2, Tm

    def params(plant, timing):
        wm = 2.0 * math.pi * plant.motor.bandwidth_hz
        return dict(iJ1=1.0 / plant.J1_kgm2, iJ2=1.0 / effective_J2(plant), C=plant.stiffness_Nm_per_rad,
                    d=plant.damping_Nms_per_rad, phiB=plant.backlash_half_width_rad, wm2=wm * wm,
                    zw2=2.0 * plant.motor.damping_ratio * wm, c1=plant.load.linear_Nms_per_rad)

    FIELDS = ("iJ1", "iJ2", "C", "d", "phiB", "wm2", "zw2", "c1")
    two_mass = PlantModel(("w1", "w2", "dphi", "Tm", "dTm"), FIELDS, deriv, outs, parameters=params, name="user two-mass")

    def make_two_mass():
        return two_mass

    # broken ones
    @njit
    def short(p, x, T_ref, T_load, T_brake):
        return (x[0], x[1])

    wrong_length = PlantModel(("w1", "w2", "dphi", "Tm", "dTm"), FIELDS, short, outs, parameters=params, name="short")
    no_params = PlantModel(("w1", "w2", "dphi", "Tm", "dTm"), FIELDS, deriv, outs, name="no params")

    def bad_params(plant, timing):
        raise ValueError("tyre data missing")

    failing_params = PlantModel(("w1", "w2", "dphi", "Tm", "dTm"), FIELDS, deriv, outs, parameters=bad_params,
                                name="failing")
    not_a_model = 3.0
''')


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    return import_user_module("my_plants", USER_MODULE, tmp_path, monkeypatch)


NOISY = SensorConfig(w2_delay_samples=7, w2_quantisation_rad_s=0.25, w1_noise_rad_s=0.05, w2_noise_rad_s=0.1,
                     w2_frame_loss_probability=0.05, T_mot_lag_s=0.002)
DRIVE = DriveConfig(duration_s=1.5, driver=StepsProfile(points=[(0.0, 0.0), (0.2, 80.0), (0.8, -40.0), (1.2, 30.0)],
                    ramp_s=0.03), uneven=UnevenPedal(std_Nm=2.0), seed=3)
SIGNALS = ("T_gear_Nm", "T_load_Nm", "T_mot_Nm", "T_ctrl_Nm", "w1_rad_s", "w2_rad_s", "w2_meas_rad_s", "dphi_rad")


def _plant(model="two_mass", spec="my_plants:two_mass", **kw):
    base = dict(J1_kgm2=0.1, J2_kgm2=0.35, stiffness_Nm_per_rad=190.0, backlash_half_width_rad=0.02,
                load={"kind": "coefficients", "constant_Nm": 3.0, "linear_Nms_per_rad": 0.02})
    base.update(kw)
    if model == "user":
        base["user"] = {"model": spec}
    return PlantConfig(model=model, **base)


@pytest.mark.parametrize("with_control", [False, True])
def test_a_user_two_mass_model_gives_the_built_in_bits(user_module, with_control):
    ctrl = bench.spec_setup()[4] if with_control else None
    runs = {}
    for model in ("two_mass", "user"):
        loop = lp.make_closed_loop(_plant(model), NOISY, TimingConfig(), DRIVE, ctrl, seed=4)
        runs[model] = lp.simulate(loop, record=SIGNALS)
    for s in SIGNALS:
        np.testing.assert_array_equal(runs["user"].signals[s], runs["two_mass"].signals[s], err_msg=s)
    assert np.ptp(runs["user"].signals["T_gear_Nm"]) > 50.0  # it did move
    assert np.isnan(runs["user"].signals["w2_rad_s"]).sum() == 0


def test_a_user_plant_runs_chunked_and_batched_with_the_same_bits(user_module):
    ctrl = bench.spec_setup()[4]
    plants = [_plant("user", stiffness_Nm_per_rad=c) for c in (150.0, 190.0, 260.0)]
    singles = [lp.simulate(lp.make_closed_loop(p, NOISY, TimingConfig(), DRIVE, ctrl, seed=4, vehicle_ids=[v]),
                           record=SIGNALS) for v, p in enumerate(plants)]  # fmt: skip
    batch_loop = lp.make_closed_loop(plants, NOISY, TimingConfig(), DRIVE, ctrl, seed=4)
    assert batch_loop.W > 1
    batch = lp.simulate(batch_loop, record=SIGNALS)
    chunked = lp.simulate(batch_loop, record=SIGNALS, chunk_ticks=97)
    builtin = lp.simulate(lp.make_closed_loop([p.model_copy(update={"model": "two_mass", "user": None}) for p in plants],
                                              NOISY, TimingConfig(), DRIVE, ctrl, seed=4), record=SIGNALS)  # fmt: skip
    for s in SIGNALS:
        for v in range(3):
            np.testing.assert_array_equal(batch.signals[s][:, v], singles[v].signals[s][:, 0], err_msg=s)
        np.testing.assert_array_equal(chunked.signals[s], batch.signals[s], err_msg=s)
        np.testing.assert_array_equal(batch.signals[s], builtin.signals[s], err_msg=s)


def test_a_factory_function_names_the_model_too(user_module):
    a = lp.simulate(lp.make_closed_loop(_plant("user", "my_plants:make_two_mass"), NOISY, TimingConfig(), DRIVE))
    b = lp.simulate(lp.make_closed_loop(_plant("user"), NOISY, TimingConfig(), DRIVE))
    assert np.array_equal(a.state.S, b.state.S)


def test_set_plant_keeps_the_user_model_and_rejects_another(user_module):
    loop = lp.make_closed_loop(_plant("user"), NOISY, TimingConfig(), DRIVE)
    stiffer = lp.set_plant(loop, _plant("user", stiffness_Nm_per_rad=300.0), TimingConfig())
    assert lp.lane_values_params(stiffer, "plant")[0, 2] == 300.0
    with pytest.raises(ValueError, match="cannot switch"):
        lp.set_plant(loop, _plant("user", "my_plants:failing_params"), TimingConfig())
    with pytest.raises(ValueError, match="cannot switch to two_mass"):
        lp.set_plant(loop, _plant("two_mass"), TimingConfig())


# --- the shipped example: examples/three_mass.py -----------------------------------------------


def _three_mass(backlash=0.02, **params):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import three_mass  # noqa: F401  (imported while examples/ is on the path; resolve() finds it later)
    finally:
        sys.path.remove(str(ROOT / "examples"))
    return PlantConfig(model="user", J1_kgm2=0.1, J2_kgm2=0.1, stiffness_Nm_per_rad=183.08, damping_Nms_per_rad=0.0,
                       backlash_half_width_rad=backlash,
                       load={"kind": "road", "rolling_resistance_coeff": 0.0, "drag_area_m2": 0.0},
                       user={"model": "three_mass:model", "params": params})  # fmt: skip


def test_three_mass_example_conserves_energy_and_rings_at_its_eigenfrequencies():
    """Undamped, unloaded and without backlash (RK4 through the gap's kink is first order),
    twisted and let go with no torque: the mechanical energy and the momentum stay, and the
    shaft torque rings at the modes of the three-mass chain."""
    Ct = 3000.0
    plant = _three_mass(0.0, tyre_stiffness_Nm_per_rad=Ct, tyre_damping_Nms_per_rad=0.0)
    drive = DriveConfig(duration_s=4.0, driver=StepsProfile(points=[(0.0, 0.0)]))
    # RK4 loses (w h)^6/72 of a mode's energy a step: 4 substeps make that 1e-8 at the tyre mode
    loop = lp.make_closed_loop(plant, SensorConfig(), TimingConfig(rk4_substeps=4), drive)
    assert loop.state_fields == ("w1", "w2", "dphi", "Tm", "dTm", "w3", "phi_t")
    x0 = np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0])
    res = lp.simulate(loop, lp.initial_state(loop, x0), record=("T_gear_Nm", "w1_rad_s", "w2_rad_s", "w3_rad_s",
                                                                "dphi_rad"))  # fmt: skip
    from sim.plant import vehicle_inertia_kgm2

    J = np.array([0.1, 0.1, vehicle_inertia_kgm2(plant.load)])
    C, phiB = plant.stiffness_Nm_per_rad, plant.backlash_half_width_rad
    x = lp.plant_state(loop, res.state)[0]
    sig = {k: v[:, 0] for k, v in res.signals.items()}
    e_shaft = 0.5 * C * (np.abs(sig["dphi_rad"]) - phiB).clip(0.0) ** 2
    # phi_t is not recorded: it is the integral of w2 - w3; check the energy at the end from the state
    e0 = 0.5 * C * 0.1**2
    e_end = 0.5 * (J * x[[0, 1, 5]] ** 2).sum() + 0.5 * C * max(abs(x[2]) - phiB, 0.0) ** 2 + 0.5 * Ct * x[6] ** 2
    assert e_end == pytest.approx(e0, rel=1e-6)
    assert e_shaft.max() == pytest.approx(e0, rel=1e-9)
    # momentum: no external torque
    assert (J * x[[0, 1, 5]]).sum() == pytest.approx(0.0, abs=1e-9)
    # eigenfrequencies of the chain in contact: K phi = w^2 M phi
    M = np.diag(J)
    K = np.array([[C, -C, 0.0], [-C, C + Ct, -Ct], [0.0, -Ct, Ct]])
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real)
    f = np.sqrt(w2[1:]) / (2 * np.pi)  # the rigid-body mode is 0
    Tg = sig["T_gear_Nm"] - sig["T_gear_Nm"].mean()
    spec = np.abs(np.fft.rfft(Tg * np.hanning(Tg.size)))
    freqs = np.fft.rfftfreq(Tg.size, 0.001)
    df = freqs[1]
    for lo, hi, fm in ((0.0, (f[0] + f[1]) / 2, f[0]), ((f[0] + f[1]) / 2, 100.0, f[1])):
        band = (freqs > lo) & (freqs < hi)
        assert freqs[band][np.argmax(spec[band])] == pytest.approx(fm, abs=df)
    assert 5.0 < f[0] < 7.0 < 20.0 < f[1]


@pytest.mark.slow
def test_the_three_mass_example_is_damped_by_a_design_on_its_two_mass_keys():
    import ocm
    from ocm.config import parse_config

    plant = _three_mass(tyre_stiffness_Nm_per_rad=3000.0, tyre_damping_Nms_per_rad=2.0)
    cfg = parse_config({"plant": plant.model_dump(), "sensors": {"w2_delay_samples": 10},
                        "ocm": {"mode": "fixed"},
                        "scenario": [{"name": "tip", "duration_s": 3.0,
                                      "driver": {"kind": "steps", "points": [[0.0, 0.0], [1.0, 60.0]], "ramp_s": 0.04}}]})  # fmt: skip
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        res = ocm.run(cfg, figures=False)
    finally:
        sys.path.remove(str(ROOT / "examples"))
    k = res.summary["scenarios"]["tip"]["kpis"]
    assert k["peak_reduction_db"] > 20.0
    sig = res.scenarios["tip"].signals
    assert np.isfinite(sig["T_gear_Nm"]).all() and np.isfinite(sig["w2_rad_s"]).all()


def test_the_cli_imports_a_user_plant_from_the_config_folder(tmp_path):
    """`ocm validate examples/three_mass.toml` from another folder: the module beside the config
    imports; a wrong parameter name is exit 2 with the model's message."""
    ocm_cli = [sys.executable, "-m", "ocm.cli"]
    r = subprocess.run(ocm_cli + ["validate", str(ROOT / "examples" / "three_mass.toml")], cwd=tmp_path,
                       capture_output=True, text=True, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "plant user" in r.stdout
    bad = (ROOT / "examples" / "three_mass.toml").read_text().replace("tyre_damping_Nms", "tyre_dumping_Nms")
    (tmp_path / "bad.toml").write_text(bad)
    (tmp_path / "three_mass.py").write_text((ROOT / "examples" / "three_mass.py").read_text())
    r = subprocess.run(ocm_cli + ["validate", "bad.toml"], cwd=tmp_path, capture_output=True, text=True,
                       env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)})  # fmt: skip
    assert r.returncode == 2
    assert "tyre_dumping_Nms_per_rad" in r.stderr and "three_mass" in r.stderr


# --- bad models and configs are named ---------------------------------------------------------


@pytest.mark.parametrize(
    "spec, match",
    [
        ("my_plants:wrong_length", "must return a tuple of 5"),
        ("my_plants:no_params", r"missing \['iJ1'"),
        ("my_plants:failing_params", "parameters\\(\\) failed: ValueError: tyre data missing"),
        ("my_plants:not_a_model", "is a float, not a sim.userplant.PlantModel"),
        ("my_plants:nothing", "cannot be imported"),
        ("no_such_module:model", "cannot be imported"),
    ],
)
def test_broken_user_plants_are_named(user_module, spec, match):
    with pytest.raises(PluginError, match=match):
        lp.make_closed_loop(_plant("user", spec), NOISY, TimingConfig(), DRIVE)


def test_user_params_must_be_finite_and_known(user_module):
    from sim.plant import plant_record

    cfg = PlantConfig(model="user", user={"model": "three_mass:model", "params": {"tyre_stiffness_Nm_per_rad": 1.0}},
                      load={"kind": "road"})  # fmt: skip
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        assert plant_record(cfg, TimingConfig()).shape == (27,)
        with pytest.raises(PluginError, match="unknown"):
            plant_record(cfg.model_copy(update={"user": cfg.user.model_copy(update={"params": {"grip": 1.0}})}),
                         TimingConfig())  # fmt: skip
    finally:
        sys.path.remove(str(ROOT / "examples"))
    with pytest.raises(ValueError, match="finite"):
        PlantConfig(model="user", user={"model": "a:b", "params": {"x": float("nan")}})


def test_the_protocol_checks_its_fields(user_module):
    d, o = user_module.deriv, user_module.outs
    F = user_module.FIELDS
    with pytest.raises(PluginError, match="must start with 'w1', 'w2'"):
        PlantModel(("w2", "w1", "dphi"), F, d, o)
    with pytest.raises(PluginError, match="2 to 8 fields"):
        PlantModel(("w1", "w2") + tuple(f"x{j}" for j in range(7)), F, d, o)
    with pytest.raises(PluginError, match="duplicate"):
        PlantModel(("w1", "w2", "w2"), F, d, o)
    with pytest.raises(PluginError, match="1 to 15 fields"):
        PlantModel(("w1", "w2"), tuple(f"p{j}" for j in range(16)), d, o)
    with pytest.raises(PluginError, match="derivatives must be a numba @njit function"):
        PlantModel(("w1", "w2"), F, d.py_func, o)
    with pytest.raises(PluginError, match="identifiers"):
        PlantModel(("w1", "w2", "the twist"), F, d, o)


def test_plant_config_user_section_rules():
    with pytest.raises(ValueError, match=r"needs a \[plant.user\] section"):
        PlantConfig(model="user")
    with pytest.raises(ValueError, match='set model = "user"'):
        PlantConfig(user={"model": "a:b"})
    with pytest.raises(ValueError, match="pattern"):
        PlantConfig(model="user", user={"model": "not a spec"})


_CACHED_RUN = """
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from ocm import loop as lp
from ocm.loop.kernel import user_runners
from sim.config import TimingConfig
from sim.userplant import resolve
from tests.sim.test_userplant import DRIVE, NOISY, _plant
plant = _plant("user")
res = lp.simulate(lp.make_closed_loop(plant, NOISY, TimingConfig(), DRIVE))
tiles = user_runners(resolve(plant))[0]
print(json.dumps({"module": tiles.py_func.__module__, "hits": sum(tiles.stats.cache_hits.values()),
                  "misses": sum(tiles.stats.cache_misses.values()), "S": res.state.S.tobytes().hex()}))
"""


def test_a_user_plant_runs_on_cached_code_in_the_next_process(user_module, tmp_path):
    """The loop's runners for a user plant are a module generated for it and cached by numba:
    a second process compiles nothing and gives the bits of the first; a model whose functions
    are not importable by name (made in a function) still runs, compiled in the process, with
    the same bits."""
    import os

    from numba import njit

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    folder = str(Path(user_module.__file__).parent)

    def run():
        p = subprocess.run([sys.executable, "-c", _CACHED_RUN, folder], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=600)  # fmt: skip
        assert p.returncode == 0, p.stderr[-3000:]
        return json.loads(p.stdout.strip().splitlines()[-1])

    first, second = run(), run()
    assert second["misses"] == 0 and second["hits"] >= 1, second
    assert second["module"].startswith("ocm_user_plant_") and second["S"] == first["S"]
    here = lp.simulate(lp.make_closed_loop(_plant("user"), NOISY, TimingConfig(), DRIVE))
    assert here.state.S.tobytes().hex() == first["S"]
    # made in a function: not importable by its name, so the loop compiles it in this process
    from ocm.loop.kernel import user_runners

    deriv, outs = user_module.deriv, user_module.outs
    user_module.local = PlantModel(user_module.two_mass.state_fields, user_module.FIELDS,
                                   njit(lambda p, x, a, b, c: deriv(p, x, a, b, c)), njit(lambda p, x, a, b: outs(p, x, a, b)),
                                   parameters=user_module.params, name="local")  # fmt: skip
    assert user_runners(user_module.local)[0].py_func.__module__ == "ocm.loop.kernel"
    there = lp.simulate(lp.make_closed_loop(_plant("user", "my_plants:local"), NOISY, TimingConfig(), DRIVE))
    assert np.array_equal(there.state.S, here.state.S)
