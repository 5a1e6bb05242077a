"""Listen-only in virtual time: a second ECU on the bus decides every sample beside the
controlling one, transmits nothing, and says how often the two agreed."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import can

from ecu.contract import load_contract
from ecu.core import EcuCore
from ecu.listen import ListenOnlyNode
from ecu.node import EcuNode
from ecu.params import ParameterSet
from sim_bus.cosim import run_cosimulation
from sim_bus.scenario import load_scenario, scenario_parameters

ROOT = Path(__file__).resolve().parent.parent


def listen_beside(tmp_path: Path, listener_params: ParameterSet | None = None
                  ) -> tuple[ListenOnlyNode, list[tuple[float, str, int, bytes]], EcuNode]:
    scenario = load_scenario(ROOT / "scenarios" / "fig3-perturbed.yaml")
    plant, ecu = scenario_parameters(scenario)
    init = scenario.observer_initial
    assert init is not None
    core = EcuCore(listener_params or ecu, init.theta, init.D)
    listener = ListenOnlyNode(EcuNode(core, load_contract()), load_contract(),
                              tmp_path / "listen.log")
    result = run_cosimulation(scenario, plant, ecu, extra_nodes={"listen": listener},
                              record_frames=True)
    listener.on_stop(scenario.duration_s)
    return listener, result.frames, result.ecu_node


def test_a_listen_only_ecu_beside_the_controlling_one_sends_nothing_and_agrees_exactly(
        tmp_path: Path) -> None:
    listener, frames, controlling = listen_beside(tmp_path)
    assert not [f for f in frames if f[1] == "listen"]  # nothing on the bus
    s = listener.summary()
    # the same ECU, parameters and frames with the same times: the same decision every sample
    assert s.compared >= controlling.counters.positions - 2
    assert s.agreed == s.compared and s.agreement_pct == 100.0
    assert s.first_disagreement is None
    assert listener.inner.counters.armings == 1  # armed on the bus's own Enable edge
    # its would-be frames are in the log, readable by python-can
    logged = list(can.LogReader(str(tmp_path / "listen.log")))
    valve_id = load_contract()["ValveCommand"].frame_id
    opened = [m for m in logged if m.arbitration_id == valve_id and m.data[1] & 0x30]
    assert len(logged) == s.would_be_frames - s.not_logged and opened


def test_a_listen_only_ecu_with_other_gains_disagrees_and_says_where_first(tmp_path: Path) -> None:
    scenario = load_scenario(ROOT / "scenarios" / "fig3-perturbed.yaml")
    _, ecu = scenario_parameters(scenario)
    other = replace(ecu, controller=replace(ecu.controller,
                                            hold_enter_m=3 * ecu.controller.hold_enter_m))
    listener, _, _ = listen_beside(tmp_path, other)
    s = listener.summary()
    assert s.compared > 1000 and s.agreed < s.compared
    assert s.first_disagreement is not None and s.first_disagreement["t_s"] > 0.0
    assert "first disagreement" in s.format()


def test_a_failing_log_does_not_end_the_listening_ecu(tmp_path: Path) -> None:
    class FullDisk:
        def on_message_received(self, _msg: can.Message) -> None:
            raise OSError(28, "No space left on device")

        def stop(self) -> None:
            pass

    scenario = load_scenario(ROOT / "scenarios" / "fig3-nominal.yaml")
    plant, ecu = scenario_parameters(scenario)
    listener = ListenOnlyNode(EcuNode(EcuCore(ecu), load_contract()), load_contract(),
                              tmp_path / "listen.log")
    listener.logger.stop()  # type: ignore[union-attr]
    listener.logger = FullDisk()  # type: ignore[assignment]
    run_cosimulation(replace(scenario, duration_s=0.3), plant, ecu,
                     extra_nodes={"listen": listener})
    s = listener.summary()
    assert s.compared > 250 and s.not_logged == s.would_be_frames  # it kept deciding
    assert listener.internal_errors == 0 and listener.logger is None
