"""``make bench``: every benchmark, figures printed side by side (never asserted)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import frame_to_answer
import realtime_bench
import virtual_time


def main() -> int:
    virtual_time.main()
    print()
    frame_to_answer.main([])
    print()
    realtime_bench.main(sys.argv[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
