"""NMEA 0183 wind sentences of the land unit's weather station: parse (gateway) and
write (the sea simulator's station).

    $WIMWV,<angle>,<R|T>,<speed>,<K|M|N>,<A|V>*hh        wind speed and angle
    $WIMWD,<dir>,T,<dir>,M,<speed>,N,<speed>,M*hh       wind direction (true, magnetic) and speed

(NMEA 0183 v4.11; any talker id.) The land unit's anemometer is fixed with its reference
on true north, so an MWV angle, relative (R) or theoretical (T), is the direction the wind
blows FROM, clockwise from true north. MWD gives it directly (the true field is used; the
magnetic one is ignored). Speeds in km/h (K), m/s (M) or knots (N); MWD prefers its m/s
field and falls back to knots. A sentence with a bad checksum, void status (V), missing or
non-numeric fields, or a speed outside the gateway's [wind_min_mps, wind_max_mps] raises
``WindSentenceError`` with a reason the gateway counts and logs.
"""
from __future__ import annotations

from dataclasses import dataclass

from shared.geo import KNOT_MPS

WIND_SENTENCES = ("MWV", "MWD")
_SPEED_UNITS = {"K": 1000.0 / 3600.0, "M": 1.0, "N": KNOT_MPS}


class WindSentenceError(ValueError):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail = reason, detail


@dataclass(frozen=True)
class WindReading:
    speed_mps: float
    from_deg: float      # clockwise from true north, where the wind comes from
    sentence: str        # MWV | MWD
    talker: str


def checksum(body: str) -> str:
    """NMEA checksum (XOR of the characters between '$' and '*'), two hex digits."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def is_wind_sentence(text: str) -> bool:
    head = text[1:].split(",", 1)[0] if text.startswith("$") else ""
    return len(head) == 5 and head[2:] in WIND_SENTENCES


def _num(fields: list[str], i: int, name: str) -> float:
    try:
        v = float(fields[i])
    except (IndexError, ValueError):
        raise WindSentenceError("wind_malformed", f"{name} {fields[i] if i < len(fields) else '(missing)'!r}") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise WindSentenceError("wind_malformed", f"{name} not finite")
    return v


def parse_wind(text: str, min_mps: float = 0.0, max_mps: float = 60.0) -> WindReading:
    """One MWV/MWD sentence (without line ending) -> WindReading, or WindSentenceError."""
    text = text.strip()
    if not text.startswith("$") or "*" not in text:
        raise WindSentenceError("wind_malformed", "no $...*hh frame")
    body, _, cs = text[1:].rpartition("*")
    if len(cs) != 2 or cs.upper() != checksum(body):
        raise WindSentenceError("wind_checksum", f"{cs!r} != {checksum(body)}")
    f = body.split(",")
    head = f[0]
    if len(head) != 5 or head[2:] not in WIND_SENTENCES:
        raise WindSentenceError("wind_malformed", f"sentence {head!r}")
    if head[2:] == "MWV":
        if len(f) != 6:
            raise WindSentenceError("wind_malformed", f"MWV has {len(f) - 1} fields, expected 5")
        if f[5] != "A":
            raise WindSentenceError("wind_void", f"status {f[5]!r}")
        if f[2] not in ("R", "T"):
            raise WindSentenceError("wind_malformed", f"reference {f[2]!r}")
        angle = _num(f, 1, "angle")
        if f[4] not in _SPEED_UNITS:
            raise WindSentenceError("wind_malformed", f"speed unit {f[4]!r}")
        speed = _num(f, 3, "speed") * _SPEED_UNITS[f[4]]
    else:
        if len(f) != 9:
            raise WindSentenceError("wind_malformed", f"MWD has {len(f) - 1} fields, expected 8")
        if f[2] != "T":
            raise WindSentenceError("wind_malformed", "no true direction")
        angle = _num(f, 1, "direction")
        if f[7] != "" and f[8] == "M":
            speed = _num(f, 7, "speed m/s")
        elif f[5] != "" and f[6] == "N":
            speed = _num(f, 5, "speed knots") * KNOT_MPS
        else:
            raise WindSentenceError("wind_malformed", "no speed")
    if not 0.0 <= angle <= 360.0:
        raise WindSentenceError("wind_range", f"direction {angle}")
    if not min_mps <= speed <= max_mps:
        raise WindSentenceError("wind_range", f"speed {speed:.2f} m/s outside [{min_mps}, {max_mps}]")
    return WindReading(speed, angle % 360.0, head[2:], head[:2])


def mwv_sentence(from_deg: float, speed_mps: float, talker: str = "WI", reference: str = "T") -> str:
    body = f"{talker}MWV,{from_deg % 360.0:.1f},{reference},{speed_mps:.1f},M,A"
    return f"${body}*{checksum(body)}"


def mwd_sentence(from_deg: float, speed_mps: float, talker: str = "WI") -> str:
    body = f"{talker}MWD,{from_deg % 360.0:.1f},T,,M,{speed_mps / KNOT_MPS:.1f},N,{speed_mps:.1f},M"
    return f"${body}*{checksum(body)}"
