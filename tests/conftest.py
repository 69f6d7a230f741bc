import numpy as np
import pytest

from sim.config import CoefficientLoadConfig, PlantConfig, SensorConfig, TimingConfig


def two_mass(f0_hz=7.0, J1=0.1, J2=0.35, **kw):
    """A two-mass plant with the given in-contact first mode."""
    C = (2 * np.pi * f0_hz) ** 2 * J1 * J2 / (J1 + J2)
    return PlantConfig(J1_kgm2=J1, J2_kgm2=J2, stiffness_Nm_per_rad=C, **kw)


@pytest.fixture
def timing():
    return TimingConfig(sample_time_s=0.001)


@pytest.fixture
def ideal_sensors():
    return SensorConfig(w2_delay_samples=0, w2_quantisation_rad_s=0.0)


@pytest.fixture
def free_load():
    return CoefficientLoadConfig()


def import_user_module(name: str, source: str, tmp_path, monkeypatch):
    """A user's module ``name`` written from ``source`` into tmp_path and imported fresh (the
    plug-in tests: the package imports it by its ``"name:function"`` like any user code)."""
    import importlib
    import sys

    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(name, None)
    return importlib.import_module(name)
