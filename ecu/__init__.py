"""The clutch ECU: bus contract, parameters, physics, observer, controller, service loop."""
