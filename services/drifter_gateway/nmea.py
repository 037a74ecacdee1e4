"""NMEA 0183 / AIS decoding for the drifter gateway (pure: no I/O).

One raw line in, one ``Outcome`` out. pyais parses and decodes; this module adds what
pyais does not do by default: the checksum check (pyais' ``decode`` does not check it),
reassembly of multi-sentence messages with a timeout, tag-block stripping, and a total
classification of every line so none is lost from the counts:

- ``report``: a position report (types 1, 2, 3, 18, 19), ``Outcome.report`` set;
- ``pending``: a fragment of a multi-sentence message, waiting for the rest;
- ``ignored``: a valid sentence that is not a position report (other AIS types,
  ``$``-sentences such as $GPRMC, non-VDM/VDO encapsulation);
- ``rejected``: malformed (not a sentence, non-printable, truncated), checksum,
  incomplete (fragments missing, out of sequence or timed out), decode_error.

``Outcome.n_lines`` is the number of raw lines the outcome accounts for (a reassembled
message accounts for all its fragments).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pyais.messages import NMEAMessage

POSITION_TYPES = frozenset((1, 2, 3, 18, 19))
# AIS 6-bit payload armour: '0'..'W' and '`'..'w'
_ARMOR_OK = frozenset(list(range(48, 88)) + list(range(96, 120)))


@dataclass(frozen=True)
class AisReport:
    """A decoded AIS position report. Units as on the air: knots, degrees."""

    mmsi: int
    msg_type: int
    lat: float                 # NaN when "not available" (91)
    lon: float                 # NaN when "not available" (181)
    sog_kn: float              # NaN when "not available" (102.3)
    cog_deg: float             # NaN when "not available" (360)
    second: int | None         # UTC second of the fix 0-59, None when not available (60-63)
    payload: str               # the armoured 6-bit payload (all fragments): identity for duplicates


@dataclass
class Outcome:
    kind: str                  # report | pending | ignored | rejected
    reason: str = ""
    report: AisReport | None = None
    n_lines: int = 1
    detail: str = ""


@dataclass
class _Group:
    key: tuple
    count: int
    parts: list[NMEAMessage] = field(default_factory=list)
    t_first_s: float = 0.0


def _strip_tag_block(text: str) -> str:
    """``\\s:src,c:123*hh\\!AIVDM,...`` -> ``!AIVDM,...`` (NMEA 4.0 tag block)."""
    while text.startswith("\\"):
        end = text.find("\\", 1)
        if end < 0:
            return text
        text = text[end + 1:]
    return text


def _num(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def report_from_decoded(msg: Any, payload: str) -> AisReport:
    d = msg.asdict()
    lat, lon = _num(d.get("lat")), _num(d.get("lon"))
    if not (-90.0 <= lat <= 90.0):
        lat = math.nan
    if not (-180.0 <= lon <= 180.0):
        lon = math.nan
    sog = _num(d.get("speed"))
    if not (0.0 <= sog < 102.3):
        sog = math.nan
    cog = _num(d.get("course"))
    if not (0.0 <= cog < 360.0):
        cog = math.nan
    sec = d.get("second")
    second = int(sec) if isinstance(sec, int) and 0 <= sec <= 59 else None
    return AisReport(int(d["mmsi"]), int(d["msg_type"]), lat, lon, sog, cog, second, payload)


class NmeaDecoder:
    """Stateful line decoder (keeps incomplete multi-sentence groups)."""

    def __init__(self, fragment_timeout_s: float = 10.0, max_groups: int = 64) -> None:
        self.fragment_timeout_s = fragment_timeout_s
        self.max_groups = max_groups
        self._groups: dict[tuple, _Group] = {}

    @property
    def pending_lines(self) -> int:
        return sum(len(g.parts) for g in self._groups.values())

    def expire(self, t_s: float) -> list[Outcome]:
        """Give up on fragment groups older than the timeout (``t_s``: receive clock)."""
        out = []
        for key, g in list(self._groups.items()):
            if t_s - g.t_first_s > self.fragment_timeout_s:
                del self._groups[key]
                out.append(Outcome("rejected", "incomplete", n_lines=len(g.parts), detail="fragments timed out"))
        return out

    def feed(self, line: bytes | str, t_s: float) -> list[Outcome]:
        """Classify one raw line received at ``t_s``. Returns the outcome of this line and
        of any fragment group it completes or breaks (each line is accounted once)."""
        out = self.expire(t_s)
        out.extend(self._feed(line, t_s))
        return out

    def _feed(self, line: bytes | str, t_s: float) -> list[Outcome]:
        if isinstance(line, (bytes, bytearray, memoryview)):
            try:
                text = bytes(line).decode("ascii")
            except UnicodeDecodeError:
                return [Outcome("rejected", "malformed", detail="non-ASCII bytes")]
        else:
            text = line
        text = text.strip("\r\n\t \x00")
        if not text.isprintable() or not text.isascii():
            return [Outcome("rejected", "malformed", detail="non-printable characters")]
        text = _strip_tag_block(text)
        if text.startswith("$"):
            return [Outcome("ignored", "not_ais", detail=text[:12])]
        if not text.startswith("!"):
            return [Outcome("rejected", "malformed", detail="not an NMEA sentence")]
        head = text[1:].split(",", 1)[0]
        if len(head) != 5 or head[2:] not in ("VDM", "VDO") or not (head[:2].isalpha() and head[:2].isupper()):
            if "*" in text and "," in text:
                return [Outcome("ignored", "not_ais", detail=head[:8])]
            return [Outcome("rejected", "malformed", detail="no sentence structure")]
        try:
            msg = NMEAMessage(text.encode("ascii"))
        except Exception as exc:  # pyais raises several types (and the odd ValueError) on junk
            return [Outcome("rejected", "malformed", detail=f"{type(exc).__name__}: {exc}"[:120])]
        if not msg.is_valid:
            return [Outcome("rejected", "checksum")]
        body = text[1:text.rfind("*")] if "*" in text else text[1:]
        if body.count(",") != 6 or not _ARMOR_OK.issuperset(bytes(msg.payload)):
            return [Outcome("rejected", "malformed", detail="bad fields or payload characters")]
        try:
            cnt, num = int(msg.frag_cnt), int(msg.frag_num)
        except (TypeError, ValueError):
            return [Outcome("rejected", "malformed", detail="bad fragment fields")]
        if not (1 <= num <= cnt <= 9):
            return [Outcome("rejected", "malformed", detail=f"fragment {num}/{cnt}")]
        if cnt == 1:
            return [self._decode([msg])]
        return self._fragment(msg, cnt, num, t_s)

    def _fragment(self, msg: NMEAMessage, cnt: int, num: int, t_s: float) -> list[Outcome]:
        key = (str(msg.talker), str(msg.type), msg.seq_id, msg.channel, cnt)
        out: list[Outcome] = []
        g = self._groups.get(key)
        if num == 1:
            if g is not None:  # a new message started before the old one finished
                del self._groups[key]
                out.append(Outcome("rejected", "incomplete", n_lines=len(g.parts), detail="superseded"))
            if len(self._groups) >= self.max_groups:  # bound memory under a flood of first fragments
                oldest = min(self._groups, key=lambda k: self._groups[k].t_first_s)
                og = self._groups.pop(oldest)
                out.append(Outcome("rejected", "incomplete", n_lines=len(og.parts), detail="too many open groups"))
            self._groups[key] = _Group(key, cnt, [msg], t_s)
            out.append(Outcome("pending"))
            return out
        if g is None or len(g.parts) != num - 1:
            n = 1
            if g is not None:
                del self._groups[key]
                n += len(g.parts)
            out.append(Outcome("rejected", "incomplete", n_lines=n, detail="fragment out of sequence"))
            return out
        g.parts.append(msg)
        if len(g.parts) < cnt:
            out.append(Outcome("pending"))
            return out
        del self._groups[key]
        o = self._decode(g.parts)
        out.append(o)
        return out

    def _decode(self, parts: list[NMEAMessage]) -> Outcome:
        n = len(parts)
        try:
            msg = parts[0] if n == 1 else NMEAMessage.assemble_from_iterable(parts)
            payload = msg.payload.decode("ascii") if isinstance(msg.payload, bytes) else str(msg.payload)
            decoded = msg.decode()
            msg_type = int(decoded.msg_type)
        except Exception as exc:
            return Outcome("rejected", "decode_error", n_lines=n, detail=f"{type(exc).__name__}: {exc}"[:120])
        if msg_type not in POSITION_TYPES:
            return Outcome("ignored", f"type_{msg_type}" if 0 < msg_type <= 27 else "type_other", n_lines=n)
        try:
            rep = report_from_decoded(decoded, payload)
        except Exception as exc:
            return Outcome("rejected", "decode_error", n_lines=n, detail=f"{type(exc).__name__}: {exc}"[:120])
        return Outcome("report", report=rep, n_lines=n)
