"""The clutch ECU: bus contract, parameters, physics, observer, controller, service loop."""

from ecu import native as _native  # noqa: F401  (first: decides compiled or Python modules)
