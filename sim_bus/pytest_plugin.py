"""The pytest plugin (entry point ``pytest11``): a ``clutch_rig`` fixture and two markers.

* ``clutch_rig``: a ``ClutchRig.virtual`` rig, its seed taken from the test's node id (the
  same test always gets the same seed, different tests different ones), closed after the
  test. ``@pytest.mark.clutch_rig(plant=..., ecu=..., observer_initial=..., seed=...)``
  passes keyword arguments to ``ClutchRig.virtual``.
* ``@pytest.mark.clutch_bus``: the fixture is a ``ClutchRig.on_bus`` rig on the bus given by
  ``--clutch-bus`` instead; without that option the test is skipped. The bus is
  ``INTERFACE:CHANNEL@HOST:PORT`` (``socketcand:clutch@127.0.0.1:29536``, the hub),
  ``INTERFACE:CHANNEL`` (``socketcan:vcan0``), or the name of a section of python-can's
  configuration file (``~/.canrc``).

The rig is imported when a test asks for the fixture, so the plugin costs nothing to test
runs that do not use it.
"""

from __future__ import annotations

import inspect
import zlib
from collections.abc import Iterator
from typing import Any

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("clutch-rig")
    group.addoption("--clutch-bus", metavar="BUS", default=None,
                    help="run the tests marked clutch_bus on this bus: "
                    "INTERFACE:CHANNEL@HOST:PORT (socketcand:clutch@127.0.0.1:29536), "
                    "INTERFACE:CHANNEL (socketcan:vcan0) or a ~/.canrc section name")
    group.addoption("--clutch-bus-wait", metavar="S", type=float, default=15.0,
                    help="wait this long for the hub to listen (socketcand) and for the plant and "
                    "the ECU on the bus (default 15 s)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "clutch_bus: run the test's clutch_rig on the bus of "
                            "--clutch-bus (skipped without it)")
    config.addinivalue_line("markers", "clutch_rig(**kwargs): keyword arguments of "
                            "ClutchRig.virtual for the test's clutch_rig")
    spec = config.getoption("--clutch-bus", None)
    if spec:  # a malformed value is the command line's error, said once, before any test
        bus_kwargs(spec)


def bus_kwargs(spec: str) -> dict[str, Any]:
    """python-can arguments of a --clutch-bus value (see the module doc)."""
    if ":" not in spec:
        return {"context": spec}
    interface, _, rest = spec.partition(":")
    channel, at, address = rest.partition("@")
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
    if at:
        host, colon, port = address.rpartition(":")
        if not colon or not port.isdigit():
            raise pytest.UsageError(f"--clutch-bus {spec}: expected INTERFACE:CHANNEL@HOST:PORT")
        kwargs.update(host=host, port=int(port))
        if interface == "socketcand":
            kwargs["tcp_tune"] = True
    return kwargs


def seed_of(nodeid: str) -> int:
    """A test's seed: CRC-32 of its node id."""
    return zlib.crc32(nodeid.encode()) & 0x7FFFFFFF


@pytest.fixture
def clutch_rig(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A ClutchRig: virtual (seeded from the node id), or on --clutch-bus for clutch_bus tests."""
    from sim_bus.rig import ClutchRig

    if request.node.get_closest_marker("clutch_bus") is not None:
        spec = request.config.getoption("--clutch-bus")
        if not spec:
            pytest.skip("a clutch_bus test: give the bus with --clutch-bus")
        from ecu.busconfig import can_bus

        wait_s = request.config.getoption("--clutch-bus-wait")
        import can

        try:  # a bus that is not there, or that python-can cannot open, fails the test with
            bus = can_bus(bus_kwargs(spec), wait_s)  # one line, not a traceback
        except (ConnectionError, can.CanError, OSError, ValueError, ImportError) as exc:
            hint = (" (a ~/.canrc section must name its interface)"
                    if ":" not in spec and "None" in str(exc) else "")
            pytest.fail(f"--clutch-bus {spec}: {type(exc).__name__}: {exc}{hint}",
                        pytrace=False)
        try:
            with ClutchRig.on_bus(bus, wait_s=wait_s,
                                  seed=seed_of(request.node.nodeid)) as rig:
                yield rig
        finally:
            bus.shutdown()
        return
    marker = request.node.get_closest_marker("clutch_rig")
    kwargs = dict(marker.kwargs) if marker is not None else {}
    kwargs.setdefault("seed", seed_of(request.node.nodeid))
    from ecu.params import ParameterError

    problem = None
    try:  # a misspelt argument of the marker (a TypeError inside the rig stays an error)
        inspect.signature(ClutchRig.virtual).bind(**kwargs)
    except TypeError as exc:
        problem = f"{exc}"
    else:
        try:  # a bad value: the rig's error names the key
            rig = ClutchRig.virtual(**kwargs)
        except ParameterError as exc:
            problem = f"{exc}"
    if problem is not None:  # one line, not a traceback
        problem = f"@pytest.mark.clutch_rig: {problem} (the arguments of ClutchRig.virtual)"
        pytest.fail(problem, pytrace=False)
    with rig:
        yield rig
