"""GCS state on disk (file adapter): the m-field checkpoint and the capture journal.

- ``gcs-checkpoint.npz``: the ProbabilityField state (m, flow faces, mass accounts) at a
  kept state a little behind the head, a JSON ``meta`` document (applied capture ids,
  UAV modes, command sequence, the flow epochs and captures since that state, the head's
  lattice index) and the epochs' face velocities, written atomically (temporary file +
  rename) so a crash never leaves half a file; see Station.checkpoint_parts.
- ``captures.jsonl`` / ``flows.jsonl``: every ImageCapture / FlowField received,
  appended and flushed *before* it is applied, one JSON line with the message's msgpack
  bytes in base64. After a restart the journalled captures and flows the checkpoint had
  not taken are given to the station again (it puts each at its own mission time).
- ``leeways.jsonl``: every leeway the service gave the station (from the wind estimates,
  shared.leeway.LeewayFromWind): t_valid_s, east/north m/s, D_add m^2/s, detail. After a
  restart those newer than the checkpoint's are given again; a replay of the mission from
  its start takes them all (tests/fault_support.py).
"""
from __future__ import annotations

import base64
import json
import logging
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from services.gcs.field import ProbabilityField
from shared.domain import SeaGrid
from shared.messages import DecodeError, FlowField, ImageCapture, decode, encode

log = logging.getLogger("valun.gcs.checkpoint")

CHECKPOINT = "gcs-checkpoint.npz"
JOURNAL = "captures.jsonl"
FLOW_JOURNAL = "flows.jsonl"
LEEWAY_JOURNAL = "leeways.jsonl"
EXTRA = "extra_"          # prefix of the further arrays in the checkpoint file


def save_checkpoint(state_dir: Path, fld: ProbabilityField, meta: dict[str, Any],
                    arrays: dict[str, np.ndarray] | None = None) -> Path:
    """Write the field, its meta and any further arrays (atomically)."""
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / CHECKPOINT
    tmp = state_dir / (CHECKPOINT + ".tmp.npz")
    out = {k: np.asarray(v) for k, v in fld.state().items()}
    out.update({EXTRA + k: np.asarray(v) for k, v in (arrays or {}).items()})
    np.savez(tmp, meta=np.asarray(json.dumps(meta)), **out)
    os.replace(tmp, path)
    return path


class CheckpointWriter:
    """Writes checkpoints off the control loop: ``submit`` takes the parts (fresh copies,
    ``Station.checkpoint_parts``) and writes them on a background thread, so the loop
    does not stall for the write (64 MB in about 0.1 s at 1 M sea cells; numpy's file
    write and CRC release the GIL). One write at a time: a part submitted while the
    previous write runs replaces any still waiting (the newest state is the one worth
    having; the journals hold every input meanwhile). ``flush`` waits for the writes;
    ``submit(..., wait=True)`` writes in the caller's thread (on exit). ``written`` and
    ``errors`` count; an OSError is logged and counted, never raised."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = Path(state_dir)
        self.written = 0
        self.errors = 0
        self.superseded = 0
        self._lock = threading.Lock()
        self._pending: tuple | None = None
        self._thread: threading.Thread | None = None

    def submit(self, parts: tuple, wait: bool = False) -> None:
        if wait:
            self.flush()
            self._write(parts)
            return
        with self._lock:
            if self._pending is not None:
                self.superseded += 1
            self._pending = parts
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="gcs-checkpoint", daemon=True)
                self._thread.start()

    def flush(self) -> None:
        while True:
            with self._lock:
                t = self._thread
            if t is None or not t.is_alive():
                with self._lock:
                    if self._pending is None:
                        return
                    parts, self._pending = self._pending, None
                self._write(parts)
                continue
            t.join()

    def _run(self) -> None:
        while True:
            with self._lock:
                parts, self._pending = self._pending, None
                if parts is None:
                    self._thread = None
                    return
            self._write(parts)

    def _write(self, parts: tuple) -> None:
        try:
            save_checkpoint(self.state_dir, *parts)
            self.written += 1
        except OSError as exc:
            self.errors += 1
            log.error("checkpoint failed: %s", exc)


def load_checkpoint(state_dir: Path, grid: SeaGrid
                    ) -> tuple[ProbabilityField, dict[str, Any], dict[str, np.ndarray]] | None:
    """The saved field, meta and further arrays, or None when there is none; a corrupt or
    mismatched file is logged and ignored (the service then starts afresh)."""
    path = state_dir / CHECKPOINT
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            st = {k: z[k] for k in z.files}
        meta = json.loads(str(st.pop("meta")))
        arrays = {k[len(EXTRA):]: st.pop(k) for k in list(st) if k.startswith(EXTRA)}
        st = {k: (v.item() if v.ndim == 0 else v) for k, v in st.items()}
        return ProbabilityField.from_state(grid, st), meta, arrays
    except Exception as exc:
        log.error("unusable checkpoint %s (%s): starting afresh", path, exc)
        return None


def read_json_lines(path: Path, parse) -> list:
    """``parse`` of every JSON line of a journal; a torn last line after a crash, or
    damage, is skipped and logged."""
    out: list = []
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text(encoding="ascii", errors="replace").splitlines()):
        if not line.strip():
            continue
        try:
            out.append(parse(json.loads(line)))
        except (ValueError, KeyError, TypeError, DecodeError) as exc:
            log.warning("journal %s line %d unreadable: %s", path, n + 1, exc)
    return out


class MessageJournal:
    """Append-only log of one message type received (msgpack in base64, a JSON line each)."""

    filename = JOURNAL
    message_type: type = ImageCapture

    def __init__(self, state_dir: Path) -> None:
        state_dir.mkdir(parents=True, exist_ok=True)
        self.path = state_dir / self.filename
        self._f = open(self.path, "a", encoding="ascii")

    def append(self, msg) -> None:
        line = json.dumps({"t_s": float(getattr(msg, "t_s", getattr(msg, "t_valid_s", 0.0))),
                           "msg": base64.b64encode(encode(msg)).decode()})
        self._f.write(line + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    @classmethod
    def read(cls, state_dir: Path) -> list:
        return read_json_lines(state_dir / cls.filename,
                               lambda rec: decode(base64.b64decode(rec["msg"]), cls.message_type))


class CaptureJournal(MessageJournal):
    """Every ImageCapture received."""


class FlowJournal(MessageJournal):
    """Every FlowField received."""

    filename = FLOW_JOURNAL
    message_type = FlowField


class LeewayJournal:
    """Append-only log of the leeway inputs given to the station (JSON lines)."""

    def __init__(self, state_dir: Path) -> None:
        state_dir.mkdir(parents=True, exist_ok=True)
        self._f = open(state_dir / LEEWAY_JOURNAL, "a", encoding="ascii")

    def append(self, t_valid_s: float, east_mps: float, north_mps: float, D_add_m2s: float, detail: str) -> None:
        self._f.write(json.dumps({"t_valid_s": t_valid_s, "east_mps": east_mps, "north_mps": north_mps,
                                  "D_add_m2s": D_add_m2s, "detail": detail}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    @staticmethod
    def read(state_dir: Path) -> list[tuple[float, float, float, float, str]]:
        """(t_valid_s, east_mps, north_mps, D_add_m2s, detail) in the order given."""
        return read_json_lines(state_dir / LEEWAY_JOURNAL,
                               lambda r: (float(r["t_valid_s"]), float(r["east_mps"]), float(r["north_mps"]),
                                          float(r["D_add_m2s"]), str(r.get("detail", ""))))


def resume(station, state_dir: Path) -> dict[str, int]:
    """Restore a services.gcs.station.Station from ``state_dir``: the checkpoint, then the
    journalled flows and captures the checkpoint had not taken (oldest first)."""
    out = {"restored": 0, "reapplied": 0, "flows_retaken": 0}
    got = load_checkpoint(state_dir, station.grid)
    if got is not None:
        fld, meta, arrays = got
        t_base = fld.t_s
        try:
            station.restore(fld, meta, arrays)
            out["restored"] = 1
            log.info("restored checkpoint at t=%.0f (base %.0f): %d captures taken, eta %.3f", station.field.t_s,
                     t_base, len(station.applied), station.field.eta)
        except (ValueError, KeyError, TypeError) as exc:
            log.error("checkpoint not restored (%s): starting afresh", exc)
    for flow in FlowJournal.read(state_dir):
        if station.flow_identity(flow) not in station.flows_seen and station.on_flow(flow):
            out["flows_retaken"] += 1
    held = [e.t_valid_s for e in station.timeline.leeways if e.t_valid_s is not None]
    newest = max(held) if held else -float("inf")
    for lw in LeewayJournal.read(state_dir):
        if lw[0] > newest and station.on_leeway(*lw):   # given after the checkpoint
            out["leeways_retaken"] = out.get("leeways_retaken", 0) + 1
    missed = [c for c in CaptureJournal.read(state_dir) if c.capture_id not in station.applied]
    for cap in sorted(missed, key=lambda c: c.t_s):
        if station.on_capture(cap):
            station.counters["captures_reapplied"] += 1
            out["reapplied"] += 1
    if missed:
        log.info("re-applied %d journalled captures missed by the checkpoint", out["reapplied"])
    return out
