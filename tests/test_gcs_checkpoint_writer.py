"""The GCS's checkpoint writer (services.gcs.checkpoint.CheckpointWriter): written off the
control loop, the newest state wins, a flush leaves the last one on disk, an unwritable
directory is counted and logged, never raised."""
import numpy as np

from services.gcs.checkpoint import CheckpointWriter, load_checkpoint
from services.gcs.field import ProbabilityField
from shared.scenario import load_scenario


def _parts(grid, n):
    m = np.zeros(grid.shape)
    m[100, 100] = 1.0
    fld = ProbabilityField(grid, m, t_s=float(n))
    return fld, {"n": n}, {"extra": np.full(3, float(n))}


def test_background_writes_leave_the_newest_state(tmp_path):
    g = load_scenario("valun_bay").grid
    w = CheckpointWriter(tmp_path)
    for n in range(6):
        w.submit(_parts(g, n))
    w.flush()
    got = load_checkpoint(tmp_path, g)
    assert got is not None
    fld, meta, arrays = got
    assert meta["n"] == 5 and fld.t_s == 5.0 and np.all(arrays["extra"] == 5.0)
    assert w.written + w.superseded == 6 and w.written >= 2 and w.errors == 0
    w.submit(_parts(g, 9), wait=True)               # on exit: in the caller's thread
    assert load_checkpoint(tmp_path, g)[1]["n"] == 9


def test_unwritable_state_dir_is_counted(tmp_path):
    g = load_scenario("valun_bay").grid
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    w = CheckpointWriter(blocker / "state")
    w.submit(_parts(g, 1))
    w.flush()
    w.submit(_parts(g, 2), wait=True)
    assert w.errors == 2 and w.written == 0
