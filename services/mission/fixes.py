"""Drifter fixes as files: the CSV that ``valun demo`` writes and ``valun flowfit
--drifters`` reads, and GeoJSON for GIS tools.

CSV columns ``time,id,lat,lon,ve,vn,role``: ``time`` ISO 8601 UTC
(``2025-06-04T08:10:00Z``; on reading, UTC Unix seconds and times without a zone, taken
as UTC, are accepted too), ``id`` the drifter's id: the scenario's drifter id when
written, any text (a name, an MMSI) when read,
``lat``/``lon`` WGS84 degrees, ``ve``/``vn`` the velocity east/north in m/s (from the
beacon's SOG/COG), ``role`` fit | validation | unknown (optional when read: empty or absent = unknown,
which the fit uses as fit). Rows are in time order. ``read_fixes`` is the one reader
(``valun flowfit --drifters`` uses it too).
"""
from __future__ import annotations

import csv
import datetime as dt
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from shared.geo import LocalFrame, enu_to_course_speed, valid_latlon
from shared.messages import DrifterFix

CSV_COLUMNS = ("time", "id", "lat", "lon", "ve", "vn", "role")


def write_csv(path: str | Path, fixes: Iterable[DrifterFix]) -> int:
    """Write fixes sorted by (time, id); returns the number of rows."""
    rows = sorted(fixes, key=lambda f: (f.t_s, f.drifter_id))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for f in rows:
            w.writerow([iso_utc(f.t_s), f.drifter_id, f"{f.lat:.7f}", f"{f.lon:.7f}", f"{f.ve_mps:.4f}",
                        f"{f.vn_mps:.4f}", f.role])
    return len(rows)


def iso_utc(t_s: float) -> str:
    """UTC Unix seconds -> ISO 8601 UTC with a Z (milliseconds only when not whole)."""
    t = dt.datetime.fromtimestamp(t_s, dt.timezone.utc)
    spec = "seconds" if abs(t_s - round(t_s)) < 5e-4 else "milliseconds"
    if spec == "seconds":
        t = dt.datetime.fromtimestamp(round(t_s), dt.timezone.utc)
    return t.isoformat(timespec=spec).replace("+00:00", "Z")


def parse_time(text: str) -> float:
    """ISO 8601 (``Z`` or an offset; no zone = UTC) or Unix seconds -> UTC Unix seconds."""
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        return t.timestamp()


ROLES = ("fit", "validation", "unknown")


@dataclass
class FixesFile:
    """What ``read_fixes`` found: the fixes in time order, the bad rows (``"line N: why"``)
    and the drifter labels {drifter_id: the id as written in the file}."""

    fixes: list[DrifterFix]
    errors: list[str]
    labels: dict[int, str]


def read_fixes(path: str | Path, frame: LocalFrame | None = None) -> FixesFile:
    """The one reader of the fixes CSV (module docstring). ``id`` may be any text
    (a name, an MMSI): an integer id keeps its value as drifter_id, other ids get
    integers above the largest integer id, in order of first appearance. A row with a
    bad time, position (not WGS84), velocity or role (fit | validation | unknown |
    empty = unknown) is skipped and described in ``errors``; NaN velocities are kept
    (the fit drops them). ENU is filled in when ``frame`` is given, else NaN. Raises
    ValueError when the header lacks a column."""
    rows, errors = [], []
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        names = [h.strip() for h in (r.fieldnames or [])]
        missing = [c for c in CSV_COLUMNS if c not in names and c != "role"]
        if missing:
            raise ValueError(f"{path}: missing columns {missing} (need {','.join(CSV_COLUMNS)})")
        for n, row in enumerate(r, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
            try:
                t = parse_time(row["time"])
                label = row["id"]
                if not label:
                    raise ValueError("empty id")
                lat, lon = float(row["lat"]), float(row["lon"])
                ve, vn = float(row["ve"]), float(row["vn"])
                role = row.get("role") or "unknown"
                if role not in ROLES:
                    raise ValueError(f"role {role!r} (one of {', '.join(ROLES)})")
                if not valid_latlon(lat, lon):
                    raise ValueError(f"position {lat}, {lon}")
                if not math.isfinite(t):
                    raise ValueError(f"time {row['time']!r}")
            except (ValueError, KeyError, TypeError) as exc:
                errors.append(f"line {n}: {exc}")
                continue
            rows.append((t, label, lat, lon, ve, vn, role))
    numeric = {}
    for row in rows:
        try:
            numeric[row[1]] = int(row[1])
        except ValueError:
            pass
    ids = dict(numeric)
    nxt = max(numeric.values(), default=0) + 1
    for row in rows:
        if row[1] not in ids:
            ids[row[1]] = nxt
            nxt += 1
    out = []
    for t, label, lat, lon, ve, vn, role in rows:
        x, y = frame.to_enu(lat, lon) if frame is not None else (math.nan, math.nan)
        cog, sog = enu_to_course_speed(ve, vn) if math.isfinite(ve) and math.isfinite(vn) else (math.nan, math.nan)
        out.append(DrifterFix(ids[label], 0, t, lat, lon, float(x), float(y), sog, cog, ve, vn, role=role))
    out.sort(key=lambda f: (f.t_s, f.drifter_id))
    return FixesFile(out, errors, {v: k for k, v in ids.items()})


def read_csv(path: str | Path, frame: LocalFrame | None = None) -> list[DrifterFix]:
    """``read_fixes`` that refuses a file with a bad row: raises ValueError naming the
    line of the first one."""
    got = read_fixes(path, frame)
    if got.errors:
        line, _, why = got.errors[0].partition(": ")
        raise ValueError(f"{path}:{line.removeprefix('line ')}: bad row: {why}")
    return got.fixes


def to_geojson(fixes: Iterable[DrifterFix]) -> dict:
    """A FeatureCollection: one Point per fix and one LineString track per drifter."""
    fixes = sorted(fixes, key=lambda f: (f.t_s, f.drifter_id))
    feats = []
    tracks: dict[int, list[DrifterFix]] = defaultdict(list)
    for f in fixes:
        tracks[f.drifter_id].append(f)
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
                      "properties": {"kind": "fix", "id": f.drifter_id, "mmsi": f.mmsi, "role": f.role,
                                     "time": f.t_s, "ve": f.ve_mps, "vn": f.vn_mps}})
    for did, fs in sorted(tracks.items()):
        feats.append({"type": "Feature",
                      "geometry": {"type": "LineString", "coordinates": [[f.lon, f.lat] for f in fs]},
                      "properties": {"kind": "track", "id": did, "role": fs[0].role, "fixes": len(fs),
                                     "start": fs[0].t_s, "end": fs[-1].t_s}})
    return {"type": "FeatureCollection", "features": feats}


def write_geojson(path: str | Path, fixes: Iterable[DrifterFix]) -> None:
    Path(path).write_text(json.dumps(to_geojson(fixes)))
