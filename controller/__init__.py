"""The real-time layer: observer, damping controller, output envelope, parameter sets."""

from controller.jitcache import configure as _configure_jit_cache

_configure_jit_cache()
