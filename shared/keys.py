"""The Zenoh key space of Valun: every key is built here and documented in
docs/messages.md. All keys are rooted at ``valun/<scenario>/``: the scenario's name
(``valun_bay``), which names one deployment's key space; a mission of that scenario
(``--mission-id``, the numbered searches of the day) shares it.

State streams (flow field, m snapshot, statuses, clock, latest fix/telemetry) also have a
"latest value" queryable on the same key, so a late joiner can ``get`` the current state.
"""
from __future__ import annotations

ROOT = "valun"


class Keys:
    """Key builder for one scenario's key space ``valun/<scenario>/``."""

    def __init__(self, scenario: str) -> None:
        if not scenario or any(c in scenario for c in "/*$?#"):
            raise ValueError(f"bad scenario name {scenario!r}")
        self.scenario = scenario
        self.base = f"{ROOT}/{scenario}"

    # drifters (land unit gateway) -> DrifterFix
    def drifter_fix(self, drifter_id: int | str = "*") -> str:
        return f"{self.base}/drifters/{drifter_id}/fix"

    # flow-fit (remote workstation) -> FlowField
    @property
    def flow_field(self) -> str:
        return f"{self.base}/flow/field"

    # GCS -> FieldSnapshot
    @property
    def field_snapshot(self) -> str:
        return f"{self.base}/gcs/field"

    # GCS -> UavCommand
    def uav_command(self, uav_id: int | str = "*") -> str:
        return f"{self.base}/uav/{uav_id}/command"

    # UAV agent -> UavTelemetry
    def uav_telemetry(self, uav_id: int | str = "*") -> str:
        return f"{self.base}/uav/{uav_id}/telemetry"

    # UAV agent -> ImageCapture
    def uav_capture(self, uav_id: int | str = "*") -> str:
        return f"{self.base}/uav/{uav_id}/capture"

    # detector -> Detection
    def detection(self, uav_id: int | str = "*") -> str:
        return f"{self.base}/detections/{uav_id}"

    # every service -> ServiceStatus
    def status(self, service: str = "*") -> str:
        return f"{self.base}/status/{service}"

    # liveliness token of a running service instance
    def alive(self, service: str = "*", instance: str = "*") -> str:
        return f"{self.base}/alive/{service}/{instance}"

    # gateway (weather station MWV/MWD), operator (valun wind set), forecast -> WindEstimate
    def wind(self, source: str = "*") -> str:
        return f"{self.base}/weather/wind/{source}"

    # supervisor -> ClockState
    @property
    def clock(self) -> str:
        return f"{self.base}/clock"

    # sea simulator (simulation only) -> SeaTruth
    @property
    def sim_truth(self) -> str:
        return f"{self.base}/sim/truth"

    # sea simulator queryable: current truth field on request (GridSpec query -> FlowField)
    @property
    def sim_current(self) -> str:
        return f"{self.base}/sim/current"

    # operator (web) -> OperatorAction; owners reply with ActionAck on action_ack
    def operator_action(self, owner: str = "*") -> str:
        return f"{self.base}/operator/{owner}/action"

    @property
    def action_ack(self) -> str:
        return f"{self.base}/operator/ack"

    @property
    def everything(self) -> str:
        return f"{self.base}/**"
