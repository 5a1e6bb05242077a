"""Shadow replay: a bus log played into the ECU in virtual time, its valve commands compared
with the recorded ones.

``python -m sim_bus shadow LOG`` reads any log python-can reads (candump ``-L``, ASC, BLF,
TRC, CSV, ...), takes the frames the ECU reads (ClutchPosition, PositionRequest and
PressureSensor, by PGN and source address at any priority) with their recorded timestamps,
and feeds them to a fresh ECU node (``ecu.listen.ListenOnlyNode``: it transmits nothing),
with its 1 ms ticks on the log's clock. Each recorded ValveCommand of the ECU's address is
compared with the node's decision for the position frame before it.

Exactness: the ECU's decisions depend only on the frames and their receive times while it
keeps up (``ecu.node``), so a log recorded from this ECU with the same parameters replays
to the same valve commands, sample for sample: 100 % for a virtual-time log, and for a
real-time one recorded while the ECU kept up. Where the recorded answer to a position frame
came more than a sample period after it (the ECU was stalled), the replay times that answer
at the recorded ValveCommand's timestamp, which is close to, not exactly, when the stalled
ECU handled it; where the ECU's ticks did something (a watchdog trip, a request timeout),
their phase on the ECU's clock is not in the log. Both can make a sample disagree. So
can a log whose stamps are relative to its first frame (python-can's ASC writer): the
stamps' phase within the 0.1 ms integration step is then lost (candump ``-L`` logs keep
the absolute stamps).

The report (``--report``): ``agreement_pct``, ``compared``, ``agreed``, the first
disagreement (its time, this ECU's and the recorded valves, the frames around it, the
estimates then), and the estimates every 10 ms (``estimates``: ``t_s``, ``y_hat_mm``,
``v_hat_m_s``, ``p_a_hat_kpa``, ``p_b_hat_kpa``, ``theta1_hat``, ``theta2_hat``,
``d_hat``, ``mode``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from ecu.contract import BusContract, FrameError, load_contract
from ecu.core import EcuCore, Feedback
from ecu.j1939 import pgn_of
from ecu.listen import ListenOnlyNode
from ecu.node import EcuNode
from ecu.params import ParameterSet

INPUTS = ("ClutchPosition", "PositionRequest", "PressureSensor")
CONTEXT_FRAMES = 6        # log frames either side of the first disagreement
ESTIMATES_EVERY_S = 0.01


def read_log(path: Path | str) -> list[can.Message]:
    """Every data frame of a log, in time order (the file's order among equal stamps)."""
    try:
        messages = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    except Exception as exc:  # python-can's parsers of a damaged file raise what they meet
        # (OSError, ValueError, struct.error, zlib.error, BLFParseError, ...): all the file's
        raise ValueError(f"{path}: cannot read the log: {type(exc).__name__}: {exc}") from exc
    if not messages:
        raise ValueError(f"{path}: no CAN frames in the log")
    return sorted(messages, key=lambda m: m.timestamp)


def _describe(contract: BusContract, m: can.Message, t_s: float) -> dict[str, Any]:
    codec = contract.by_frame_id(m.arbitration_id)
    entry: dict[str, Any] = {"t_s": round(t_s, 6), "id": f"0x{m.arbitration_id:08X}",
                             "data": bytes(m.data).hex()}
    if codec is not None:
        entry["message"] = codec.name
        try:
            entry["signals"] = {k: (round(v, 6) if isinstance(v, float) else v)
                                for k, v in codec.decode(bytes(m.data)).items()}
        except FrameError as exc:
            entry["error"] = str(exc)
    return entry


def shadow(messages: Sequence[can.Message], params: ParameterSet,
           theta0: Sequence[float] | None = None, d0: float | None = None,
           feedback: Feedback = Feedback.OBSERVER, contract: BusContract | None = None,
           ecu_address: int | None = None) -> dict[str, Any]:
    """Replay ``messages`` into a fresh ECU node; the report (see the module doc)."""
    contract = contract or load_contract()
    node = EcuNode(EcuCore(params, None if theta0 is None else tuple(theta0), d0, feedback),
                   contract)
    listener = ListenOnlyNode(node, contract, None)
    period = node.period_s
    inputs = {contract[n].frame_id & 0x03FFFFFF for n in INPUTS}
    valve_pgn = pgn_of(contract["ValveCommand"].frame_id)
    ecu_sa = contract.node_address("ClutchECU") if ecu_address is None else ecu_address
    # the log's clock, shifted by whole 0.1 ms so that the node's ticks keep their phase
    offset = math.floor(messages[0].timestamp * 1e4) / 1e4
    times = [m.timestamp - offset for m in messages]
    kinds: list[str | None] = []
    for m in messages:
        if m.arbitration_id & 0x03FFFFFF in inputs:
            kinds.append("input")
        elif pgn_of(m.arbitration_id) == valve_pgn and m.arbitration_id & 0xFF == ecu_sa:
            kinds.append("valves")
        else:
            kinds.append(None)
    # when each position frame's recorded answer came (a late one: the ECU was stalled)
    answer_at: dict[int, float] = {}
    position_id = contract["ClutchPosition"].frame_id & 0x03FFFFFF
    pending: int | None = None
    for i, m in enumerate(messages):
        if kinds[i] == "input" and m.arbitration_id & 0x03FFFFFF == position_id:
            pending = i
        elif kinds[i] == "valves" and pending is not None:
            answer_at[pending] = times[i]
            pending = None
    estimates: dict[str, list[float]] = {k: [] for k in (
        "t_s", "y_hat_mm", "v_hat_m_s", "p_a_hat_kpa", "p_b_hat_kpa", "theta1_hat",
        "theta2_hat", "d_hat", "mode")}
    next_tick = math.floor(times[0] / period) * period
    next_estimate = next_tick
    first_index: int | None = None
    fed = 0

    def tick_until(t: float) -> None:
        nonlocal next_tick, next_estimate
        while next_tick < t - 1e-12:  # frames at a tick's time go first, as on the bus
            listener.on_tick(next_tick)
            if next_tick >= next_estimate - 1e-9:
                est = node.core.estimates()
                theta = (*est.theta, math.nan, math.nan)
                for key, value in (("t_s", next_tick), ("y_hat_mm", est.y_m * 1e3),
                                   ("v_hat_m_s", est.v_m_s), ("p_a_hat_kpa", est.p_a_pa * 1e-3),
                                   ("p_b_hat_kpa", est.p_b_pa * 1e-3), ("theta1_hat", theta[0]),
                                   ("theta2_hat", theta[1]), ("d_hat", est.d_n_s_per_m),
                                   ("mode", float(node.mode()))):
                    estimates[key].append(round(float(value), 6))
                next_estimate += ESTIMATES_EVERY_S
            next_tick = round(next_tick + period, 9)

    for i, m in enumerate(messages):
        kind = kinds[i]
        if kind is None:
            continue
        t = times[i]
        tick_until(t)
        data = bytes(m.data)
        if kind == "valves":
            before = listener.first_disagreement
            listener.on_frame(m.arbitration_id, data, t)
            if before is None and listener.first_disagreement is not None:
                first_index = i
            continue
        fed += 1
        answer = answer_at.get(i)
        now = answer if answer is not None and answer - t > period else None
        listener.on_frame(m.arbitration_id, data, t, now)
    tick_until(times[-1])
    summary = listener.summary()
    first: dict[str, Any] | None = None
    if summary.first_disagreement is not None and first_index is not None:
        d: dict[str, Any] = summary.first_disagreement
        lo, hi = max(0, first_index - CONTEXT_FRAMES), first_index + CONTEXT_FRAMES + 1
        k = next((j for j, t in enumerate(estimates["t_s"]) if t >= float(d["t_s"]) - 0.01), None)
        first = {"t_s": round(float(d["t_s"]), 6), "this_ecu": list(d["ours"]),
                 "recorded": list(d["bus"]),
                 "context": [_describe(contract, messages[j], times[j])
                             for j in range(lo, min(hi, len(messages)))],
                 "estimates": ({key: v[k] for key, v in estimates.items()} if k is not None
                               else None)}
    return {
        "frames": len(messages), "fed": fed, "compared": summary.compared,
        "agreed": summary.agreed,
        "agreement_pct": None if summary.agreement_pct is None else round(summary.agreement_pct, 4),
        "first_disagreement": first, "time_offset_s": offset,
        "ecu": node.counters.as_dict(), "estimates": estimates,
    }


def format_shadow(report: dict[str, Any]) -> str:
    pct = report["agreement_pct"]
    text = (f"shadow: {report['fed']} input frames of {report['frames']} replayed; valve "
            f"commands agreed with the recorded ones on {report['agreed']} of "
            f"{report['compared']} samples ({'n/a' if pct is None else f'{pct:.2f} %'})")
    d = report["first_disagreement"]
    if d:
        log_t = d["t_s"] + report["time_offset_s"]
        text += (f"\n  first disagreement at {d['t_s']:.4f} s (log time {log_t:.6f}): "
                 f"(supply, exhaust) this ECU {tuple(d['this_ecu'])}, recorded "
                 f"{tuple(d['recorded'])}")
    return text


def write_shadow_plot(report: dict[str, Any], messages: Sequence[can.Message],
                      path: Path | str, contract: BusContract | None = None) -> None:
    """Position (measured), the estimates, and the valve commands, this ECU's against the
    recorded ones."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_bus.report import style_axes

    contract = contract or load_contract()
    offset = report["time_offset_s"]
    pos, valve = contract["ClutchPosition"], contract["ValveCommand"]
    t_pos, y_pos, t_valve, supply, exhaust = [], [], [], [], []
    for m in messages:
        pgn = pgn_of(m.arbitration_id)
        try:
            if pgn == pgn_of(pos.frame_id):
                t_pos.append(m.timestamp - offset)
                y_pos.append(pos.decode(bytes(m.data))["PistonPosition"])
            elif pgn == pgn_of(valve.frame_id):
                v = valve.decode(bytes(m.data))
                t_valve.append(m.timestamp - offset)
                supply.append(v["SupplyValve"])
                exhaust.append(v["ExhaustValve"])
        except FrameError:
            continue
    est = report["estimates"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    axes[0].plot(t_pos, y_pos, lw=0.8, label="measured (log)")
    axes[0].plot(est["t_s"], est["y_hat_mm"], lw=0.8, label="ŷ (replay)")
    axes[0].set_ylabel("position [mm]")
    axes[1].plot(est["t_s"], est["p_a_hat_kpa"], lw=0.8, label="p̂_A")
    axes[1].plot(est["t_s"], est["p_b_hat_kpa"], lw=0.8, label="p̂_B")
    axes[1].set_ylabel("pressure [kPa]")
    axes[2].step(t_valve, supply, where="post", lw=0.8, label="supply (recorded)")
    axes[2].step(t_valve, [-e for e in exhaust], where="post", lw=0.8, label="-exhaust (recorded)")
    d = report["first_disagreement"]
    if d:
        for ax in axes:
            ax.axvline(d["t_s"], color="r", lw=0.6, ls="--")
    axes[2].set_ylabel("valves")
    axes[3].plot(est["t_s"], est["theta1_hat"], lw=0.8, label="θ̂1")
    axes[3].plot(est["t_s"], est["theta2_hat"], lw=0.8, label="θ̂2")
    axes[3].set_ylabel("θ̂")
    axes[3].set_xlabel("time [s] (log time minus the offset)")
    pct = report["agreement_pct"]
    axes[0].set_title(f"shadow replay: valve commands agreed on "
                      f"{'n/a' if pct is None else f'{pct:.2f} %'} of {report['compared']} samples")
    style_axes(fig, axes)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
