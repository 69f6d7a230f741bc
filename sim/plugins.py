"""Loading a user's object named ``"package.module:name"`` (the plug-ins of :mod:`ocm.plugins`
and the user plant of :mod:`sim.userplant`): one importer, one error type.

A plug-in's module is looked up first in the folders of an explicit ``search_path`` (the
config's folder: nothing is added to ``sys.path``), then as an installed module. Once
imported it is a module like any other (``sys.modules``), so later look-ups by name find it.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Sequence

__all__ = ["PluginError", "import_plugin_module", "exec_spec", "load_object", "load_callable"]


class PluginError(ValueError):
    """A plug-in named in the config cannot be used."""


def import_plugin_module(name: str, search_path: Sequence[str | Path] = ()) -> ModuleType:
    """The module ``name`` (dotted): already imported; else its top-level package or module
    found in the first folder of ``search_path`` that holds it; else an installed one.
    ImportError when there is none."""
    if name in sys.modules:
        return sys.modules[name]
    top = name.partition(".")[0]
    if top not in sys.modules:
        for folder in search_path:
            spec = importlib.machinery.PathFinder.find_spec(top, [str(folder)])
            if spec is not None and spec.loader is not None:
                exec_spec(spec, top)
                break
    return importlib.import_module(name)


def exec_spec(spec, name: str) -> ModuleType:
    """The module of the import ``spec`` executed as ``name`` of ``sys.modules`` (taken out of
    it again if it fails)."""
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def load_object(spec: str, what: str, form: str = "package.module:name", search_path: Sequence[str | Path] = ()) -> Any:
    """The object ``spec`` (``package.module:name``) names, its module imported by
    :func:`import_plugin_module` with ``search_path``; ``what`` says what it is for in the error
    message, ``form`` what was expected."""
    mod, sep, name = spec.partition(":")
    if not sep or not mod or not name:
        raise PluginError(f"{what} {spec!r}: expected {form!r}")
    try:
        return getattr(import_plugin_module(mod, search_path), name)
    except (ImportError, AttributeError) as e:
        raise PluginError(f"{what} {spec!r} cannot be imported: {e}") from None


def load_callable(spec: str, what: str, search_path: Sequence[str | Path] = ()) -> Callable:
    """The callable ``spec`` (``package.module:function``) names."""
    f = load_object(spec, what, "package.module:function", search_path)
    if not callable(f):
        raise PluginError(f"{what} {spec!r} is not callable")
    return f
