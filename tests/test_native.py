"""The mypyc-compiled per-frame modules (``ecu.native``): the same results as their Python
sources, and never a compiled module whose source has changed since it was built."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ecu import native
from ecu.contract import load_contract
from ecu.jit import KERNEL_SOURCES
from ecu.native import (
    NATIVE,
    NATIVE_MODULES,
    SHARED_LIBRARY,
    build_record,
    decide,
    digest,
    native_dir,
    source_of,
)
from ecu.nativebuild import clean

ROOT = Path(__file__).resolve().parent.parent
SUFFIX = native.importlib.machinery.EXTENSION_SUFFIXES[0]


def _fake_build(root: Path, modules: tuple[str, ...] = NATIVE_MODULES) -> Path:
    """Sources, an (empty: decide only looks) compiled file of each and of the shared
    library in the build directory, the build record; returns the build directory."""
    lib = native_dir(root)
    shutil.rmtree(lib, ignore_errors=True)
    for module in (*modules, SHARED_LIBRARY):
        package, name = module.split(".")
        if module != SHARED_LIBRARY:
            src = source_of(module, root)
            src.parent.mkdir(parents=True, exist_ok=True)
            src.write_text(f"# {module}\n")
        (lib / package).mkdir(parents=True, exist_ok=True)
        (lib / package / f"{name}{SUFFIX}").write_bytes(b"")
    build_record(root).write_text(json.dumps({m: digest(source_of(m, root)) for m in modules}))
    return lib


def test_a_fresh_build_runs_compiled_and_an_edited_source_runs_every_module_as_python(
        tmp_path: Path) -> None:
    _fake_build(tmp_path)
    use, why, stale, files = decide(tmp_path, {})
    assert (use, why, stale) == (True, f"compiled by mypyc ({len(NATIVE_MODULES)} modules)",
                                 False)
    assert set(files) == {*NATIVE_MODULES, SHARED_LIBRARY}
    source_of("ecu.safety", tmp_path).write_text("# edited\n")
    use, why, stale, files = decide(tmp_path, {})
    assert not use and stale and not files
    assert "ecu/safety.py changed since it was compiled" in why


def test_the_environment_switch_and_a_missing_build_run_python(tmp_path: Path) -> None:
    lib = _fake_build(tmp_path)
    assert decide(tmp_path, {"CLUTCH_NO_NATIVE": "1"}) == (False, "CLUTCH_NO_NATIVE=1", False, {})
    assert decide(tmp_path, {"CLUTCH_NO_NATIVE": "0"})[0]
    build_record(tmp_path).unlink()
    assert decide(tmp_path, {})[:2] == (False, "not compiled (no `make native` build)")
    _fake_build(tmp_path)
    (lib / "ecu" / f"_native__mypyc{SUFFIX}").unlink()
    assert decide(tmp_path, {})[:2] == (
        False, "mypyc's shared library is missing (run `make native`)")


def test_a_build_of_another_list_of_modules_runs_python(tmp_path: Path) -> None:
    """A module missing from the build, one in it that is not on the list (the list was
    changed since), or a record of another list: the Python sources, with a warning."""
    lib = _fake_build(tmp_path)
    (lib / "sim_bus" / f"trace{SUFFIX}").unlink()
    use, why, stale, _ = decide(tmp_path, {})
    assert not use and stale and "sim_bus.trace" in why
    _fake_build(tmp_path)
    (lib / "sim_bus" / f"scenario{SUFFIX}").write_bytes(b"")
    use, why, stale, _ = decide(tmp_path, {})
    assert not use and stale and "sim_bus.scenario" in why
    lib = _fake_build(tmp_path, NATIVE_MODULES[1:])
    (lib / "ecu" / f"contract{SUFFIX}").write_bytes(b"")  # compiled, but not in the record
    use, why, stale, _ = decide(tmp_path, {})
    assert not use and stale and "ecu.contract" in why


def test_clean_removes_the_build_and_compiled_files_beside_the_sources(tmp_path: Path) -> None:
    """Compiled files beside a source (where the first builds put them) would be loaded by
    Python's own finder, whatever ecu.native decides: clean removes them too."""
    _fake_build(tmp_path)
    beside = tmp_path / "sim_bus" / f"trace{SUFFIX}"
    beside.write_bytes(b"")
    (tmp_path / "sim_bus" / "trace.abi3.so").write_bytes(b"")  # matched by two suffixes
    removed = clean(tmp_path)
    assert beside in removed and native_dir(tmp_path) in removed
    assert not native_dir(tmp_path).exists() and not list(tmp_path.glob("*/*.so"))


def test_no_compiled_module_locates_files_by_its_own_path() -> None:
    """Compiled, a module's ``__file__`` is not its path (mypyc gives the shared library's
    directory): package data is found with importlib.resources instead."""
    for module in NATIVE_MODULES:
        assert "__file__" not in source_of(module).read_text(), module


def test_no_compiled_module_defines_numba_functions() -> None:
    """mypyc turns functions into builtins, which numba cannot compile."""
    compiled = {str(source_of(m).relative_to(ROOT)) for m in NATIVE_MODULES}
    assert not compiled & set(KERNEL_SOURCES)


def test_a_56_bit_payload_decodes_exactly() -> None:
    """A TP.DT payload of 7 bytes is an int of 56 bits: decoded as a float (as a compiled
    ``float`` variable would) its low bits would be lost."""
    codec = load_contract()["TP_DT_ECU"]
    payload = (1 << 55) + 0x01_0203_0405_0607 + 1
    data = codec.encode({"SequenceNumber": 1, "PacketData": payload})
    value = codec.decode(data)["PacketData"]
    assert isinstance(value, int) and value == payload


LOADED = ("import json, warnings, sys; warnings.simplefilter('always');"
          "import ecu.native as n, importlib;"
          "print(json.dumps({'native': n.NATIVE, 'files': {m: importlib.import_module(m).__file__"
          " for m in n.NATIVE_MODULES}}))")


def _loaded(cwd: Path, **env: str) -> tuple[dict[str, object], str]:
    done = subprocess.run([sys.executable, "-c", LOADED], cwd=cwd, capture_output=True,
                          text=True, timeout=120, env={**os.environ, **env})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout), done.stderr


@pytest.mark.skipif(not NATIVE, reason=f"the compiled modules are not in use: {native.WHY}")
def test_a_process_loads_the_compiled_modules_or_with_the_switch_their_sources() -> None:
    compiled, _ = _loaded(ROOT)
    assert compiled["native"] is True
    files = compiled["files"]
    assert isinstance(files, dict)
    assert all(str(native_dir()) in f and f.endswith(".so") for f in files.values()), files
    plain, _ = _loaded(ROOT, CLUTCH_NO_NATIVE="1")
    assert plain["native"] is False
    assert plain["files"] == {m: str(source_of(m)) for m in NATIVE_MODULES}


@pytest.mark.skipif(not NATIVE, reason=f"the compiled modules are not in use: {native.WHY}")
def test_a_process_with_an_edited_source_runs_every_module_from_its_source(
        tmp_path: Path) -> None:
    """A copy of the packages and of their build; one listed source edited: every listed
    module comes from its .py in that copy, and the warning names the file."""
    for package in ("ecu", "sim_bus", "dbc"):
        shutil.copytree(ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(native_dir(), native_dir(tmp_path))
    unchanged, _ = _loaded(tmp_path, PYTHONPATH=str(tmp_path))
    assert unchanged["native"] is True  # the copy's own build, as it stands
    with source_of("ecu.safety", tmp_path).open("a") as f:
        f.write("# edited\n")
    edited, stderr = _loaded(tmp_path, PYTHONPATH=str(tmp_path))
    assert edited["native"] is False
    assert edited["files"] == {m: str(source_of(m, tmp_path)) for m in NATIVE_MODULES}
    assert "ecu/safety.py changed since it was compiled" in stderr
    # under journald (a service), the warning is one line of warning priority
    _, journal = _loaded(tmp_path, PYTHONPATH=str(tmp_path), JOURNAL_STREAM="8:12345")
    line, = [x for x in journal.splitlines() if "changed since it was compiled" in x]
    assert line.startswith("<4>clutch: ecu/safety.py changed since it was compiled"), journal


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


def test_the_plant_and_fault_names_take_numpy_scalars() -> None:
    """Compiled, an ``int`` or ``bool`` annotation refuses numpy's scalars (a seed drawn
    with ``rng.integers``): the plant and fault_names take them, with the same result."""
    import numpy as np

    from ecu.params import load_parameters
    from ecu.safety import fault_names
    from sim_bus.plant import ClutchPlant

    params = load_parameters()
    a = ClutchPlant(params, seed=np.int64(3), noise=np.bool_(True), y0_m=0.004)
    b = ClutchPlant(params, seed=3, noise=True, y0_m=0.004)
    for k in range(20):
        a.do_step(k * 1e-3, 1e-3)
        b.do_step(k * 1e-3, 1e-3)
    assert a.y_measured == b.y_measured
    assert fault_names(np.int64(3)) == fault_names(3) == ["POSITION_TIMEOUT", "POSITION_E2E"]
