"""AIS position reports of the simulated drifters, and the radio link's faults.

Pure (no I/O): encoding with pyais into NMEA 0183 ``!AIVDM`` sentences, and a seeded
fault injector that decides, per report, what the link does with it. The service sends
what comes out.

AIS position reports carry no full timestamp, only the UTC second of the fix (0-59); the
simulator encodes ``second = floor(t_s) mod 60`` of the report's mission time and sends
the report at that mission time, so the gateway can rebuild the time from its own
receive time.

Faults (``AisFaults``, probabilities per report, all 0 by default):

- ``drop``: the report is never sent;
- ``corrupt``: one payload character is changed, so the checksum no longer matches;
- ``duplicate``: the report is sent twice (the copy ``duplicate_delay_s`` later);
- ``delay``: the report is sent up to ``delay_max_s`` mission seconds late (below the
  report interval: it overtakes/is overtaken by other drifters' reports, reordering the
  stream, but stays in order for its own drifter);
- ``stale``: the report is sent ``stale_delay_s`` late (past the gateway's staleness limit);
- ``jump``: the position is moved ``jump_m`` away (an implausible jump, valid checksum);
- ``off_domain``: the position is moved ``off_domain_m`` away (outside the domain);
- ``garbage``: an extra line of random printable junk is sent next to the report;
- ``silent``: ``[[drifter_id, from_s, to_s], ...]``, seconds after the drifter
  deployment during which a drifter sends nothing (a beacon falling silent).

Each report gets one fate, recorded so tests can account for every sentence.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pyais import encode_dict
from pyais.encode import compute_checksum

from shared.geo import KNOT_MPS

POSITION_TYPES = (1, 2, 3, 18, 19)
ARMOR = "0123456789:;<=>?@ABCDEFGHIJKLMNOPQRSTUVW`abcdefghijklmnopqrstuvw"  # AIS 6-bit chars

FATE_GOOD = "good"


def encode_position(mmsi: int, lat: float, lon: float, sog_mps: float, cog_deg: float, t_s: float,
                    msg_type: int = 18, channel: str = "A") -> list[str]:
    """One AIS position report as !AIVDM sentences (type 18 class B, or type 1 with
    navigational status 14 'AIS-SART/MOB active' as tracking beacons use). ``t_s`` is
    the fix's mission time (UTC Unix s): only its UTC second goes on the air."""
    sog_kn = min(max(sog_mps / KNOT_MPS, 0.0), 102.2) if math.isfinite(sog_mps) else 102.3
    # 0.1 deg on the air: 359.96 rounds to 360.0, which AIS reserves for "not available"
    cog = round(cog_deg % 360.0, 1) % 360.0 if math.isfinite(cog_deg) else 360.0
    data: dict[str, Any] = {
        "type": int(msg_type), "msg_type": int(msg_type), "mmsi": int(mmsi), "lat": float(lat), "lon": float(lon),
        "speed": round(sog_kn, 1), "course": round(cog, 1), "heading": 511,
        "second": int(math.floor(t_s)) % 60, "accuracy": 0,
    }
    if msg_type in (1, 2, 3):
        data["status"] = 14
        data["turn"] = -128
    elif msg_type == 18:
        data["cs"] = 1  # carrier-sense unit, as class B beacons are
    else:
        raise ValueError(f"not a position report type the simulator sends: {msg_type}")
    return encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel)


def encode_static(mmsi: int, name: str, channel: str = "A") -> list[str]:
    """Class B static data report (type 24 part A): the gateway must ignore it."""
    return encode_dict({"type": 24, "msg_type": 24, "mmsi": int(mmsi), "partno": 0, "shipname": name[:20]},
                       talker_id="AI", sentence_type="VDM", radio_channel=channel)


def nmea_sentence(body: str, prefix: str = "!") -> str:
    """A sentence with a correct checksum from its body (between '!' and '*')."""
    return f"{prefix}{body}*{compute_checksum(prefix + body):02X}"


def split_payload(sentence: str, n_parts: int, seq_id: int = 1) -> list[str]:
    """Re-send a single-sentence message as ``n_parts`` fragments (valid NMEA): what a
    receiver does with long messages, used to exercise multi-sentence decoding."""
    body = sentence[1:sentence.index("*")]
    fields = body.split(",")
    talker, payload, fill = fields[0], fields[5], fields[6]
    size = math.ceil(len(payload) / n_parts)
    chunks = [payload[i:i + size] for i in range(0, len(payload), size)]
    out = []
    for k, chunk in enumerate(chunks, 1):
        fb = fill if k == len(chunks) else "0"
        out.append(nmea_sentence(f"{talker},{len(chunks)},{k},{seq_id},{fields[4]},{chunk},{fb}", sentence[0]))
    return out


def corrupt_sentence(sentence: str, rng: np.random.Generator) -> str:
    """Change one payload character: the XOR checksum then never matches."""
    fields = sentence.split(",")
    payload = fields[5]
    k = int(rng.integers(len(payload)))
    options = ARMOR.replace(payload[k], "")
    fields[5] = payload[:k] + options[int(rng.integers(len(options)))] + payload[k + 1:]
    return ",".join(fields)


def garbage_line(rng: np.random.Generator) -> str:
    """Random printable junk that is not mistaken for a sentence (no leading '!', '$', '\\')."""
    n = int(rng.integers(5, 60))
    line = "".join(chr(int(c)) for c in rng.integers(33, 127, n))
    return "x" + line if line[0] in "!$\\" else line


@dataclass(frozen=True)
class AisFaults:
    drop: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    delay: float = 0.0
    stale: float = 0.0
    jump: float = 0.0
    off_domain: float = 0.0
    garbage: float = 0.0
    delay_max_s: float = 6.0
    duplicate_delay_s: float = 1.0
    stale_delay_s: float = 35.0
    jump_m: float = 1500.0
    off_domain_m: float = 30000.0
    clean_first: int = 3          # no jump before a drifter's first good reports (they anchor its track)
    silent: tuple[tuple[int, float, float], ...] = ()
    seed: int = 1

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "AisFaults":
        d = dict(d or {})
        kw: dict[str, Any] = {}
        for name, f in cls.__dataclass_fields__.items():
            if name in d and name != "silent":
                kw[name] = type(getattr(cls, name))(d.pop(name))
        if "silent" in d:
            kw["silent"] = tuple((int(a), float(b), float(c)) for a, b, c in d.pop("silent"))
        if d:
            raise ValueError(f"unknown AIS fault settings: {sorted(d)}")
        total = sum(kw.get(k, 0.0) for k in ("drop", "corrupt", "duplicate", "delay", "stale", "jump", "off_domain"))
        if total > 1.0:
            raise ValueError("AIS fault probabilities sum to more than 1")
        return cls(**kw)

    def is_silent(self, drifter_id: int, since_deploy_s: float) -> bool:
        return any(i == drifter_id and a <= since_deploy_s < b for i, a, b in self.silent)


@dataclass
class Outgoing:
    """A line to send at mission time ``due_s``; ``fate`` says what it is."""

    due_s: float
    line: str
    fate: str
    mmsi: int = 0
    t_report_s: float = 0.0


@dataclass
class FaultInjector:
    """Decides each report's fate (seeded) and returns the lines to send, with when."""

    faults: AisFaults
    rng: np.random.Generator = field(init=False)
    sent_by_drifter: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.faults.seed)

    def fate(self, drifter_id: int) -> str:
        f = self.faults
        n_good = self.sent_by_drifter.get(drifter_id, 0)
        r = float(self.rng.random())
        fate = FATE_GOOD
        for name in ("drop", "corrupt", "duplicate", "delay", "stale", "jump", "off_domain"):
            p = getattr(f, name)
            if r < p:
                fate = name
                break
            r -= p
        if fate == "jump" and n_good < f.clean_first:
            fate = FATE_GOOD  # a wild first fix would be taken as the track's anchor
        if fate in (FATE_GOOD, "delay", "duplicate"):
            self.sent_by_drifter[drifter_id] = n_good + 1
        return fate

    def report(self, drifter_id: int, mmsi: int, t_s: float, encode) -> list[Outgoing]:
        """Lines for one report at mission time t_s. ``encode(dx_m, dy_m)`` returns the
        report's sentences with the position moved by (dx, dy) metres."""
        f = self.faults
        fate = self.fate(drifter_id)
        out: list[Outgoing] = []
        if fate == "drop":
            out.append(Outgoing(t_s, "", "drop", mmsi, t_s))
        elif fate in ("jump", "off_domain"):
            dist = f.jump_m if fate == "jump" else f.off_domain_m
            a = float(self.rng.uniform(0, 2 * math.pi))
            for s in encode(dist * math.cos(a), dist * math.sin(a)):
                out.append(Outgoing(t_s, s, fate, mmsi, t_s))
        else:
            lines = encode(0.0, 0.0)
            if fate == "corrupt":
                lines = [corrupt_sentence(s, self.rng) for s in lines]
            delay = 0.0
            if fate == "delay":
                delay = float(self.rng.uniform(0.0, f.delay_max_s))
            elif fate == "stale":
                delay = f.stale_delay_s
            # a duplicated report is good once; its copy is the bad one
            first = FATE_GOOD if fate == "duplicate" else fate
            out += [Outgoing(t_s + delay, s, first, mmsi, t_s) for s in lines]
            if fate == "duplicate":
                out += [Outgoing(t_s + f.duplicate_delay_s, s, "duplicate", mmsi, t_s) for s in lines]
        if f.garbage > 0 and float(self.rng.random()) < f.garbage:
            out.append(Outgoing(t_s, garbage_line(self.rng), "garbage", 0, t_s))
        return out
