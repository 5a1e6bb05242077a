"""Listen-only: the whole ECU on a live bus, deciding every sample and transmitting nothing.

``ListenOnlyNode`` wraps an ``EcuNode`` for the wall-clock runner: every frame goes to the
node as usual (positions, requests, pressures; the node arms on the bus's own Enable edge),
every tick too, and whatever the node would send is written to a log instead (candump
``-L`` by default, python-can's ``Logger``: any extension it knows) and never returned to
the runner. There is no J1939 address claim either: a listening node has no address.

Agreement: each ValveCommand seen on the bus (the controlling ECU's answer to the position
frame before it) is compared with this node's own decision for that frame, taken when that
position frame arrived (frames are handled in bus order, so the decision is always there
first). ``agreement_pct`` = equal (supply, exhaust) pairs / compared pairs.

The node's observer hears its own decisions, as when it is in control: the figure says how
well this ECU, with its parameters, would have done the controlling ECU's job sample by
sample; after a disagreement the two estimates may part for a while.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import can

from ecu.contract import BusContract, Frame, FrameError
from ecu.j1939 import pgn_of
from ecu.node import EcuNode

log = logging.getLogger("ecu.listen")


@dataclass
class ListenSummary:
    transmitted: int              # always 0: the proof is in the runner's frames_out too
    would_be_frames: int          # frames the ECU decided to send, logged instead
    not_logged: int               # longer than 8 bytes (a DM1 of 2+ DTCs): counted only
    compared: int                 # bus ValveCommands paired with this ECU's decision
    agreed: int
    agreement_pct: float | None
    first_disagreement: dict[str, object] | None
    log_file: str | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)

    def format(self) -> str:
        pct = "n/a" if self.agreement_pct is None else f"{self.agreement_pct:.2f} %"
        text = (f"listen-only: {self.transmitted} frames transmitted; {self.would_be_frames} "
                f"would-be frames logged to {self.log_file or '(no log)'}; valve commands "
                f"agreed with the bus's on {self.agreed} of {self.compared} samples ({pct})")
        if self.first_disagreement:
            d = self.first_disagreement
            text += (f"; first disagreement at {d['t_s']:.4f} s: (supply, exhaust) this ECU "
                     f"{d['ours']}, the bus {d['bus']}")
        return text


class ListenOnlyNode:
    """An ``EcuNode`` that transmits nothing (see the module doc); the runner's Node."""

    def __init__(self, inner: EcuNode, contract: BusContract, log_path: Path | str | None,
                 channel: str = "listen", time_offset_s: float = 0.0) -> None:
        """``time_offset_s``: added to the node's times in the log (the runner's clock to
        Unix time, so that the log lines up with other logs of the bus)."""
        self.inner = inner
        self.time_offset_s = time_offset_s
        self.period_s = inner.period_s
        self.valve_codec = contract["ValveCommand"]
        self.valve_pgn = pgn_of(self.valve_codec.frame_id)
        self.position_pgn = pgn_of(contract["ClutchPosition"].frame_id)
        self.channel = channel
        self.log_path = None if log_path is None else Path(log_path)
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.logger = (None if self.log_path is None
                       else can.Logger(str(self.log_path)))  # type: ignore[abstract]
        self.would_be_frames = 0
        self.not_logged = 0
        self.compared = 0
        self.agreed = 0
        self.first_disagreement: dict[str, object] | None = None
        self.internal_errors = 0
        self._decision: tuple[bool, bool] | None = None

    def _capture(self, frames: list[Frame], t_s: float, decision: bool = False) -> list[Frame]:
        """Log what the node would send; ``decision``: these answer a position frame, and
        their ValveCommand is the decision a recorded one is compared with (the closed
        frames of a tick, the watchdog's while no sample comes, are not: a log without
        position frames would otherwise agree on every closed command)."""
        for frame_id, data in frames:
            self.would_be_frames += 1
            if decision and pgn_of(frame_id) == self.valve_pgn:
                v = self.valve_codec.decode(data)
                self._decision = (bool(v["SupplyValve"]), bool(v["ExhaustValve"]))
            if len(data) > 8 or self.logger is None:
                self.not_logged += 1
                continue
            try:
                self.logger.on_message_received(can.Message(
                    timestamp=t_s + self.time_offset_s, arbitration_id=frame_id,
                    is_extended_id=True, data=data, channel=self.channel))
            except Exception as exc:  # a full disk must not end the ECU: stop logging
                log.error("listen-only log %s failed (%s): not logging any more",
                          self.log_path, exc)
                self.not_logged += 1
                self._close_log()
        return []

    def _close_log(self) -> None:
        logger, self.logger = self.logger, None
        if logger is not None:
            try:
                logger.stop()
            except Exception as exc:
                log.error("closing the listen-only log %s failed: %s", self.log_path, exc)

    def _compare(self, data: bytes, t_s: float) -> None:
        try:
            v = self.valve_codec.decode(data)
        except FrameError:
            return
        bus = (bool(v["SupplyValve"]), bool(v["ExhaustValve"]))
        if self._decision is None:
            return
        self.compared += 1
        if bus == self._decision:
            self.agreed += 1
        elif self.first_disagreement is None:
            self.first_disagreement = {"t_s": t_s, "ours": self._decision, "bus": bus}
            log.info("first disagreement at %.4f s: this ECU %s, the bus %s", t_s,
                     self._decision, bus)
        self._decision = None

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[Frame]:
        try:
            if pgn_of(frame_id) == self.valve_pgn:
                self._compare(data, t_s)
                return []
            now = t_s if now_s is None else now_s
            self._capture(self.inner.on_frame(frame_id, data, t_s, now_s), now,
                          decision=pgn_of(frame_id) == self.position_pgn)
        except Exception:  # nothing ends the listening ECU; and it never transmits
            self.internal_errors += 1
            log.exception("listen-only: error on frame 0x%08X", frame_id)
        return []

    def on_tick(self, t_s: float) -> list[Frame]:
        try:
            self._capture(self.inner.on_tick(t_s), t_s)
        except Exception:
            self.internal_errors += 1
            log.exception("listen-only: error on the tick at %.6f s", t_s)
        return []

    def on_stop(self, t_s: float) -> list[Frame]:
        try:
            self._capture(self.inner.on_stop(t_s), t_s)
        except Exception:
            self.internal_errors += 1
            log.exception("listen-only: error at stop")
        self._close_log()
        return []

    def summary(self) -> ListenSummary:
        pct = None if not self.compared else 100.0 * self.agreed / self.compared
        return ListenSummary(0, self.would_be_frames, self.not_logged, self.compared, self.agreed,
                             pct, self.first_disagreement,
                             None if self.log_path is None else str(self.log_path))
