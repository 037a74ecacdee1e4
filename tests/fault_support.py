"""Shared pieces of the fault tests (tests/test_faults_*.py): a short, fast mission and
the GCS state it leaves on disk."""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import pytest

from services.gcs.checkpoint import resume
from services.gcs.station import Station, StationConfig
from services.mission.mission import MissionOptions
from shared.scenario import load_scenario
from tests import netns


def short_mission(run_dir: Path, **kw) -> MissionOptions:
    """One UAV, a few minutes of search, no detector or web map, fast clocks, short fits:
    a whole mission in about a minute and a half of wall time on 2 loaded cores."""
    extra = {"flow-fit": ["--budget-s", "2"]}
    extra.update(kw.pop("extra_args", {}))
    opts = dict(n_uavs=1, search_minutes=4, detector=False, web=False, drift_scale=150.0, search_scale=10.0,
                run_dir=run_dir, progress_s=5.0, extra_args=extra, free_mavlink_ports=True)
    opts.update(kw)
    return MissionOptions(**opts)


def gcs_station(run_dir: Path) -> Station:
    """A Station restored from the GCS's state dir of a finished run (its checkpoint plus
    the journalled captures the checkpoint had not applied)."""
    scenario = load_scenario(run_dir / "scenario.toml")
    st = Station(scenario, StationConfig(1, "hedac"))   # the leeways come back with the checkpoint
    resume(st, run_dir / "state" / "gcs")
    return st


@contextlib.contextmanager
def joined_host_or_skip(name: str) -> Iterator[netns.JoinedHost]:
    """A namespace joined to the machine (tests/netns.py), or the test skipped with the
    reason namespaces cannot be used here."""
    reason = netns.unavailable()
    if reason:
        pytest.skip(reason)
    with netns.joined_host(name) as host:
        yield host
