"""Build or remove the mypyc-compiled modules (``ecu.native``), and say which code runs.

    python -m ecu.nativebuild build     # compile ecu.native.NATIVE_MODULES into build/native/lib
    python -m ecu.nativebuild clean     # remove that build
    python -m ecu.nativebuild status    # compiled or Python, and why
    python -m ecu.nativebuild sources   # the listed sources (the Makefile's dependencies)

``make native`` (a step of ``make test``, ``make demo``, ``make bench`` and ``make fuzz``)
runs ``build`` when a listed source is newer than the build. It needs a C compiler and
mypy (a test dependency); without them the build fails with a message and the Python
sources run. Two builds at once are not supported (they share ``build/native``).
"""

from __future__ import annotations

import importlib.machinery
import json
import os
import shutil
import sys
from pathlib import Path

from ecu.native import (
    GROUP_NAME,
    NATIVE_MODULES,
    PACKAGES,
    ROOT,
    build_record,
    decide,
    digest,
    native_dir,
    source_of,
)


def build(root: Path = ROOT) -> None:
    """Compile ``NATIVE_MODULES`` with mypyc into ``build/native/lib``; record the digests
    of the sources as they were read for it."""
    from mypyc.build import mypycify
    from setuptools import setup

    clean(root)  # a half-finished build is no build
    digests = {m: digest(source_of(m, root)) for m in NATIVE_MODULES}  # before compiling
    lib = native_dir(root)
    cwd = Path.cwd()
    os.chdir(root)
    try:
        paths = [str(source_of(m, root).relative_to(root)) for m in NATIVE_MODULES]
        setup(name="clutch-native", ext_modules=mypycify(
            paths, opt_level="3", group_name=GROUP_NAME, target_dir="build/native/c",
            verbose=False), script_args=["-q", "build_ext", "--build-lib", str(lib),
                                         "--build-temp", "build/native/temp"])
    finally:
        os.chdir(cwd)
    build_record(root).write_text(json.dumps(digests, indent=1) + "\n")


def in_tree_files(root: Path = ROOT) -> list[Path]:
    """Compiled modules beside the sources (where builds before 2026-12-15 10:00 put them:
    Python's own finder would load them, so ``clean`` removes them)."""
    return sorted({p for package in PACKAGES for suffix in importlib.machinery.EXTENSION_SUFFIXES
                   for p in (root / package).glob(f"*{suffix}")})


def clean(root: Path = ROOT) -> list[Path]:
    """Remove the build (and compiled modules beside the sources, if any); return what went."""
    removed = in_tree_files(root)
    for p in removed:
        p.unlink()
    lib = native_dir(root)
    if lib.exists():
        removed.append(lib)
        shutil.rmtree(lib)
    return removed


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    command = args[0] if args else "status"
    if command == "build":
        try:
            build()
        except (Exception, SystemExit) as exc:  # no C compiler, a module mypyc refuses
            print(f"ecu.nativebuild: compiling with mypyc failed ({type(exc).__name__}: {exc}); "
                  "the Python sources run instead", file=sys.stderr)
            return 1
        print(f"ecu.nativebuild: {decide()[1]}")
        return 0
    if command == "clean":
        for p in clean():
            print(f"removed {p.relative_to(ROOT)}")
        return 0
    if command == "sources":  # for the Makefile's dependencies
        print(" ".join(str(source_of(m).relative_to(ROOT)) for m in NATIVE_MODULES))
        return 0
    if command == "status":
        native, why, _, _ = decide()
        print(("compiled: " if native else "Python: ") + why)
        return 0
    print("usage: python -m ecu.nativebuild build|clean|status|sources", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
