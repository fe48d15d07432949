"""Zenoh key expressions of the rig, all in one place: ``rig/<rig_id>/<producer>/<signal>``."""

from __future__ import annotations

from dataclasses import dataclass

from . import msgs

PREFIX = "rig"


@dataclass(frozen=True)
class Keys:
    """Every key expression of one rig instance."""

    rig_id: str

    def _k(self, producer: str, signal: str) -> str:
        return f"{PREFIX}/{self.rig_id}/{producer}/{signal}"

    @property
    def all(self) -> str:
        """Everything this rig publishes (what the logger records)."""
        return f"{PREFIX}/{self.rig_id}/**"

    @property
    def mocap_frame(self) -> str:
        return self._k("mocap", "frame")

    @property
    def vehicle_telemetry(self) -> str:
        return self._k("vehicle", "telemetry")

    @property
    def vehicle_truth(self) -> str:
        return self._k("vehicle", "truth")

    @property
    def command(self) -> str:
        return self._k("controller", "command")

    @property
    def controller_state(self) -> str:
        return self._k("controller", "state")

    @property
    def run_control(self) -> str:
        return self._k("orchestrator", "control")

    @property
    def estop(self) -> str:
        """Emergency stop from the orchestrator (a VehicleCommand), e.g. when the controller died."""
        return self._k("orchestrator", "estop")

    @property
    def run_offer(self) -> str:
        """The orchestrator's queryable: the :class:`~rigcore.msgs.RunOffer` of the run that is starting."""
        return self._k("orchestrator", "offer")

    def agent_alive(self, host: str, agent_id: str = "*") -> str:
        """The token of an agent of ``host`` (:mod:`rigcore.agent`), one key per agent so that a second
        agent of a host is seen; ``agent_id`` ``*``: any agent of it (``host`` ``*``: of any host)."""
        return f"{PREFIX}/{self.rig_id}/alive/agent/{host}/{agent_id}"

    @property
    def agents_prefix(self) -> str:
        """What every agent's token starts with."""
        return f"{PREFIX}/{self.rig_id}/alive/agent/"

    @property
    def clock_tick(self) -> str:
        return self._k("clock", "tick")

    def tick_done(self, service: str) -> str:
        return self._k(service, "tick_done")

    @property
    def tick_done_any(self) -> str:
        return f"{PREFIX}/{self.rig_id}/*/tick_done"

    def status(self, service: str) -> str:
        return self._k(service, "status")

    def event(self, service: str) -> str:
        return self._k(service, "event")

    def alive(self, service: str) -> str:
        """Liveliness token of a service (declared once it is fully wired)."""
        return f"{PREFIX}/{self.rig_id}/alive/{service}"

    @property
    def alive_any(self) -> str:
        return f"{PREFIX}/{self.rig_id}/alive/*"

    @property
    def alive_all(self) -> str:
        """Every liveliness token of the rig: its services' and its orchestrators'."""
        return f"{PREFIX}/{self.rig_id}/alive/**"

    def orchestrator_alive(self, run_id: str) -> str:
        """The token of run ``run_id``'s orchestrator: a run's services live while it does. One key per
        run, so a service never takes another run's orchestrator (on a router several attach to) for
        its own."""
        return f"{PREFIX}/{self.rig_id}/alive/orchestrator/{run_id}"


# What message each signal carries: the logger and replay pick decoders from here.
SIGNAL_TYPES: dict[str, type[msgs.Msg]] = {
    "mocap/frame": msgs.MocapFrame,
    "vehicle/telemetry": msgs.VehicleTelemetry,
    "vehicle/truth": msgs.PlantTruth,
    "controller/command": msgs.VehicleCommand,
    "controller/state": msgs.ControllerState,
    "orchestrator/control": msgs.RunControl,
    "orchestrator/estop": msgs.VehicleCommand,
    "orchestrator/offer": msgs.RunOffer,
    "clock/tick": msgs.ClockTick,
}
"""Fixed signals; ``*/tick_done``, ``*/status`` and ``*/event`` carry TickDone, ServiceStatus, RunEvent."""


def type_for_key(key: str) -> type[msgs.Msg] | None:
    """The message type a rig key carries, or None for an unknown key."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != PREFIX:
        return None
    producer, signal = parts[2], parts[3]
    t = SIGNAL_TYPES.get(f"{producer}/{signal}")
    if t is not None:
        return t
    return {"tick_done": msgs.TickDone, "status": msgs.ServiceStatus, "event": msgs.RunEvent}.get(signal)
