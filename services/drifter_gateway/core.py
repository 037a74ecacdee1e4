"""The gateway's pure core: raw line -> decode -> validate -> DrifterFix, with counts.
The weather station's NMEA 0183 wind sentences (MWV, MWD; services.drifter_gateway.wind)
on the same inputs become WindEstimate (source ``station``, at the receive time).

Every raw line is accounted exactly once (invariant, checked by the tests):
``lines == accepted_lines + sum(rejected) + sum(ignored) + pending_lines``
where ``rejected``/``ignored`` count lines by reason. ``accepted`` counts fixes (one per
accepted report, whatever its number of fragments); ``wind_accepted`` the wind sentences
(also in ``accepted_lines``); a bad wind sentence is rejected with a ``wind_*`` reason.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from shared.messages import DrifterFix, WindEstimate

from services.drifter_gateway.nmea import NmeaDecoder, Outcome
from services.drifter_gateway.validate import ValidationConfig, Validator
from services.drifter_gateway.wind import WindSentenceError, is_wind_sentence, parse_wind


@dataclass
class Rejection:
    reason: str
    line: str
    detail: str = ""


@dataclass
class Result:
    fixes: list[DrifterFix] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    winds: list[WindEstimate] = field(default_factory=list)


class GatewayCore:
    def __init__(self, scenario, config: ValidationConfig | None = None) -> None:
        self.config = config or ValidationConfig.from_scenario(scenario)
        self.decoder = NmeaDecoder(self.config.fragment_timeout_s)
        self.validator = Validator(scenario, self.config)
        self.lines = 0
        self.accepted = 0
        self.accepted_lines = 0
        self.rejected: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.last_fix: dict[int, DrifterFix] = {}
        self.wind_accepted = 0
        self.last_wind: WindEstimate | None = None

    @property
    def pending_lines(self) -> int:
        return self.decoder.pending_lines

    def process(self, line: bytes | str, t_rx_s: float, wall_s: float = 0.0) -> Result:
        """Handle one raw line received at mission time ``t_rx_s``. Never raises on input."""
        self.lines += 1
        res = Result()
        text = line if isinstance(line, str) else bytes(line).decode("ascii", "backslashreplace")
        stripped = text.strip("\r\n\t \x00")
        if is_wind_sentence(stripped):
            self._wind(stripped, t_rx_s, res)
            return res
        for o in self.decoder.feed(line, t_rx_s):
            self._account(o, text, t_rx_s, wall_s, res)
        return res

    def _wind(self, text: str, t_rx_s: float, res: Result) -> None:
        try:
            w = parse_wind(text, self.config.wind_min_mps, self.config.wind_max_mps)
        except WindSentenceError as exc:
            self.rejected[exc.reason] += 1
            res.rejections.append(Rejection(exc.reason, text, exc.detail))
            return
        msg = WindEstimate(float(t_rx_s), "station", w.speed_mps, w.from_deg, detail=f"{w.talker}{w.sentence}")
        self.wind_accepted += 1
        self.accepted_lines += 1
        self.last_wind = msg
        res.winds.append(msg)

    def flush(self, t_rx_s: float) -> Result:
        """Time out incomplete multi-sentence groups (call periodically)."""
        res = Result()
        for o in self.decoder.expire(t_rx_s):
            self._account(o, "", t_rx_s, 0.0, res)
        return res

    def _account(self, o: Outcome, text: str, t_rx_s: float, wall_s: float, res: Result) -> None:
        if o.kind == "pending":
            return
        if o.kind == "ignored":
            self.ignored[o.reason] += o.n_lines
            return
        if o.kind == "rejected":
            self.rejected[o.reason] += o.n_lines
            res.rejections.append(Rejection(o.reason, text, o.detail))
            return
        assert o.report is not None
        try:
            fix, reason = self.validator.check(o.report, t_rx_s, wall_s)
        except Exception as exc:  # a validator bug must not take the gateway down
            fix, reason = None, "internal_error"
            o.detail = f"{type(exc).__name__}: {exc}"
        if fix is None:
            self.rejected[reason] += o.n_lines
            res.rejections.append(Rejection(reason, text, o.detail))
            return
        self.accepted += 1
        self.accepted_lines += o.n_lines
        self.last_fix[fix.drifter_id] = fix
        res.fixes.append(fix)

    def counters(self) -> dict[str, int]:
        out = {"lines": self.lines, "accepted": self.accepted, "accepted_lines": self.accepted_lines,
               "pending_lines": self.pending_lines, "rejected": sum(self.rejected.values()),
               "ignored": sum(self.ignored.values()), "wind_accepted": self.wind_accepted}
        out.update({f"rejected_{k}": v for k, v in self.rejected.items()})
        out.update({f"ignored_{k}": v for k, v in self.ignored.items()})
        return out
