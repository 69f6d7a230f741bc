"""Loading a user's object named ``"package.module:name"`` (the plug-ins of :mod:`ocm.plugins`
and the user plant of :mod:`sim.userplant`): one importer, one error type."""

from __future__ import annotations

import importlib
from typing import Any, Callable

__all__ = ["PluginError", "load_object", "load_callable"]


class PluginError(ValueError):
    """A plug-in named in the config cannot be used."""


def load_object(spec: str, what: str, form: str = "package.module:name") -> Any:
    """The object ``spec`` (``package.module:name``) names; ``what`` says what it is for in the
    error message, ``form`` what was expected."""
    mod, sep, name = spec.partition(":")
    if not sep or not mod or not name:
        raise PluginError(f"{what} {spec!r}: expected {form!r}")
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise PluginError(f"{what} {spec!r} cannot be imported: {e}") from None


def load_callable(spec: str, what: str) -> Callable:
    """The callable ``spec`` (``package.module:function``) names."""
    f = load_object(spec, what, "package.module:function")
    if not callable(f):
        raise PluginError(f"{what} {spec!r} is not callable")
    return f
