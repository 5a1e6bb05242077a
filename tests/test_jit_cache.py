"""numba's on-disk cache and the kernels compiled into each other across files: an edited
kernel must never leave a stale compiled caller behind (``ecu.jit.refresh_cache``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ecu.jit import JIT_ENABLED, KERNEL_SOURCES, refresh_cache

ROOT = Path(__file__).resolve().parent.parent


def test_every_module_with_compiled_functions_is_in_the_stamp() -> None:
    """The stamp covers exactly the project's modules that compile through ecu.jit."""
    users = sorted(str(p.relative_to(ROOT)) for pkg in ("ecu", "sim_bus")
                   for p in (ROOT / pkg).glob("*.py")
                   if "from ecu.jit import njit" in p.read_text())
    assert users == sorted(KERNEL_SOURCES)


def _entries(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.glob("*/__pycache__/*.nb?"))


def test_a_changed_kernel_file_removes_the_cache_entries_of_all_of_them(tmp_path: Path) -> None:
    sources = ("a/k1.py", "b/k2.py")
    for name in sources:
        (tmp_path / name).parent.mkdir()
        (tmp_path / name).write_text("x = 1\n")

    def cache(*names: str) -> None:
        for name in names:
            (tmp_path / name).parent.mkdir(exist_ok=True)
            (tmp_path / name).write_bytes(b"")

    cached = ("a/__pycache__/k1.f-1.py311.nbi", "a/__pycache__/k1.f-1.py311.1.nbc",
              "b/__pycache__/k2.g-3.py311.nbi")
    cache(*cached, "a/__pycache__/other.h-1.py311.nbi")
    assert refresh_cache(tmp_path, sources)  # no stamp yet: entries of unknown age go
    assert _entries(tmp_path) == ["a/__pycache__/other.h-1.py311.nbi"]
    cache(*cached)
    assert not refresh_cache(tmp_path, sources)  # nothing changed: the cache stays
    assert len(_entries(tmp_path)) == 4
    (tmp_path / "b/k2.py").write_text("x = 2\n")  # one file changed: all of them go
    assert refresh_cache(tmp_path, sources)
    assert _entries(tmp_path) == ["a/__pycache__/other.h-1.py311.nbi"]


@pytest.mark.skipif(not JIT_ENABLED, reason="numba is not in use (CLUTCH_NO_JIT or absent)")
def test_an_edited_callee_in_another_file_is_compiled_into_its_caller(tmp_path: Path) -> None:
    """Two cached numba functions in two files, the caller compiling the callee in; the
    callee is edited between two runs: with refresh_cache before the import, the second
    run's caller returns the new value."""
    (tmp_path / "callee.py").write_text(
        "import numba\n@numba.njit(cache=True)\ndef f():\n    return 1\n")
    (tmp_path / "caller.py").write_text(
        "import numba\nfrom callee import f\n@numba.njit(cache=True)\ndef g():\n"
        "    return f() * 10\n")
    script = ("import sys\nfrom pathlib import Path\nfrom ecu.jit import refresh_cache\n"
              "refresh_cache(Path(sys.argv[1]), ('callee.py', 'caller.py'))\n"
              "sys.path.insert(0, sys.argv[1])\nimport caller\nprint(caller.g())\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": ""}

    def run() -> str:
        out = subprocess.run([sys.executable, "-c", script, str(tmp_path)], env=env,
                             capture_output=True, text=True, timeout=120, check=True)
        return out.stdout.strip()

    assert run() == "10"
    assert list((tmp_path / "__pycache__").glob("caller.*.nbi"))  # the caller is cached
    (tmp_path / "callee.py").write_text(
        "import numba\n@numba.njit(cache=True)\ndef f():\n    return 2\n")
    assert run() == "20"
