"""Bus logs through python-can's own writers: candump ``-L`` (``.log``), ASC, BLF, CSV ...
chosen by the file's extension (``can.Logger``), so that ``cantools plot``, ``can.LogReader``,
``candump``'s tools and CANalyzer read them.

* ``write_log(path, frames)``: the frames a virtual-time run carried, stamped with their
  virtual time [s] (the end of each frame's time on the wire).
* ``BusRecorder(bus, path)``: a live bus, every frame with the interface's receive stamp,
  from a client of its own (start it before the nodes to see their address claims).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType

import can

CHANNEL = "clutch"
#: the grid a live log's time origin is put on: the nodes' integration step (0.1 ms), so
#: that stamps written relative to it keep their phase within the step
ORIGIN_GRID_S = 1e-4


def _mark_time_origin(logger: can.Listener, t0_s: float) -> None:
    """An ASC file's stamps are relative to its first event (python-can's ASCWriter takes
    the first frame's stamp as the origin), which loses the phase of every stamp within
    the nodes' 0.1 ms step and with it the exact replay (``sim_bus shadow``): put the
    origin at ``t0_s`` (on that grid) with an event of its own before the first frame."""
    if isinstance(logger, can.ASCWriter):
        logger.log_event("time origin of the stamps", t0_s)


def _message(t_s: float, frame_id: int, data: bytes, channel: str) -> can.Message:
    return can.Message(timestamp=t_s, arbitration_id=frame_id, is_extended_id=frame_id > 0x7FF,
                       data=data, channel=channel, is_rx=True)


def write_log(path: Path | str, frames: Iterable[tuple[float, int, bytes]],
              channel: str = CHANNEL) -> int:
    """Write ``(t_s, frame_id, data)`` frames to ``path``; returns how many."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with can.Logger(str(path)) as logger:  # type: ignore[abstract]
        _mark_time_origin(logger, 0.0)  # virtual time starts at 0
        for t_s, frame_id, data in frames:
            logger.on_message_received(_message(t_s, frame_id, data, channel))
            n += 1
    return n


class BusRecorder:
    """Every frame of a live bus to a log file, from a notifier thread, until ``stop``."""

    def __init__(self, bus: can.BusABC, path: Path | str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.bus = bus
        self.path = Path(path)
        self.logger = can.Logger(str(path))  # type: ignore[abstract]
        _mark_time_origin(self.logger, math.floor(time.time() / ORIGIN_GRID_S) * ORIGIN_GRID_S)
        self.notifier = can.Notifier(bus, [self.logger], timeout=0.05)

    def stop(self) -> None:
        self.notifier.stop()
        self.logger.stop()
        self.bus.shutdown()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
