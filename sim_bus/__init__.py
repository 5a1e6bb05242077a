"""Plant emulator, software bus, lock-step co-simulation, scenario runner and reports."""

import ecu.native  # noqa: F401  (first: decides compiled or Python modules)
