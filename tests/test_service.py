"""The ECU as a systemd service: sd_notify on a datagram socket of the test's own, the
watchdog rule, options from a file and the environment, journald log lines, the unit file."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ecu.cliconfig import config_argv
from ecu.params import ParameterError
from ecu.systemd import SdNotifier, ServiceHeartbeat

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def receiver(tmp_path: Path) -> tuple[socket.socket, str]:
    path = str(tmp_path / "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.2)
    return s, path


def test_the_ecu_process_notifies_ready_watchdog_status_and_stopping(tmp_path: Path) -> None:
    sock, path = receiver(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="400000")
    proc = subprocess.Popen([PYTHON, "-m", "ecu", "-i", "virtual", "-c", "svc", "--duration",
                             "2.0", "--no-realtime"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    messages: list[str] = []
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                if proc.poll() is not None:
                    break
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate()
        sock.close()
    assert proc.returncode == 0, err[-2000:]
    assert messages[0].startswith("READY=1\nSTATUS=mode "), messages[:3]
    assert "J1939 address 32 (0x20) claimed" in messages[0]
    pings = [m for m in messages if m == "WATCHDOG=1"]
    # every 0.2 s for about 2 s, on a machine that may stall now and then
    assert 5 <= len(pings) <= 12, messages
    statuses = [m for m in messages[1:] if m.startswith("STATUS=mode")]
    assert statuses  # once a second
    assert messages[-1] == "STOPPING=1\nSTATUS=stopping: valves closed"


def test_no_notify_socket_means_no_notifications_and_a_dead_socket_is_survived(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert not SdNotifier({}).enabled and SdNotifier({}).notify("READY=1") is False
    gone = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert gone.notify("READY=1") is False and gone.notify("WATCHDOG=1") is False
    assert sum("sd_notify" in r.message for r in caplog.records) == 1  # logged once


def test_an_abstract_notify_socket_is_reached() -> None:
    name = f"clutch-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(1.0)
    try:
        assert SdNotifier({"NOTIFY_SOCKET": "@" + name}).notify("READY=1")
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()


def test_the_watchdog_is_withheld_while_the_loop_misses_its_deadlines(tmp_path: Path) -> None:
    sock, path = receiver(tmp_path)
    clock = [0.0]
    counts = [(0, 0)]
    hb = ServiceHeartbeat(SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}),
                          lambda: clock[0], ready=lambda: clock[0] >= 0.1, status=lambda: "ok",
                          counts=lambda: counts[0], period_s=0.001)

    def advance(seconds: float, missed_fraction: float) -> None:
        for _ in range(round(seconds / 0.01)):
            clock[0] += 0.01
            ticks, missed = counts[0]
            counts[0] = (ticks + round(10 * (1 - missed_fraction)),
                         missed + round(10 * missed_fraction))
            hb()

    advance(0.05, 0.0)
    assert not hb.is_ready  # not before the address claim stands
    advance(1.0, 0.0)
    good = hb.watchdog_pings
    assert hb.is_ready and good >= 2 and hb.watchdog_withheld == 0
    advance(1.0, 0.5)  # half the deadlines missed: no ping (but the one then due, if any)
    assert hb.watchdog_pings <= good + 1 and hb.watchdog_withheld >= 1
    advance(1.0, 0.0)
    assert hb.watchdog_pings > good
    sock.close()


def test_options_come_from_the_file_then_the_environment_then_the_command_line(
        tmp_path: Path) -> None:
    from ecu.__main__ import build_parser

    parser = build_parser()
    config = tmp_path / "ecu.yaml"
    config.write_text("channel: can1\naddress: 0x22\nlisten-only: true\n"
                      "set: ['observer.theta0=[5, 9]', controller.hold_enter_m=0.0001]\n")
    env = {"CLUTCH_ECU_ADDRESS": "0x23", "CLUTCH_ECU_CONFIG": str(config)}
    args = parser.parse_args(config_argv(parser, ["--channel", "can2"], env))
    assert args.channel == "can2" and args.address == 0x23 and args.listen_only
    assert args.set == ["observer.theta0=[5, 9]", "controller.hold_enter_m=0.0001"]
    args = parser.parse_args(config_argv(parser, ["--config", str(config)], {}))
    assert args.channel == "can1" and args.address == 0x22
    # a switch the file turns on, the environment or the command line can turn off
    off = {"CLUTCH_ECU_LISTEN_ONLY": "0"}
    assert not parser.parse_args(config_argv(parser, ["--config", str(config)], off)).listen_only
    assert not parser.parse_args(config_argv(
        parser, ["--config", str(config), "--no-listen-only"], {})).listen_only
    with pytest.raises(ParameterError, match="a flag takes true or false"):
        config_argv(parser, [], {"CLUTCH_ECU_LISTEN_ONLY": "maybe"})
    config.write_text("chanel: can1\n")
    with pytest.raises(ParameterError, match=r"ecu.yaml: chanel: not an option"):
        config_argv(parser, ["--config", str(config)], {})
    config.write_text("channel: [a, b]\n")
    with pytest.raises(ParameterError, match="channel: takes one value, not a list"):
        config_argv(parser, ["--config", str(config)], {})
    with pytest.raises(ParameterError, match="CLUTCH_ECU_CHANEL"):
        config_argv(parser, [], {"CLUTCH_ECU_CHANEL": "x"})
    config.write_text("channel: [a\n")
    with pytest.raises(ParameterError, match=r"ecu\.yaml: .*not valid YAML"):
        config_argv(parser, ["--config", str(config)], {})
    # a value of the wrong type or not among the choices names the file or the variable
    config.write_text("watchdog-ms: fast\n")
    with pytest.raises(ParameterError, match=r"ecu\.yaml: watchdog_ms: 'fast' is not a valid float"):
        config_argv(parser, ["--config", str(config)], {})
    with pytest.raises(ParameterError, match=r"CLUTCH_ECU_ON_REQUEST_TIMEOUT: on_request_timeout: "
                       r"'maybe' is not one of close, keep"):
        config_argv(parser, [], {"CLUTCH_ECU_ON_REQUEST_TIMEOUT": "maybe"})


def test_a_timeout_out_of_range_names_where_it_was_set(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """--watchdog-ms 0 is refused naming what the operator wrote: the option, the
    CLUTCH_ECU_ variable or the config file's key (a variable's value was blamed on the
    option, which nobody had typed)."""
    from ecu.__main__ import build_parser, load_with_options

    parser = build_parser()
    config = tmp_path / "ecu.yaml"
    config.write_text("watchdog-ms: 0\n")
    for name in [k for k in os.environ if k.startswith("CLUTCH_ECU_")]:
        monkeypatch.delenv(name)
    cases = (([], {"CLUTCH_ECU_WATCHDOG_MS": "0"}, "CLUTCH_ECU_WATCHDOG_MS"),
             (["--config", str(config)], {}, f"{config}: watchdog-ms"),
             (["--watchdog-ms", "0"], {"CLUTCH_ECU_WATCHDOG_MS": "5"}, "--watchdog-ms"),
             (["--watchdog=0"], {"CLUTCH_ECU_WATCHDOG_MS": "5"}, "--watchdog-ms"))  # abbreviated
    for argv, env, where in cases:
        with monkeypatch.context() as m:
            for name, value in env.items():
                m.setenv(name, value)
            args = parser.parse_args(config_argv(parser, argv))
            with pytest.raises(ParameterError, match=r"safety\.watchdog_s") as info:
                load_with_options(args, argv)
        assert str(info.value).startswith(f"{where}: safety.watchdog_s: "), str(info.value)
        assert str(info.value).endswith("(given: 0.0 ms)")


def test_under_journald_log_lines_carry_a_priority_and_no_timestamp_of_their_own() -> None:
    env = dict(os.environ, JOURNAL_STREAM="8:12345")
    out = subprocess.run([PYTHON, "-m", "ecu", "-i", "virtual", "-c", "jd", "--duration", "0.2",
                          "--no-realtime"], env=env, capture_output=True, text=True, timeout=60)
    lines = [line for line in out.stderr.splitlines() if line]
    assert lines and all(line.startswith(("<6>", "<4>", "<3>")) for line in lines), lines
    assert not any(line[3:7].isdigit() for line in lines)  # no "2026-..." after the prefix
    plain = subprocess.run([PYTHON, "-m", "ecu", "-i", "virtual", "-c", "jd", "--duration", "0.2",
                            "--no-realtime"], capture_output=True, text=True, timeout=60,
                           env={k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"})
    assert plain.stderr.splitlines()[0][:4].isdigit()  # a timestamp on a terminal or in a file


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_the_unit_file_verifies(tmp_path: Path) -> None:
    """``systemd-analyze verify`` also checks that ExecStart's program exists: it is pointed
    at this checkout's clutch-ecu for the check."""
    script = Path(PYTHON).with_name("clutch-ecu")
    if not script.exists():
        pytest.skip("clutch-ecu is not installed in this environment")
    unit = (ROOT / "contrib" / "clutch-ecu.service").read_text()
    assert "Type=notify" in unit and "WatchdogSec=" in unit and "Restart=on-failure" in unit
    assert "LimitRTPRIO=" in unit and "LimitMEMLOCK=" in unit and "User=clutch" in unit
    local = tmp_path / "clutch-ecu.service"
    local.write_text(unit.replace("/opt/clutch-ecu/venv/bin/clutch-ecu", str(script)))
    out = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "clutch-ecu.service" not in out.stderr, out.stderr  # no warning about it either
