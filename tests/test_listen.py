"""``valun listen`` against a real router: one JSON line per message, undecodable
payloads printed as error lines and counted, --count / --timeout exit codes."""
import json

import numpy as np

from shared.keys import Keys
from shared.messages import FlowField, GridSpec, ServiceStatus

KEYS = Keys("listen_test")


def _json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_listen_prints_messages_and_counts_errors(services, bus):
    p = services.start("listen", KEYS.everything, "--count", "3", "--timeout", "20")
    p.wait_for("valun listen ready", 20)
    # its subscription has reached this session through the router: nothing is put before
    for key in (KEYS.status("gw"), KEYS.drifter_fix(3), KEYS.flow_field):
        assert bus.wait_subscribers(key, 30), key
    assert not bus.wait_subscribers(Keys("nobody_listens").status("gw"), 0.5)
    bus.publish(KEYS.status("gw"), ServiceStatus("gw", "1", 12.5, "running", {"accepted": 4}))
    bus.put_raw(KEYS.drifter_fix(3), b"\x00\xffnot msgpack")
    u = np.arange(6, dtype=np.float32).reshape(2, 3)
    bus.publish(KEYS.flow_field, FlowField(100.0, GridSpec(0.0, 0.0, 20.0, 3, 2), u, -u))
    assert p.p.wait(20) == 0
    lines = _json_lines(p.output())
    assert len(lines) == 3
    status, bad, flow = lines
    assert status["key"] == KEYS.status("gw")
    assert status["msg"]["type"] == "ServiceStatus" and status["msg"]["counters"] == {"accepted": 4}
    assert bad["key"] == KEYS.drifter_fix(3) and "DecodeError" in bad["error"] and bad["bytes"] == 13
    assert flow["msg"]["type"] == "FlowField"
    assert flow["msg"]["u_mps"] == [[0, 1, 2], [3, 4, 5]]
    assert flow["msg"]["E_d_mps"] is None  # NaN -> null: the line stays valid JSON
    assert flow["msg"]["grid"]["nx"] == 3
    assert "3 messages, 1 undecodable" in p.output()


def test_listen_latest_and_timeout(services, bus):
    bus.publish_state(KEYS.status("fit"), ServiceStatus("fit", "a", 1.0, "running"))
    p = services.start("listen", KEYS.status("*"), "--latest", "--count", "1", "--timeout", "20")
    assert p.p.wait(20) == 0
    (line,) = _json_lines(p.output())
    assert line["msg"]["service"] == "fit"

    q = services.start("listen", KEYS.drifter_fix(), "--count", "2", "--timeout", "1.5")
    assert q.p.wait(60) == 1  # count not reached before the timeout: it gives up by itself
    assert "0 messages, 0 undecodable" in q.output()
