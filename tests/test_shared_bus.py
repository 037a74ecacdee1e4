"""shared.bus beyond the router round trip (tests/test_bus_router.py): configuration
from the environment, handlers off the Zenoh callback thread (a slow one delays no
other), handler errors and queue overflow counted, the subscription keeps running."""
import json
import threading
import time

from conftest import eventually
from shared.bus import Bus, make_config
from shared.keys import Keys
from shared.messages import ClockState, ServiceStatus

K = Keys("bus_test")


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_config_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VALUN_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("VALUN_ZENOH_MODE", "peer")
    monkeypatch.delenv("VALUN_ZENOH_CONFIG", raising=False)
    conf = make_config()
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert _get(conf, "scouting/multicast/enabled") is False
    # explicit arguments win over the environment
    conf = make_config(mode="client", connect=["tcp/127.0.0.1:1"], listen=["tcp/127.0.0.1:2"])
    assert _get(conf, "mode") == "client" and _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:2"]
    monkeypatch.delenv("VALUN_ZENOH_CONNECT")
    monkeypatch.delenv("VALUN_ZENOH_MODE")
    conf = make_config()
    assert _get(conf, "mode") == "client" and _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9"] } }')
    monkeypatch.setenv("VALUN_ZENOH_CONFIG", str(f))
    conf = make_config()
    assert _get(conf, "mode") == "peer" and _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"]


def test_slow_and_failing_handlers_do_not_block_others(router):
    pub, sub = Bus(mode="client", connect=[router]), Bus(mode="client", connect=[router])
    try:
        release = threading.Event()
        fast, slow_seen = [], []

        def slow(key, msg):
            slow_seen.append(msg)
            release.wait(10)

        def failing(key, msg):
            raise RuntimeError("handler bug")

        sub.subscribe(K.status("*"), slow, expect=ServiceStatus)
        sub.subscribe(K.status("*"), failing, expect=ServiceStatus)
        tiny = sub.subscribe(K.status("*"), lambda k, m: release.wait(10), expect=ServiceStatus, maxsize=2)
        done = threading.Event()
        sub.subscribe(K.clock, lambda k, m: (fast.append(m), len(fast) == 20 and done.set()), expect=ClockState)
        time.sleep(0.3)
        for n in range(10):
            pub.publish(K.status("s"), ServiceStatus("s", str(n), float(n), "running"))
        for n in range(20):
            pub.publish(K.clock, ClockState(0.0, float(n), 1.0))
        assert done.wait(5), "a blocked handler delayed another subscription"
        assert [m.t0_mission_s for m in fast] == [float(n) for n in range(20)]  # in order
        # the slow handler took the first status and sits on it (polled: a loaded machine
        # may deliver the statuses after the clock states)
        assert eventually(lambda: len(slow_seen) == 1, 5.0) and len(slow_seen) == 1
        assert eventually(lambda: sub.counters["handler_errors"] == 10, 5.0)
        time.sleep(0.3)
        assert len(slow_seen) == 1
        assert sub.counters["handler_errors"] == 10
        assert tiny.dropped >= 7 and sub.counters["queue_overflow"] >= 7
        release.set()
        t_end = time.time() + 5
        while len(slow_seen) < 10 and time.time() < t_end:
            time.sleep(0.05)
        assert len(slow_seen) == 10  # nothing lost on a queue with room
        assert sub.get_latest(K.status("*")) == []  # no state stream was published
    finally:
        release.set()
        pub.close()
        sub.close()
    sub.close()  # closing twice is harmless
    pub.publish(K.clock, ClockState(0.0, 0.0, 1.0))  # a put after close is dropped, not raised
