"""A camera failing 9 images in 10 (the paper's first mission), with the whole mission
as real processes: the GCS's m, and so eta, reflects only the successful captures.

The paper: Ivić et al., "UAV-Supported Maritime Search System: Experience from Valun Bay Field Trials".
"""
import dataclasses

import numpy as np
import pytest

from services.gcs.checkpoint import CaptureJournal
from services.mission.mission import run_mission
from tests.fault_support import gcs_station, short_mission

# heavy (deselected by default) since 18 Dec: whether UAV 2's failed frames lie over m depends on how far a wall-clock-paced search got: on the 18 Dec machine it failed 2 of 4 runs (frames over empty sea), passed 2; run with -m heavy, and make it robust before
# putting it back in the default suite
pytestmark = [pytest.mark.timeout(300), pytest.mark.heavy]


def test_camera_failing_nine_in_ten_changes_m_only_with_successful_captures(tmp_path):
    run = tmp_path / "run"
    seen = {}

    def on_end(ctx):
        # the GCS's own account while every service is still up
        seen["gcs"] = ctx.rec.record.statuses.get("gcs")
        seen["snapshot"] = ctx.rec.record.last_snapshot

    # the failing UAV keeps searching (by default HEDAC sends a failing camera home)
    metrics = run_mission(short_mission(run, capture_fail={1: 0.9}, on_end=on_end,
                                        extra_args={"gcs": ["--keep-failed-cameras"]}))
    assert metrics["restarts"].get("gcs") == 0, metrics["restarts"]
    caps = list(CaptureJournal.read(run / "state" / "gcs"))
    by_id = {c.capture_id: c for c in caps}
    ok = [c for c in by_id.values() if c.success]
    failed = [c for c in by_id.values() if not c.success]
    n = len(by_id)
    assert n >= 40, f"only {n} captures reached the GCS"
    # 9 in 10 fail: binomial(n, 0.1) successes, well inside 4 sigma
    assert abs(len(ok) - 0.1 * n) <= 4 * np.sqrt(n * 0.09) + 1, (len(ok), n)
    assert ok, "no successful capture at all: nothing to compare"

    # the service's counters (its last status and snapshot on the bus may predate the
    # last few captures; its final checkpoint has them all): failed captures are
    # recorded as seen but never applied
    gcs, snap = seen["gcs"], seen["snapshot"]
    assert gcs is not None and snap is not None
    assert gcs.counters["captures_applied"] <= len(ok) and snap.captures_applied <= len(ok)
    assert gcs.counters["captures_applied"] + gcs.counters.get("captures_failed", 0) >= n - 10
    st = gcs_station(run)
    assert st.counters["captures_reapplied"] == 0      # the checkpoint at stop had everything
    assert st.counters["captures_applied"] == len(ok), dict(st.counters)
    assert st.counters["captures_failed"] == len(failed), dict(st.counters)
    assert st.applied == set(by_id)

    # applying the failed captures again (fresh ids, so not de-duplicated) changes m by
    # nothing, whereas the same frames as successes would have lowered eta
    m0, eta0 = st.field.m.copy(), st.field.eta
    for c in failed:
        assert not st.on_capture(dataclasses.replace(c, capture_id=c.capture_id + "-again"))
    np.testing.assert_array_equal(st.field.m, m0)
    assert st.field.eta == eta0
    tl = st.timeline
    older = sum(tl.index_at(c.t_s, "ceil") <= tl.oldest_kept for c in failed)
    beyond0 = st.counters["captures_beyond_replay"]
    applied = sum(st.on_capture(dataclasses.replace(c, capture_id=c.capture_id + "-ok", success=True))
                  for c in failed)
    # (the restored station keeps states from its checkpoint's base, 120 s back, on:
    # frames older than that go in at the next control step, counted)
    st.advance(st.field.t_s + st.guidance.control_dt_s)
    # (every frame older than the kept states is counted; how many there are depends on how
    # far the search got, which a loaded machine changes: test_gcs_timeline covers the rule)
    assert st.counters["captures_beyond_replay"] - beyond0 == older, (older, dict(st.counters))
    # (the first frames are taken on the way out, over an empty sea: eta barely moves)
    assert applied == len(failed) and st.field.eta > eta0 + 0.02, (eta0, st.field.eta)

    # eta in the report is the GCS's eta: it fell only through the successful frames
    assert metrics["eta_final"] == pytest.approx(seen["snapshot"].eta, abs=1e-5)
