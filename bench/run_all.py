"""``make bench``: every benchmark, figures printed side by side (never asserted)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import virtual_time


def main() -> int:
    virtual_time.main()
    return 0


if __name__ == "__main__":
    sys.exit(main())
