"""Plant emulator, software bus, lock-step co-simulation, scenario runner and reports."""
