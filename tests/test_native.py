"""The mypyc-compiled per-frame modules (``ecu.native``): the same results as their Python
sources, and never a compiled module whose source has changed since it was built."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ecu import native
from ecu.contract import load_contract
from ecu.jit import KERNEL_SOURCES
from ecu.native import (
    BUILD_RECORD,
    GROUP_NAME,
    NATIVE,
    NATIVE_MODULES,
    compiled_files,
    decide,
    digest,
    source_of,
)
from ecu.nativebuild import clean

ROOT = Path(__file__).resolve().parent.parent


def _fake_build(root: Path, modules: tuple[str, ...] = NATIVE_MODULES) -> None:
    """Sources, a compiled file beside each (empty: decide only looks), the shared library,
    the build record."""
    for module in (*modules, GROUP_NAME + "__mypyc"):
        src = source_of(module, root)
        src.parent.mkdir(parents=True, exist_ok=True)
        src.write_text(f"# {module}\n")
        for suffix in native.importlib.machinery.EXTENSION_SUFFIXES[:1]:
            src.with_name(src.stem + suffix).write_bytes(b"")
    record = root / BUILD_RECORD.relative_to(ROOT)
    record.write_text(json.dumps({m: digest(source_of(m, root)) for m in modules}))
    source_of(GROUP_NAME + "__mypyc", root).unlink()  # the shared library has no source


def test_a_fresh_build_runs_compiled_and_an_edited_source_runs_every_module_as_python(
        tmp_path: Path) -> None:
    _fake_build(tmp_path)
    assert decide(tmp_path, {}) == (True, f"compiled by mypyc ({len(NATIVE_MODULES)} modules)",
                                    False)
    source_of("ecu.safety", tmp_path).write_text("# edited\n")
    use, why, stale = decide(tmp_path, {})
    assert not use and stale
    assert "ecu/safety.py changed since it was compiled" in why


def test_the_environment_switch_and_a_missing_build_run_python(tmp_path: Path) -> None:
    _fake_build(tmp_path)
    assert decide(tmp_path, {"CLUTCH_NO_NATIVE": "1"}) == (False, "CLUTCH_NO_NATIVE=1", False)
    assert decide(tmp_path, {"CLUTCH_NO_NATIVE": "0"})[0]
    (tmp_path / BUILD_RECORD.relative_to(ROOT)).unlink()
    assert decide(tmp_path, {})[:2] == (False, "not compiled (no `make native` build)")
    _fake_build(tmp_path)
    for ext in source_of("sim_bus.trace", tmp_path).parent.glob("trace.*.so"):
        ext.unlink()  # one module's compiled file missing
    assert decide(tmp_path, {})[:2] == (False, "sim_bus.trace is not compiled (run `make native`)")


def test_a_missing_shared_library_runs_python(tmp_path: Path) -> None:
    _fake_build(tmp_path)
    for lib in compiled_files(tmp_path):
        if lib.name.startswith("_native__mypyc"):
            lib.unlink()
    assert decide(tmp_path, {})[:2] == (
        False, "mypyc's shared library is missing (run `make native`)")


def test_clean_removes_every_compiled_module_also_one_left_off_the_list(tmp_path: Path) -> None:
    """A module taken off NATIVE_MODULES must not keep loading its old compiled file."""
    _fake_build(tmp_path)
    stray = tmp_path / "sim_bus" / "scenario.cpython-311-x86_64-linux-gnu.so"
    stray.write_bytes(b"")
    (tmp_path / "sim_bus" / "scenario.abi3.so").write_bytes(b"")  # matched by two suffixes
    before = compiled_files(tmp_path)
    assert stray in before and len(before) == len(set(before))
    removed = clean(tmp_path)
    assert compiled_files(tmp_path) == [] and stray in removed
    assert not (tmp_path / BUILD_RECORD.relative_to(ROOT)).exists()


def test_no_compiled_module_locates_files_by_its_own_path() -> None:
    """Compiled, a module's ``__file__`` is not its path (mypyc gives the shared library's
    directory): package data is found with importlib.resources instead."""
    for module in NATIVE_MODULES:
        assert "__file__" not in source_of(module).read_text(), module


def test_no_compiled_module_defines_numba_functions() -> None:
    """mypyc turns functions into builtins, which numba cannot compile."""
    compiled = {str(source_of(m).relative_to(ROOT)) for m in NATIVE_MODULES}
    assert not compiled & set(KERNEL_SOURCES)


def test_the_modules_loaded_are_the_ones_decided() -> None:
    """Compiled: every listed module came from its compiled file; else from its source."""
    import importlib

    for module in NATIVE_MODULES:
        path = Path(importlib.import_module(module).__file__ or "")
        assert (path.suffix == ".so") is NATIVE, (module, path)


def test_a_56_bit_payload_decodes_exactly() -> None:
    """A TP.DT payload of 7 bytes is an int of 56 bits: decoded as a float (as a compiled
    ``float`` variable would) its low bits would be lost."""
    codec = load_contract()["TP_DT_ECU"]
    payload = (1 << 55) + 0x01_0203_0405_0607 + 1
    data = codec.encode({"SequenceNumber": 1, "PacketData": payload})
    value = codec.decode(data)["PacketData"]
    assert isinstance(value, int) and value == payload


@pytest.mark.skipif(not NATIVE, reason=f"the compiled modules are not in use: {native.WHY}")
@pytest.mark.parametrize("scenario", ["faults/drop-position-random", "faults/stall-actuator",
                                      "faults/corrupt-request"])
def test_compiled_and_python_modules_give_the_same_run_bit_for_bit(
        tmp_path: Path, scenario: str) -> None:
    """A faulted scenario (random lost position frames; a stalled actuator; corrupted
    requests) run by the compiled modules and by their Python sources: the same report
    and the same bus, frame for frame."""
    runs = []
    for off in ("0", "1"):
        env = {**os.environ, "CLUTCH_NO_NATIVE": off}
        out, log = tmp_path / f"r{off}.json", tmp_path / f"r{off}.log"
        done = subprocess.run([sys.executable, "-m", "sim_bus", "run", scenario,
                               "--report", str(out), "--log", str(log)], env=env,
                              capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert done.returncode in (0, 1), done.stderr
        report = json.loads(out.read_text())
        report.pop("timing")
        runs.append((report, log.read_text()))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] == runs[1][1]
    assert len(runs[0][1].splitlines()) > 1000
