"""The flat module paths of jaxhand's first layout (``jaxhand.ik``, ``jaxhand.scene``, ``from jaxhand import
mjcf``, ...) as aliases of their homes in the rooms: importing an old path gives the very module object of its
new home, so attributes, private helpers and monkeypatching behave as they did. Nothing inside jaxhand uses
them."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

MOVED = {
    "dh": "kinematics.dh", "hand": "kinematics.hand", "ik": "kinematics.ik", "urdf": "kinematics.urdf",
    "objects": "world.objects", "camera": "world.camera", "mjcf": "world.mjcf", "scene": "world.scene",
    "localize": "perception.localize", "occupancy": "perception.occupancy", "dataset": "perception.dataset",
    "grasp": "planning.grasp", "bimanual": "planning.bimanual",
    "cpu_cholesky": "sim.cpu_cholesky", "sharding": "sim.sharding",
    "cli": "app.cli", "demo": "app.demo", "report": "app.report",
}
"""Old module name under ``jaxhand.`` -> its home under ``jaxhand.``."""


class _Loader(importlib.abc.Loader):
    """Loads an old path as its home module (imported on first use), leaving that module's own spec intact."""

    def __init__(self, home: str):
        self.home = home

    def create_module(self, spec):
        module = importlib.import_module(self.home)
        self._spec = module.__spec__
        return module

    def exec_module(self, module):
        # the import system has stamped the alias's spec on the module; its own one goes back
        module.__spec__ = self._spec


class _Finder(importlib.abc.MetaPathFinder):
    """Finds ``jaxhand.<old>`` for every old name in :data:`MOVED`."""

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.partition(".")
        if pkg != "jaxhand" or name not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, _Loader(f"jaxhand.{MOVED[name]}"))


def install() -> None:
    """Puts the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
