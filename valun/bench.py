"""``valun bench <name>``: benchmarks that print one JSON document on stdout."""
from __future__ import annotations

import importlib
import sys

BENCHES = {
    "flowfit": "services.flow_fit.bench:main",
    "solver": "services.flow_fit.bench:solver_main",
    "field": "services.gcs.bench:main",
    "scale": "services.gcs.bench_scale:main",
    "strategies": "simulators.mission.bench:main",
    "detector": "services.detector.bench:main",
    "mission": "services.mission.bench:main",
    "gateway": "services.drifter_gateway.bench:main",
    "web": "services.web.bench:main",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHES:
        print(f"usage: valun bench {{{'|'.join(BENCHES)}}} [options]", file=sys.stderr)
        return 2
    mod, func = BENCHES[argv[0]].split(":")
    return int(getattr(importlib.import_module(mod), func)(argv[1:]) or 0)
