"""Every message Valun exchanges, and its one msgpack codec.

Units and frames are in the field names: ``_s`` seconds (``t_s`` is mission time, UTC
Unix seconds), ``_m`` metres, ``_mps`` m/s, ``_deg`` degrees, ``lat``/``lon`` WGS84
degrees, ``x_m``/``y_m`` the mission's ENU frame (shared.geo), ``ve``/``vn`` east/north.
Headings and courses are degrees clockwise from true north.

Wire format (version ``CODEC_VERSION``): a msgpack map ``{"v": 1, "type": <class name>,
"data": {field: value}}``. numpy arrays travel as ``{"__nd__": 1, "dtype": "<f4",
"shape": [...], "data": <raw little-endian bytes>}``. ``decode`` raises ``DecodeError``
for anything that is not a valid message; services log and count it.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import msgpack
import numpy as np

CODEC_VERSION = 1


class DecodeError(ValueError):
    """A payload that is not a valid Valun message (corrupt, unknown type, wrong fields)."""


# --------------------------------------------------------------------------------------
# Enumerations of string fields: each member IS its string (StrEnum), so the wire format
# is the plain string, the codec is unchanged and old payloads decode. Decoded fields are
# plain strings, equal to their members (compare with ``==``/``in``, never ``is``); a
# value not listed (a newer sender's) is not a decode error.
# --------------------------------------------------------------------------------------

class DrifterRole(StrEnum):
    """DrifterFix.role: what the flow fit uses the drifter for."""
    FIT = "fit"
    VALIDATION = "validation"
    UNKNOWN = "unknown"


class FlowStatus(StrEnum):
    """FlowField.status."""
    OK = "ok"
    INSUFFICIENT_DRIFTERS = "insufficient_drifters"
    FAILED = "failed"
    STALE = "stale"


class FlightMode(StrEnum):
    """UavTelemetry.mode: the autopilot's flight mode (ArduPilot names; others pass as str)."""
    GUIDED = "GUIDED"
    LOITER = "LOITER"
    RTL = "RTL"
    LAND = "LAND"


class UavAction(StrEnum):
    """UavCommand.action: what the GCS orders a UAV for one control step."""
    SEARCH = "search"
    HOLD = "hold"
    RETURN = "return"
    RESUME = "resume"
    LAND = "land"


class UavMode(StrEnum):
    """The GCS's mode of a UAV (services.gcs UavState.mode; the gcs status detail "uavs")."""
    SEARCH = "search"
    RETURN = "return"
    LANDED = "landed"
    HOLD = "hold"
    LOST = "lost"


class DetectionClass(StrEnum):
    """Detection.cls."""
    TARGET = "target"
    DRIFTER = "drifter"
    BOAT = "boat"


class ServiceState(StrEnum):
    """ServiceStatus.state."""
    STARTING = "starting"
    RUNNING = "running"
    DEGRADED = "degraded"
    STOPPING = "stopping"


class OperatorVerb(StrEnum):
    """OperatorAction.action: what the operator asks of the owner named in the key."""
    SEND_HOME = "send_home"
    PAUSE = "pause"
    RESUME = "resume"
    SET_LEEWAY_CATEGORY = "set_leeway_category"
    CONFIRM_DETECTION = "confirm_detection"
    REJECT_DETECTION = "reject_detection"


ENUMS: tuple[type[StrEnum], ...] = (DrifterRole, FlowStatus, FlightMode, UavAction, UavMode, DetectionClass,
                                    ServiceState, OperatorVerb)


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------

@dataclass
class GridSpec:
    """A regular ENU grid (see shared.domain for indexing): cell (j, i) spans
    x0_m + i*cell_m east, y0_m + j*cell_m north."""

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int


@dataclass
class DrifterFix:
    """One accepted AIS position report of a drifter (land unit gateway)."""

    drifter_id: int
    mmsi: int
    t_s: float                 # time of the fix (UTC Unix s)
    lat: float
    lon: float
    x_m: float                 # ENU
    y_m: float
    sog_mps: float             # speed over ground as reported
    cog_deg: float             # course over ground as reported
    ve_mps: float              # from SOG/COG
    vn_mps: float
    ve_track_mps: float = math.nan   # from successive positions (NaN for the first fix)
    vn_track_mps: float = math.nan
    role: DrifterRole = DrifterRole.FIT.value
    msg_type: int = 18
    received_wall_s: float = 0.0


@dataclass
class FlowField:
    """A fitted surface current on a grid, valid from t_valid_s for T_u."""

    t_valid_s: float
    grid: GridSpec
    u_mps: np.ndarray          # float32 [ny, nx] eastward; 0 on land
    v_mps: np.ndarray          # float32 [ny, nx] northward
    status: FlowStatus = FlowStatus.OK.value
    detail: str = ""
    E_d_mps: float = math.nan          # RMS velocity error at the fitting drifters
    validation_error_mps: float = math.nan
    S_m: float = math.nan              # mean drift position error, all drifters
    S_validation_m: float = math.nan
    D_m2s: float = math.nan            # diffusion coefficient for the m field
    evaluations: int = 0
    wall_s: float = 0.0
    n_fit: int = 0
    n_validation: int = 0
    b: np.ndarray = field(default_factory=lambda: np.zeros(0))   # fitted control values
    window: int = 0
    # uncertainty (empty [0, 0] when the method gives none): 1-sigma spread of u and v
    # (m/s) and the per-cell diffusion coefficient for the m field (m^2/s), all float32
    # [ny, nx] on ``grid`` like u_mps; D_m2s stays the scalar (paper) coefficient
    u_std_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    v_std_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    D_field_m2s: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    # how D grows with the field's age past T_u (shared.drift.diffusion_growth): the
    # exponent p of <r^2> ~ age^p measured from the RMS drift errors at T_u and at the lag
    # S_lag_s (S_lag_rms_m: of the field published S_lag_s ago, about flow.growth_lag_s);
    # 2 (ballistic) and NaN until a field that old exists
    D_growth_exponent: float = 2.0
    S_lag_s: float = math.nan
    S_lag_rms_m: float = math.nan
    # how D grows with the time since m's release when a new field arrives every T_u
    # (shared.drift.diffusion_factor): the exponent p_seq measured from the fitting drifters'
    # leave-one-drifter-out errors summed along their paths through the fields published over
    # the last S_lag_s (each drifter's exponent, averaged: flow.sequence_pooling; the RMS
    # K-window error S_sequence_rms_m); 1 (the
    # default: successive fields' errors independent, no growth) in a message that does not
    # measure it; the flow fit publishes 2 (ballistic) and NaN until it has the fields
    D_sequence_exponent: float = 1.0
    S_sequence_rms_m: float = math.nan


@dataclass
class FieldSnapshot:
    """The undetected-target probability m (downsampled) and the survey accomplishment."""

    t_s: float
    grid: GridSpec
    m: np.ndarray              # float32 [ny, nx], probability per cell
    eta: float                 # 1 - integral(m) - mass_out
    mass_out: float            # mass that drifted out of the domain
    expected_found: float      # expected number of targets found
    D_m2s: float
    captures_applied: int = 0


@dataclass
class UavTelemetry:
    uav_id: int
    t_s: float
    lat: float
    lon: float
    alt_m: float               # above mean sea level / take-off (relative)
    heading_deg: float
    speed_mps: float
    battery_frac: float        # 0..1
    battery_remaining_s: float
    mode: FlightMode           # the autopilot mode; modes not listed pass as str
    armed: bool
    link_quality: float = 1.0  # 0..1, fraction of expected MAVLink messages received
    state: str = ""            # agent state machine state
    seq: int = 0
    late: bool = False         # delivered from the journal after an outage


@dataclass
class UavCommand:
    """A GCS order for one UAV, valid for one control step."""

    uav_id: int
    t_s: float
    seq: int
    action: UavAction
    course_deg: float = 0.0
    speed_mps: float = 0.0
    altitude_m: float = 75.0
    waypoint_lat: float = math.nan     # look-ahead waypoint
    waypoint_lon: float = math.nan


@dataclass
class ImageCapture:
    """One CAMERA_IMAGE_CAPTURED of a UAV with the image footprint on the sea."""

    uav_id: int
    capture_id: str            # "<uav>-<image_index>", unique per mission
    image_index: int
    t_s: float
    lat: float
    lon: float
    alt_m: float
    q_wxyz: np.ndarray         # attitude quaternion (body to NED), float64 [4]
    heading_deg: float
    success: bool
    file_url: str = ""
    footprint_latlon: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [4, 2]
    late: bool = False


@dataclass
class Detection:
    capture_id: str
    uav_id: int
    t_s: float
    cls: DetectionClass
    score: float
    box_px: np.ndarray         # float32 [4] x_min, y_min, x_max, y_max in the original image
    lat: float = math.nan
    lon: float = math.nan
    image: str = ""


@dataclass
class ServiceStatus:
    service: str
    instance: str
    t_s: float
    state: ServiceState
    counters: dict[str, int] = field(default_factory=dict)
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class SeaTruth:
    """Simulation only: where everything really is, for scoring."""

    t_s: float
    drifter_ids: np.ndarray    # int32 [n]
    drifter_xy_m: np.ndarray   # float64 [n, 2] ENU
    target_ids: np.ndarray     # int32 [k]
    target_xy_m: np.ndarray    # float64 [k, 2] ENU
    target_deployment: str = ""


@dataclass
class ClockState:
    """Mission clock: mission time = t0_mission_s + scale * (wall - t0_wall_s)."""

    t0_wall_s: float
    t0_mission_s: float
    scale: float
    paused: bool = False


@dataclass
class OperatorAction:
    """An operator's order from the GCS map (send home, pause, resume, confirm...)."""

    action_id: str
    action: OperatorVerb       # send_home | pause | resume | set_leeway_category | confirm_detection | reject_detection
    target: str = ""           # uav id or detection id
    t_s: float = 0.0
    operator: str = ""


@dataclass
class ActionAck:
    action_id: str
    ok: bool
    by: str
    detail: str = ""
    t_s: float = 0.0


@dataclass
class WindEstimate:
    """A 10 m wind estimate for the GCS's leeway, from a source a field team has: the
    land unit's weather station (NMEA 0183 MWV/MWD through the gateway, ``station``),
    the operator (``operator``), or a CF NetCDF forecast (``forecast``)."""

    t_s: float                 # time the estimate is for (UTC Unix s)
    source: str                # station | operator | forecast
    speed_mps: float           # wind speed
    from_deg: float            # direction the wind blows FROM, clockwise from true north
    sigma_mps: float = math.nan  # error per ENU component (NaN: the GCS assumes [search] wind_sigma_mps)
    detail: str = ""


MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (GridSpec, DrifterFix, FlowField, FieldSnapshot, UavTelemetry, UavCommand, ImageCapture,
                Detection, ServiceStatus, SeaTruth, ClockState, OperatorAction, ActionAck, WindEstimate)
}


# --------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------

def _pack_value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v).reshape(v.shape)  # ascontiguousarray makes 0-d arrays 1-d
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder not in ("|", "<", "=") or a.dtype.byteorder == "=" else a.dtype
        a = a.astype(dt, copy=False)
        return {"__nd__": 1, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {"__msg__": type(v).__name__, "data": {f.name: _pack_value(getattr(v, f.name)) for f in dataclasses.fields(v)}}
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, dict):
        return {k: _pack_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_pack_value(x) for x in v]
    return v


def _unpack_value(v: Any) -> Any:
    if isinstance(v, dict):
        if v.get("__nd__") == 1:
            try:
                dt = np.dtype(v["dtype"])
                if dt.hasobject:
                    raise DecodeError("object arrays are not allowed")
                shape = tuple(int(s) for s in v["shape"])
                arr = np.frombuffer(v["data"], dtype=dt)
                return arr.reshape(shape).copy()
            except DecodeError:
                raise
            except Exception as exc:  # wrong size, bad dtype string, ...
                raise DecodeError(f"bad array: {exc}") from exc
        if "__msg__" in v:
            return _build(v["__msg__"], v.get("data"))
        return {k: _unpack_value(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_unpack_value(x) for x in v]
    return v


def _build(type_name: Any, data: Any) -> Any:
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {type_name!r}")
    if not isinstance(data, dict):
        raise DecodeError(f"{type_name}: data is not a map")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise DecodeError(f"{type_name}: unknown fields {sorted(unknown)}")
    try:
        obj = cls(**{k: _unpack_value(x) for k, x in data.items()})
    except TypeError as exc:  # missing required fields
        raise DecodeError(f"{type_name}: {exc}") from exc
    _check_types(obj)
    return obj


_NUMERIC = (int, float)


def _check_types(obj: Any) -> None:
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        h = hints[f.name]
        ok = True
        if h is float:
            ok = isinstance(v, _NUMERIC) and not isinstance(v, bool)
            if ok:
                object.__setattr__(obj, f.name, float(v))
        elif h is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif h is bool:
            ok = isinstance(v, bool)
        elif h is str:
            ok = isinstance(v, str)
        elif isinstance(h, type) and issubclass(h, enum.StrEnum):
            ok = isinstance(v, str)  # decoded as the plain string; it compares equal to its member
        elif h is np.ndarray:
            ok = isinstance(v, np.ndarray)
        elif isinstance(h, type) and dataclasses.is_dataclass(h):
            ok = isinstance(v, h)
        if not ok:
            is_enum = isinstance(h, type) and issubclass(h, enum.StrEnum)
            want = f"str ({h.__name__})" if is_enum else getattr(h, "__name__", h)
            raise DecodeError(f"{type(obj).__name__}.{f.name}: expected {want}, got {type(v).__name__}")


def encode(msg: Any) -> bytes:
    """Message dataclass -> versioned msgpack bytes."""
    if type(msg).__name__ not in MESSAGE_TYPES:
        raise TypeError(f"not a Valun message: {type(msg).__name__}")
    body = {f.name: _pack_value(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    return msgpack.packb({"v": CODEC_VERSION, "type": type(msg).__name__, "data": body}, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview, expect: type | None = None) -> Any:
    """Versioned msgpack bytes -> message dataclass. Raises DecodeError on anything else;
    with ``expect``, also when the message is of another type."""
    try:
        env = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:
        raise DecodeError(f"not msgpack: {exc}") from exc
    if not isinstance(env, dict) or "type" not in env or "data" not in env:
        raise DecodeError("not a Valun envelope")
    if env.get("v") != CODEC_VERSION:
        raise DecodeError(f"unsupported codec version {env.get('v')!r}")
    msg = _build(env["type"], env["data"])
    if expect is not None and not isinstance(msg, expect):
        raise DecodeError(f"expected {expect.__name__}, got {type(msg).__name__}")
    return msg


def to_jsonable(msg: Any) -> Any:
    """A JSON-friendly view of a message (arrays as lists, or a summary when large)."""
    if isinstance(msg, np.ndarray):
        if msg.size <= 64:
            return np.where(np.isfinite(msg), msg, None).tolist() if msg.dtype.kind == "f" else msg.tolist()
        return {"shape": list(msg.shape), "dtype": msg.dtype.str, "min": float(np.nanmin(msg)) if msg.size else None,
                "max": float(np.nanmax(msg)) if msg.size else None}
    if dataclasses.is_dataclass(msg) and not isinstance(msg, type):
        out = {"type": type(msg).__name__}
        out.update({f.name: to_jsonable(getattr(msg, f.name)) for f in dataclasses.fields(msg)})
        return out
    if isinstance(msg, float) and not math.isfinite(msg):
        return None
    if isinstance(msg, dict):
        return {k: to_jsonable(v) for k, v in msg.items()}
    if isinstance(msg, (list, tuple)):
        return [to_jsonable(v) for v in msg]
    if isinstance(msg, (np.floating, np.integer)):
        return msg.item()
    return msg
