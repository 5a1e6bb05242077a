"""Ahead-of-time compilation of the per-frame Python code with mypyc, and the switch back.

The nodes' per-frame work (DBC codec, E2E checks, safety monitors, the J1939 layer, the
co-simulation's event loop, the trace) is ordinary type-annotated Python. mypyc, the
compiler mypy ships, translates those very modules (``NATIVE_MODULES``) to C extension
modules, kept apart from the sources in ``build/native/lib`` and loaded from there only by
this module's finder: the same source, one implementation, ~2.5x faster per frame (``make
bench`` shows both side by side). Kept apart, they can never be picked up by Python's own
import system: not by a checkout of a commit from before this mechanism (``git bisect``),
not for a module taken off the list. The numerical kernels stay with numba
(``ecu.jit``); a module that defines numba functions cannot be compiled by mypyc (numba
needs Python function objects), so those modules are not in the list; nor ``ecu.params``
(compiled, its YAML loader, a subclass of libyaml's C parser, crashed the interpreter on
the first load) or the modules that run once per scenario or per process.

    python -m ecu.nativebuild build     # compile NATIVE_MODULES into build/native/lib
    python -m ecu.nativebuild clean     # remove the build
    python -m ecu.nativebuild status    # say which code runs, and why

Which code runs is decided once, when the first module of ``ecu`` or ``sim_bus`` is
imported (``decide``):

* ``CLUTCH_NO_NATIVE=1`` in the environment: the Python sources;
* no build (``BUILD_RECORD`` missing, as in a wheel or a fresh clone before ``make``), or a
  build that does not hold exactly the listed modules and mypyc's shared library: the
  Python sources;
* any compiled module whose source changed since the build (an edited ``ecu/safety.py``):
  every module from its Python source, with a warning naming the file (under journald,
  ``$JOURNAL_STREAM`` set, a line of warning priority ``<4>``). All or none,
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
import logging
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
    "ecu.safety", "sim_bus.cosim", "sim_bus.driver", "sim_bus.faults", "sim_bus.plant",
    "sim_bus.plant_node", "sim_bus.trace",
)
PACKAGES = ("ecu", "sim_bus")
#: mypyc's shared library of the group (the module ``ecu._native__mypyc``)
GROUP_NAME = "ecu._native"
SHARED_LIBRARY = GROUP_NAME + "__mypyc"
#: where the build puts the compiled modules, as a package tree (``ecu/contract.*.so``)
NATIVE_DIR = ROOT / "build" / "native" / "lib"
#: written by the build: the SHA-256 of each module's source as compiled
BUILD_RECORD = NATIVE_DIR / "record.json"
ENV_OFF = "CLUTCH_NO_NATIVE"


def source_of(module: str, root: Path = ROOT) -> Path:
    return root.joinpath(*module.split(".")).with_suffix(".py")


def native_dir(root: Path = ROOT) -> Path:
    return root / NATIVE_DIR.relative_to(ROOT)


def build_record(root: Path = ROOT) -> Path:
    return root / BUILD_RECORD.relative_to(ROOT)


def compiled_files(root: Path = ROOT) -> dict[str, Path]:
    """{module: compiled file} of every module in the build (listed or not)."""
    lib = native_dir(root)
    found: dict[str, Path] = {}
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        for p in sorted(lib.glob(f"*/*{suffix}")):
            module = f"{p.parent.name}.{p.name.removesuffix(suffix)}"
            if "." not in module.partition(".")[2]:  # ecu.contract, not ecu.contract.cpython-311
                found.setdefault(module, p)
    return found


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def decide(root: Path = ROOT, environ: Mapping[str, str] = os.environ
           ) -> tuple[bool, str, bool, dict[str, Path]]:
    """(run the compiled modules, why, a compiled module is stale, {module: compiled file}):
    see the module doc."""
    if environ.get(ENV_OFF, "") not in ("", "0"):
        return False, f"{ENV_OFF}={environ[ENV_OFF]}", False, {}
    try:
        record = json.loads(build_record(root).read_text())
    except (OSError, ValueError):
        return False, "not compiled (no `make native` build)", False, {}
    files = compiled_files(root)
    if SHARED_LIBRARY not in files:
        return False, "mypyc's shared library is missing (run `make native`)", False, {}
    expected = {*NATIVE_MODULES, SHARED_LIBRARY}
    if set(files) != expected or set(record) != set(NATIVE_MODULES):
        odd = sorted(set(files) ^ expected) or sorted(set(record) ^ set(NATIVE_MODULES))
        return False, (f"the build does not match the list of compiled modules ({', '.join(odd)}"
                       f"): run `make native`"), True, {}
    for module in NATIVE_MODULES:
        source = source_of(module, root)
        if digest(source) != record[module]:
            return False, (f"{source.relative_to(root)} changed since it was compiled: every "
                           f"module runs as Python until `make native` rebuilds"), True, {}
    return True, f"compiled by mypyc ({len(NATIVE_MODULES)} modules)", False, files


class _NativeFinder(importlib.abc.MetaPathFinder):
    """Loads the listed modules and mypyc's shared library from the build."""

    def __init__(self, files: dict[str, Path]) -> None:
        self.files = files

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        compiled = self.files.get(fullname)
        if compiled is None:
            return None
        loader = importlib.machinery.ExtensionFileLoader(fullname, str(compiled))
        return importlib.util.spec_from_file_location(fullname, compiled, loader=loader)


NATIVE, WHY, _stale, _files = decide()
if NATIVE:
    sys.meta_path.insert(0, _NativeFinder(_files))
elif _stale:
    if os.environ.get("JOURNAL_STREAM"):  # a service's stderr, read by journald: a line
        from ecu.systemd import SYSLOG_PRIORITY  # of warning priority (<4>), as its logs

        sys.stderr.write(f"<{SYSLOG_PRIORITY[logging.WARNING]}>clutch: {WHY}\n")
    else:
        warnings.warn(f"clutch: {WHY}", RuntimeWarning, stacklevel=2)
