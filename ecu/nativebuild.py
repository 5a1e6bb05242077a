"""Build or remove the mypyc-compiled modules (``ecu.native``), and say which code runs.

    python -m ecu.nativebuild build     # compile ecu.native.NATIVE_MODULES in place
    python -m ecu.nativebuild clean     # remove them
    python -m ecu.nativebuild status    # compiled or Python, and why

``make native`` (a step of ``make test``, ``make demo`` and ``make bench``) runs ``build``
when a listed source is newer than the build. It needs a C compiler and mypy (a test
dependency); without them the build fails with a message and the Python sources run.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ecu.native import (
    BUILD_RECORD,
    GROUP_NAME,
    NATIVE_MODULES,
    ROOT,
    compiled_files,
    decide,
    digest,
    source_of,
)


def build(root: Path = ROOT) -> None:
    """Compile ``NATIVE_MODULES`` with mypyc into the source tree; record their digests."""
    from mypyc.build import mypycify
    from setuptools import setup

    cwd = Path.cwd()
    os.chdir(root)
    try:
        clean(root)  # a half-finished build is no build; nor is a module left off the list
        paths = [str(source_of(m, root).relative_to(root)) for m in NATIVE_MODULES]
        setup(name="clutch-native", ext_modules=mypycify(
            paths, opt_level="3", group_name=GROUP_NAME, target_dir="build/native",
            verbose=False), script_args=["-q", "build_ext", "--inplace",
                                         "--build-temp", "build/native/temp"])
        BUILD_RECORD.write_text(json.dumps(
            {m: digest(source_of(m, root)) for m in NATIVE_MODULES}, indent=1) + "\n")
    finally:
        os.chdir(cwd)


def clean(root: Path = ROOT) -> list[Path]:
    """Remove every compiled module of the packages (the group's shared library too, and
    any left from an older list) and the build record."""
    removed = compiled_files(root)
    for p in removed:
        p.unlink()
    record = root / BUILD_RECORD.relative_to(ROOT)
    if record.exists():
        record.unlink()
        removed.append(record)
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
        native, why, _ = decide()
        print(("compiled: " if native else "Python: ") + why)
        return 0
    print("usage: python -m ecu.nativebuild build|clean|status|sources", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
