"""The m snapshot the GCS publishes (services.gcs.station.snapshot_blocks): the mass is kept
block by block, Valun Bay keeps its 4-cell blocks, and a large grid gets blocks wide
enough that a snapshot stays within its cell budget (what the bus and the web map carry)."""
import numpy as np

from services.gcs.bench_scale import synthetic_grid
from services.gcs.station import snapshot_blocks
from shared.messages import FieldSnapshot, decode, encode
from shared.scenario import load_scenario


def test_valun_bay_snapshot_keeps_4_cell_blocks_and_the_mass():
    g = load_scenario("valun_bay").grid
    m = np.random.default_rng(0).random(g.shape) * g.sea
    m /= m.sum()
    spec, blocks = snapshot_blocks(m, g, 4, 40_000)
    assert spec.cell_m == 4 * g.cell_m and (spec.ny, spec.nx) == (-(-g.ny // 4), -(-g.nx // 4))
    assert blocks.dtype == np.float32 and blocks.shape == (spec.ny, spec.nx)
    assert abs(float(blocks.sum(dtype=np.float64)) - 1.0) < 1e-5
    # a block holds the sum of its cells
    assert blocks[3, 5] == np.float32(m[12:16, 20:24].sum())


def test_a_million_cells_gets_wider_blocks_within_the_budget():
    g = synthetic_grid(1_000_000)
    m = np.zeros(g.shape)
    m[g.ny // 2, g.nx // 2] = 1.0
    spec, blocks = snapshot_blocks(m, g, 4, 40_000)
    assert spec.ny * spec.nx <= 40_000
    k = spec.cell_m / g.cell_m
    assert k > 4 and spec.nx == -(-g.nx // int(k))
    assert float(blocks.sum()) == 1.0
    msg = FieldSnapshot(0.0, spec, blocks, 0.0, 0.0, 0.0, 1.0, 0)
    payload = encode(msg)
    assert len(payload) < 200_000                      # bytes on the bus, once a second
    back = decode(payload, FieldSnapshot)
    assert np.array_equal(np.asarray(back.m), blocks)
