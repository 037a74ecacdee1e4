"""The bus over a real router process: pub/sub, latest-value queryable, liveliness,
corrupt payloads counted."""
import threading
import time

import numpy as np
from conftest import eventually

from shared.bus import Bus
from shared.keys import Keys
from shared.messages import FieldSnapshot, GridSpec, ServiceStatus


def test_pubsub_latest_and_liveliness(router):
    keys = Keys("t")
    a, b = Bus(mode="client", connect=[router]), Bus(mode="client", connect=[router])
    try:
        got, ev = [], threading.Event()

        def on(key, msg):
            got.append(msg)
            ev.set()

        b.subscribe(keys.status("*"), on, expect=ServiceStatus)
        b.subscribe(keys.status("*"), lambda k, m: None)  # a second subscriber on the same key
        time.sleep(0.5)
        a.put_raw(keys.status("junk"), b"\x93garbage")  # corrupt: counted, not delivered
        a.publish_state(keys.status("x"), ServiceStatus("x", "1", 1.0, "running", {"n": 3}))
        assert ev.wait(15)
        assert got[0].counters == {"n": 3}
        assert eventually(lambda: b.counters["decode_errors"] >= 1)
        latest = []
        assert eventually(lambda: latest.extend(b.get_latest(keys.status("*"), ServiceStatus)) or latest)
        assert [m.service for m in latest] == ["x"]
        a.alive(keys.alive("svc", "1"))
        assert eventually(lambda: b.alive_now(keys.alive("svc", "*")) == [keys.alive("svc", "1")])
        snap = FieldSnapshot(2.0, GridSpec(0, 0, 20, 4, 3), np.ones((3, 4), np.float32), 0.1, 0.0, 0.4, 1.0)
        a.publish_state(keys.field_snapshot, snap)
        replies = []
        assert eventually(lambda: replies.extend(b.get_latest(keys.field_snapshot)) or replies)
        late = replies[0]
        assert late.m.shape == (3, 4) and late.eta == 0.1
    finally:
        a.close()
        b.close()
