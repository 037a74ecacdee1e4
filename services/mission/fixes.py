"""Drifter fixes as files: the CSV that ``valun demo`` writes and ``valun flowfit
--drifters`` reads, and GeoJSON for GIS tools.

CSV columns ``time,id,lat,lon,ve,vn,role``: ``time`` ISO 8601 UTC
(``2025-06-04T08:10:00Z``; on reading, UTC Unix seconds and times without a zone, taken
as UTC, are accepted too), ``id`` the scenario's drifter id,
``lat``/``lon`` WGS84 degrees, ``ve``/``vn`` the velocity east/north in m/s (from the
beacon's SOG/COG), ``role`` fit | validation | unknown. Rows are in time order.
"""
from __future__ import annotations

import csv
import datetime as dt
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable

from shared.geo import LocalFrame, enu_to_course_speed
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


def _parse_time(text: str) -> float:
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        return t.timestamp()


def read_csv(path: str | Path, frame: LocalFrame | None = None) -> list[DrifterFix]:
    """Read a fixes CSV back into DrifterFix messages (ENU filled in when ``frame`` is
    given, else NaN). Raises ValueError naming the line of a bad row."""
    out = []
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        missing = [c for c in CSV_COLUMNS if c not in (r.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing} (need {','.join(CSV_COLUMNS)})")
        for n, row in enumerate(r, start=2):
            try:
                lat, lon = float(row["lat"]), float(row["lon"])
                ve, vn = float(row["ve"]), float(row["vn"])
                x, y = frame.to_enu(lat, lon) if frame is not None else (math.nan, math.nan)
                cog, sog = enu_to_course_speed(ve, vn)
                out.append(DrifterFix(int(row["id"]), 0, _parse_time(row["time"]), lat, lon, x, y, sog, cog, ve, vn,
                                      role=row["role"] or "unknown"))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{path}:{n}: bad row {row}: {exc}") from exc
    return out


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
