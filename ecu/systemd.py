"""Running as a systemd service: the sd_notify protocol, the watchdog, and journald logs.

The protocol (sd_notify(3)): newline-separated ``KEY=VALUE`` assignments in one datagram to
the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading "@" is Linux's abstract
namespace). Nothing is sent when the variable is not set, and a failed send is logged once
and never stops the ECU. No library: the protocol is one ``sendto``.

``ServiceHeartbeat`` is called by the wall-clock runner after every tick:

* ``READY=1`` once the bus is open and the J1939 address claim stands (at once for a
  listen-only ECU, which claims nothing), with the first ``STATUS=``;
* ``WATCHDOG=1`` every half of ``$WATCHDOG_USEC`` while the loop keeps its deadlines: in
  that half-interval at most ``max_missed_fraction`` (10 %) of the deadlines were skipped.
  A loop that stalls or keeps missing sends nothing, and systemd's ``WatchdogSec=`` ends
  and restarts the service;
* ``STATUS=`` once a second: mode, active faults, the address;
* ``STOPPING=1`` from ``stopping()`` when the service shuts down.

Under journald (``$JOURNAL_STREAM`` is set) log lines carry no timestamp of their own (the
journal stamps each line) and start with the syslog priority ``<N>``, which journald reads
as the line's level.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable, Mapping

log = logging.getLogger("ecu.systemd")

SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4,
                   logging.INFO: 6, logging.DEBUG: 7}


class SdNotifier:
    """Sends sd_notify messages to ``$NOTIFY_SOCKET``; a no-op when it is not set."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + path[1:] if path.startswith("@") else path
        watchdog_usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_s: float | None = None
        if watchdog_usec.isdigit() and int(watchdog_usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(watchdog_usec) * 1e-6
        self._socket: socket.socket | None = None
        self._failed = False
        self.dropped = 0
        self.sent: list[str] = []  # what went out (the last few), for the summary and tests

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, *assignments: str) -> bool:
        if not self.address or self._failed:
            return False
        message = "\n".join(assignments)
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._socket.setblocking(False)  # called from the 1 ms loop: never wait
            self._socket.sendto(message.encode(), self.address)
        except BlockingIOError:
            self.dropped += 1  # systemd's queue is full: this one is lost, the next may go
            return False
        except OSError as exc:
            self._failed = True
            log.warning("sd_notify to %r failed (%s): no more notifications", self.address, exc)
            return False
        self.sent = [*self.sent[-20:], message]
        return True

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


class ServiceHeartbeat:
    """READY, WATCHDOG and STATUS from the runner's loop (see the module doc)."""

    def __init__(self, notifier: SdNotifier, now: Callable[[], float],
                 ready: Callable[[], bool], status: Callable[[], str],
                 counts: Callable[[], tuple[int, int]], period_s: float,
                 status_period_s: float = 1.0, max_missed_fraction: float = 0.1) -> None:
        """``ready``: the address claim stands; ``status``: the STATUS= text; ``counts``:
        the runner's (ticks served, deadlines missed) so far; ``period_s``: its tick period."""
        self.notifier = notifier
        self.now = now
        self.ready = ready
        self.status = status
        self.counts = counts
        self.period_s = period_s
        self.status_period_s = status_period_s
        self.max_missed_fraction = max_missed_fraction
        self.is_ready = False
        self.watchdog_pings = 0
        self.watchdog_withheld = 0
        self._next_status = 0.0
        self._next_watchdog = 0.0
        self._last_counts = (0, 0)

    def __call__(self) -> None:
        if not self.notifier.enabled:
            return
        t = self.now()
        if not self.is_ready:
            if not self.ready():
                return
            self.is_ready = True
            self.notifier.notify("READY=1", f"STATUS={self.status()}")
            self._next_status = t + self.status_period_s
            self._last_counts = self.counts()
            half = (self.notifier.watchdog_s or 0.0) / 2
            self._next_watchdog = t + half
            if half:
                self.notifier.notify("WATCHDOG=1")
                self.watchdog_pings += 1
            return
        if t >= self._next_status:
            self.notifier.notify(f"STATUS={self.status()}")
            self._next_status = t + self.status_period_s
        watchdog_s = self.notifier.watchdog_s
        if watchdog_s and t >= self._next_watchdog:
            ticks, missed = self.counts()
            d_ticks, d_missed = ticks - self._last_counts[0], missed - self._last_counts[1]
            self._last_counts = (ticks, missed)
            self._next_watchdog = t + watchdog_s / 2
            if d_ticks > 0 and d_missed <= self.max_missed_fraction * (d_ticks + d_missed):
                self.notifier.notify("WATCHDOG=1")
                self.watchdog_pings += 1
            else:
                self.watchdog_withheld += 1
                log.warning("watchdog withheld: %d of %d deadlines missed in the last %.2f s",
                            d_missed, d_ticks + d_missed, watchdog_s / 2)

    def stopping(self) -> None:
        self.notifier.notify("STOPPING=1", "STATUS=stopping: valves closed")


class JournalFormatter(logging.Formatter):
    """``<priority>name: message`` for journald (which stamps the time itself)."""

    def __init__(self, prefix: str) -> None:
        super().__init__(f"{prefix} %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        priority = SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{priority}>" + super().format(record)


def configure_logging(level: str, prefix: str, env: Mapping[str, str] | None = None) -> None:
    """Log to stderr: with timestamps on a terminal or in a file, without (and with syslog
    priorities) under journald."""
    env = os.environ if env is None else env
    handler = logging.StreamHandler()
    if env.get("JOURNAL_STREAM"):
        handler.setFormatter(JournalFormatter(prefix))
    else:
        handler.setFormatter(logging.Formatter(f"%(asctime)s {prefix} %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
