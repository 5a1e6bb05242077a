"""Ahead-of-time compilation of the per-frame Python code with mypyc, and the switch back.

The nodes' per-frame work (DBC codec, E2E checks, safety monitors, the J1939 layer, the
co-simulation's event loop, the trace) is ordinary type-annotated Python. mypyc, the
compiler mypy ships, translates those very modules (``NATIVE_MODULES``) to C extension
modules placed beside their sources: the same source, one implementation, ~2x faster per
frame (``make bench`` shows both side by side). The numerical kernels stay with numba
(``ecu.jit``); a module that defines numba functions cannot be compiled by mypyc (numba
needs Python function objects), so those modules are not in the list; nor ``ecu.params``
(compiled, its YAML loader, a subclass of libyaml's C parser, crashed the interpreter on
the first load) or the modules that run once per scenario or per process.

    python -m ecu.nativebuild build     # compile NATIVE_MODULES in place (``make native``)
    python -m ecu.nativebuild clean     # remove the compiled modules
    python -m ecu.nativebuild status    # say which code runs, and why

Which code runs is decided once, when the first module of ``ecu`` or ``sim_bus`` is
imported (``use_native``):

* ``CLUTCH_NO_NATIVE=1`` in the environment: the Python sources;
* no build (``BUILD_RECORD`` missing, as in a wheel or a fresh clone before ``make``): the
  Python sources;
* any compiled module whose source changed since the build (an edited ``ecu/safety.py``):
  every module from its Python source, with a warning naming the file. All or none,
  because compiled modules call each other directly: a fresh ``ecu.node`` would still run
  the stale compiled ``ecu.safety``;
* else the compiled modules.

Compiled code checks the annotated types at run time (an int where a ``bool`` is
annotated is a TypeError): the test suite runs compiled, and a test compares a scenario run
both ways, bit for bit.
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parent.parent

#: the modules compiled by mypyc (a test checks that none of them defines numba functions)
NATIVE_MODULES = (
    "ecu.contract", "ecu.diagnostics", "ecu.j1939", "ecu.node", "ecu.observer", "ecu.physics",
    "ecu.safety", "sim_bus.cosim", "sim_bus.driver", "sim_bus.faults",
    "sim_bus.plant",
    "sim_bus.plant_node", "sim_bus.trace",
)
PACKAGES = ("ecu", "sim_bus")
#: mypyc's shared library of the group (``ecu/_native__mypyc.*.so``)
GROUP_NAME = "ecu._native"
#: written by ``build``: the SHA-256 of each module's source as compiled
BUILD_RECORD = ROOT / "ecu" / "_native_build.json"
ENV_OFF = "CLUTCH_NO_NATIVE"


def source_of(module: str, root: Path = ROOT) -> Path:
    return root.joinpath(*module.split(".")).with_suffix(".py")


def extensions_of(module: str, root: Path = ROOT) -> list[Path]:
    """The compiled files of ``module`` present beside its source."""
    stem = source_of(module, root).with_suffix("")
    return [p for suffix in importlib.machinery.EXTENSION_SUFFIXES
            if (p := stem.with_name(stem.name + suffix)).is_file()]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def decide(root: Path = ROOT, environ: Mapping[str, str] = os.environ) -> tuple[bool, str, bool]:
    """(run the compiled modules, why, a compiled module is stale): see the module doc."""
    if environ.get(ENV_OFF, "") not in ("", "0"):
        return False, f"{ENV_OFF}={environ[ENV_OFF]}", False
    try:
        record = json.loads((root / BUILD_RECORD.relative_to(ROOT)).read_text())
    except (OSError, ValueError):
        return False, "not compiled (no `make native` build)", False
    if not extensions_of(GROUP_NAME + "__mypyc", root):
        return False, "mypyc's shared library is missing (run `make native`)", False
    for module in NATIVE_MODULES:
        source = source_of(module, root)
        if not extensions_of(module, root) or module not in record:
            return False, f"{module} is not compiled (run `make native`)", False
        if digest(source) != record[module]:
            return False, (f"{source.relative_to(root)} changed since it was compiled: every "
                           f"module runs as Python until `make native` rebuilds"), True
    return True, f"compiled by mypyc ({len(NATIVE_MODULES)} modules)", False


def compiled_files(root: Path = ROOT) -> list[Path]:
    """Every compiled module in the packages (listed or left from an older list)."""
    return sorted({p for package in PACKAGES for suffix in importlib.machinery.EXTENSION_SUFFIXES
                   for p in (root / package).glob(f"*{suffix}")})


class _SourceFinder(importlib.abc.MetaPathFinder):
    """Loads the modules of the packages from their ``.py`` files (Python's own finder
    would take a compiled file beside the source first)."""

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname.partition(".")[0] not in PACKAGES or "." not in fullname:
            return None
        source = source_of(fullname)
        if not source.is_file():
            return None
        return importlib.util.spec_from_file_location(fullname, source)


NATIVE, WHY, _stale = decide()
if not NATIVE:
    if _stale:
        warnings.warn(f"clutch: {WHY}", RuntimeWarning, stacklevel=2)
    sys.meta_path.insert(0, _SourceFinder())
