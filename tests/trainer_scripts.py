"""The scripts of ``trainers/`` as modules, loaded by file path (they are scripts, not a package)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

TRAINERS = Path(__file__).resolve().parents[1] / "trainers"


def load_trainer(name: str) -> ModuleType:
    """``trainers/<name>.py`` imported once under the name ``name`` (a sibling script it imports resolves too)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, TRAINERS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
