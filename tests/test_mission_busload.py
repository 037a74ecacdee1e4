"""The bus load of a mission window (services/mission/busload.py): per key class, per UAV,
the GCS's command cadence and the agents' telemetry rate, from a recorded mission."""
import pytest

from services.mission.busload import bus_load, per_uav_class, telemetry_hz_expected
from services.mission.record import MissionRecord, key_class
from shared.messages import UavCommand, UavTelemetry


def test_key_classes_fold_ids_and_per_uav_service_names():
    assert key_class("valun/kvarner/uav/12/telemetry") == "uav/*/telemetry"
    assert key_class("valun/kvarner/drifters/3/fix") == "drifters/*/fix"
    assert key_class("valun/kvarner/status/uav-agent-16") == "status/uav-agent-*"
    assert key_class("valun/kvarner/status/flow-fit") == "status/flow-fit"
    assert key_class("valun/kvarner/detections/2") == "detections/*"
    assert per_uav_class("uav/*/command") and per_uav_class("status/sim-uav-*") and per_uav_class("detections/*")
    assert not per_uav_class("drifters/*/fix") and not per_uav_class("gcs/field")


def test_telemetry_rate_is_capped_in_wall_time():
    assert telemetry_hz_expected(1.0) == pytest.approx(2.0)
    assert telemetry_hz_expected(10.0) == pytest.approx(1.0)    # at most 10 per wall second


def _tel(uid, t):
    return UavTelemetry(uid, t, 44.6, 14.5, 75.0, 90.0, 8.0, 1.0, 1000.0, "GUIDED", True, state="SEARCH")


def test_window_rates_per_uav_cadence_and_telemetry():
    rec = MissionRecord()
    t0 = 1000.0
    # before the window: counted in the totals, not in the window
    rec.add("valun/s/uav/1/telemetry", _tel(1, t0 - 1.0), 100)
    rec.mark("a", wall_s=50.0, mission_s=t0)
    for k in range(120):                       # 60 mission s of 2 Hz telemetry, both UAVs
        for uid in (1, 2):
            rec.add(f"valun/s/uav/{uid}/telemetry", _tel(uid, t0 + 0.5 * k), 100)
    for k in range(20):                        # commands every 3 s; UAV 2 misses one
        for uid in (1, 2):
            if uid == 2 and k == 10:
                continue
            rec.add(f"valun/s/uav/{uid}/command", UavCommand(uid, t0 + 3.0 * k, k, "search", 90.0, 8.0), 40)
    rec.add("valun/s/gcs/field", object(), 5000)
    rec.mark("b", wall_s=80.0, mission_s=t0 + 60.0)   # 30 wall s: scale 2
    out = bus_load(rec, rec.marks["a"], rec.marks["b"], [1, 2], 3.0)
    assert out["window"] == {"wall_s": 30.0, "mission_s": 60.0, "scale": 2.0}
    tel = out["key_classes"]["uav/*/telemetry"]
    assert tel["per_uav"] and tel["msgs_per_s"] == pytest.approx(240 / 30)
    assert tel["msgs_per_s_per_uav"] == pytest.approx(4.0) and tel["msgs_per_mission_s_per_uav"] == pytest.approx(2.0)
    assert tel["bytes_per_s_per_uav"] == pytest.approx(400.0)
    assert "per_uav" not in out["key_classes"]["gcs/field"]
    assert out["key_classes"]["gcs/field"]["bytes_per_s"] == pytest.approx(5000 / 30, abs=0.1)
    # per UAV: its telemetry and commands (39 commands of 40 bytes for 2 UAVs)
    assert out["per_uav"]["bytes_per_s"] == pytest.approx((24000 + 39 * 40) / 30 / 2, abs=0.1)
    c = out["commands"]
    assert c["per_uav"] == {"1": 20, "2": 19} and c["expected_per_uav"] == 20.0
    assert c["interval_mission_s"]["median"] == 3.0 and c["interval_mission_s"]["max"] == 6.0
    t = out["telemetry"]
    assert t["hz_expected"] == 2.0 and t["hz_mission_per_uav"] == {"1": 2.0, "2": 2.0}
    assert t["gap_mission_s"]["max"] == pytest.approx(0.5)
