"""The package's layers: the core never imports the experiment layer, the library never the benchmark."""
from __future__ import annotations

import ast
import pathlib

import pytest

import torchrl_tdqc

PACKAGE = pathlib.Path(torchrl_tdqc.__file__).parent


def _imported_modules(path: pathlib.Path) -> set[str]:
    """Every module an import statement of ``path`` names, lazy (in-function) imports included."""
    names: set[str] = set()
    package = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names.add(module)
            # "from torchrl_tdqc import experiment" names the subpackage as an imported name
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def _core_modules() -> list[pathlib.Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "experiment" not in p.relative_to(PACKAGE).parts)


def test_core_is_found():
    names = {p.relative_to(PACKAGE).as_posix() for p in _core_modules()}
    # the layer split this test guards: the fit loop and the monitor are core, the protocol is not
    assert {"training.py", "conformal.py", "search.py", "objectives/tdqc.py"} <= names
    assert not any(n.startswith("experiment/") for n in names)
    assert (PACKAGE / "experiment" / "methods.py").exists() and (PACKAGE / "experiment" / "protocol.py").exists()


@pytest.mark.parametrize("path", _core_modules(), ids=lambda p: p.relative_to(PACKAGE).as_posix())
def test_core_does_not_import_experiment_layer(path):
    bad = sorted(m for m in _imported_modules(path) if m == "torchrl_tdqc.experiment" or m.startswith("torchrl_tdqc.experiment."))
    assert not bad, f"{path.relative_to(PACKAGE)} (core) imports the experiment layer: {bad}"


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: p.relative_to(PACKAGE).as_posix())
def test_library_does_not_import_benchmark(path):
    bad = sorted(m for m in _imported_modules(path) if m.split(".")[0] in {"envs", "trainers", "metaworld"})
    assert not bad, f"{path.relative_to(PACKAGE)} imports the benchmark or a trainer: {bad}"


def test_import_scanner_sees_lazy_and_relative_imports(monkeypatch):
    # the check above is only as good as the scanner: an in-function import and a relative one count
    fake = PACKAGE / "modules" / "_layers_probe.py"
    source = "def f():\n    from ..experiment import methods\n    import torchrl_tdqc.experiment.jobs\n"
    monkeypatch.setattr(pathlib.Path, "read_text", lambda self, *a, **k: source if self == fake else _read(self))
    found = _imported_modules(fake)
    assert "torchrl_tdqc.experiment" in found and "torchrl_tdqc.experiment.jobs" in found


_read = pathlib.Path.read_text
