"""Real processes on loopback: router + ``valun sea-sim`` + ``valun gateway``.

- Clean link: fixes arrive for every drifter and match the simulator's SeaTruth within
  the GPS noise; the truth current queryable answers on the scenario grid.
- Faulty link: every good report arrives exactly once (matched one to one against the
  simulator's ledger), every bad line is counted under its reason, a silent drifter
  sends nothing in its silent window.
"""
import json
import socket
import threading
import time

import numpy as np
import pytest

from conftest import free_port
from shared.clock import MissionClock
from shared.keys import Keys
from shared.messages import DrifterFix, FlowField, GridSpec, SeaTruth, ServiceStatus, encode
from shared.scenario import load_scenario
from simulators.sea.truth import SeaTruthModel

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("valun_bay")
KEYS = Keys(SCENARIO.name)


def start_pipeline(services, tmp_path, scale, sim_args=(), t0=None):
    t0 = SCENARIO.drifter_deployments[0].time_s if t0 is None else t0
    clock = MissionClock(t0, scale)
    services.env["VALUN_CLOCK"] = clock.to_env()
    udp = free_port(socket.SOCK_DGRAM)
    gw = services.start("gateway", "--udp", f"127.0.0.1:{udp}", "--log-dir", str(tmp_path / "nmea"),
                        "--status-interval", "0.5")
    gw.wait_for("valun gateway ready")
    sim = services.start("sea-sim", "--ais-udp", f"127.0.0.1:{udp}", "--status-interval", "0.5", *sim_args)
    sim.wait_for("valun sea-sim ready")
    return clock, gw, sim


class Collector:
    def __init__(self, bus):
        self.lock = threading.Lock()
        self.fixes: list[DrifterFix] = []
        self.truth: list[SeaTruth] = []
        self.status: dict[str, ServiceStatus] = {}
        bus.subscribe(KEYS.drifter_fix("*"), self._fix, DrifterFix)
        bus.subscribe(KEYS.sim_truth, self._truth, SeaTruth)
        bus.subscribe(KEYS.status("*"), self._status, ServiceStatus)

    def _fix(self, key, m):
        with self.lock:
            self.fixes.append(m)

    def _truth(self, key, m):
        with self.lock:
            self.truth.append(m)

    def _status(self, key, m):
        with self.lock:
            self.status[m.service] = m

    def wait(self, cond, timeout_s):
        t_end = time.time() + timeout_s
        while time.time() < t_end:
            with self.lock:
                if cond(self):
                    return True
            time.sleep(0.05)
        return False


def truth_at(truth: list[SeaTruth], drifter_id: int, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of the published truth track of one drifter."""
    ts = np.array([m.t_s for m in truth])
    xy = np.array([m.drifter_xy_m[list(m.drifter_ids).index(drifter_id)] for m in truth])
    order = np.argsort(ts)
    return np.stack([np.interp(t, ts[order], xy[order, 0]), np.interp(t, ts[order], xy[order, 1])], axis=1)


def test_fixes_match_truth_and_current_queryable(services, bus, tmp_path):
    col = Collector(bus)
    time.sleep(0.3)
    clock, gw, sim = start_pipeline(services, tmp_path, scale=60.0)
    ids = {d.id for d in SCENARIO.drifter_deployments[0].drifters}
    assert col.wait(lambda c: {f.drifter_id for f in c.fixes} >= ids and len(c.fixes) >= 12 * 20, 30)
    # the truth current on request, on the scenario grid, equal to the model's
    t_q = clock.now()
    (field,) = bus.get_latest(f"{KEYS.sim_current}?t_s={t_q}", FlowField, timeout_s=10)
    g = SCENARIO.grid
    assert field.grid == GridSpec(g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny) and field.u_mps.shape == g.shape
    model = SeaTruthModel(SCENARIO)
    u, v = model.velocity_on_grid(t_q)
    np.testing.assert_allclose(field.u_mps, u, atol=1e-6)
    np.testing.assert_allclose(field.v_mps, v, atol=1e-6)
    assert np.all(field.u_mps[~g.sea] == 0)
    # a coarser grid sent with the query
    spec = GridSpec(g.x0_m, g.y0_m, 100.0, 71, 80)
    replies = list(bus.session.get(KEYS.sim_current, payload=encode(spec), timeout=10))
    from shared.messages import decode
    coarse = decode(replies[0].ok.payload.to_bytes(), FlowField)
    assert coarse.u_mps.shape == (80, 71) and coarse.grid == spec

    sim.stop()
    time.sleep(0.5)
    with col.lock:
        fixes, truth = list(col.fixes), list(col.truth)
    assert len(truth) >= 20
    t_truth_max = max(m.t_s for m in truth)
    sigma = model.params.gps_noise_m
    errs = []
    for i in sorted(ids):
        fs = [f for f in fixes if f.drifter_id == i and f.t_s <= t_truth_max]
        assert len(fs) >= 10, i
        t = np.array([f.t_s for f in fs])
        assert np.all(np.diff(t) > 0)  # in order, no duplicates
        xy = np.array([[f.x_m, f.y_m] for f in fs])
        err = np.hypot(*(xy - truth_at(truth, i, t)).T)
        errs.append(err)
        assert err.max() < 6 * sigma, (i, err.max())
        assert fs[-1].role == ("validation" if i >= 10 else "fit")
        ve = np.array([f.ve_mps for f in fs])
        assert np.all(np.isfinite(ve)) and np.all(np.abs(ve) < 0.6)
    all_err = np.concatenate(errs)
    # 2D Gaussian noise of sigma per axis: RMS radial error sigma*sqrt(2)
    assert 0.6 * sigma * np.sqrt(2) < np.sqrt(np.mean(all_err ** 2)) < 1.4 * sigma * np.sqrt(2)


def test_faulty_link_accounts_for_every_sentence(services, bus, tmp_path):
    col = Collector(bus)
    time.sleep(0.3)
    faults = {"drop": 0.05, "corrupt": 0.05, "duplicate": 0.05, "delay": 0.1, "stale": 0.03, "jump": 0.03,
              "off_domain": 0.02, "garbage": 0.05, "silent": [[4, 60, 240]], "seed": 11}
    ledger = tmp_path / "ledger.jsonl"
    # 20x: a good report has 1.5 s of wall time before it would be stale (loaded CI)
    clock, gw, sim = start_pipeline(services, tmp_path, scale=20.0,
                                    sim_args=("--faults", json.dumps(faults), "--ledger", str(ledger)))
    t_start = clock.now()
    assert col.wait(lambda c: len(c.fixes) >= 12 * 24, 40)
    sim.stop()
    entries = [json.loads(x) for x in ledger.read_text().splitlines()]
    sent = [e for e in entries if e["line"]]
    # every line the simulator sent reached the gateway and was counted
    assert col.wait(lambda c: "gateway" in c.status and c.status["gateway"].counters.get("lines") == len(sent), 10), \
        (len(sent), col.status.get("gateway"))
    time.sleep(0.3)
    with col.lock:
        fixes = list(col.fixes)
        gc = dict(col.status["gateway"].counters)
    fates = {}
    for e in entries:
        fates[e["fate"]] = fates.get(e["fate"], 0) + 1
    for f in ("good", "delay", "drop", "corrupt", "duplicate", "stale", "jump", "garbage", "silent", "static"):
        assert fates.get(f, 0) > 0, (f, fates)
    mmsi_to_id = {d.mmsi: d.id for d in SCENARIO.drifter_deployments[0].drifters}
    expected = sorted((mmsi_to_id[e["mmsi"]], e["t_report_s"]) for e in sent if e["fate"] in ("good", "delay"))
    got = sorted((f.drifter_id, f.t_s) for f in fixes)
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    assert got == expected, (missing[:5], extra[:5], len(got), len(expected), gc)  # each good report once
    assert gc["accepted"] == len(expected)
    assert gc.get("rejected_checksum", 0) == fates["corrupt"]
    assert gc.get("rejected_duplicate", 0) == fates["duplicate"]
    assert gc.get("rejected_stale", 0) == fates["stale"]
    assert gc.get("rejected_malformed", 0) == fates["garbage"]
    wild = sum(gc.get(f"rejected_{r}", 0) for r in ("implausible_jump", "implausible_speed", "outside_domain"))
    assert wild == fates.get("jump", 0) + fates.get("off_domain", 0)
    assert gc["ignored_type_24"] == fates["static"]
    assert gc["rejected"] == sum(fates.get(f, 0) for f in ("corrupt", "duplicate", "stale", "garbage", "jump",
                                                             "off_domain"))
    assert gc["lines"] == gc["accepted_lines"] + gc["rejected"] + gc["ignored"] + gc["pending_lines"]
    # the silent drifter sent nothing in its window
    t_dep = SCENARIO.drifter_deployments[0].time_s
    silent = [f.t_s - t_dep for f in fixes if f.drifter_id == 4]
    assert not [s for s in silent if 60 <= s < 240] and any(s >= 240 for s in silent)
    # the status names the last fix of every drifter
    assert set(col.status["gateway"].detail["last_fix"]) == {str(i) for i in mmsi_to_id.values()}
    assert t_start >= t_dep
