"""Drive-train plants, sensors, profiles and analysis (the simulated world)."""

from sim.jitcache import configure as _configure_jit_cache

_configure_jit_cache()
