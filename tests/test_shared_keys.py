"""shared.keys: every key is rooted at valun/<scenario>/, ids and wildcards fill in, and
bad scenario names are refused."""
import pytest
import zenoh

from shared.keys import ROOT, Keys

K = Keys("valun_bay")


def test_the_root_is_the_scenario():
    assert K.scenario == "valun_bay" and K.base == f"{ROOT}/valun_bay"


def test_keys_are_rooted_and_well_formed():
    keys = [K.drifter_fix(3), K.flow_field, K.field_snapshot, K.uav_command(1), K.uav_telemetry(2),
            K.uav_capture(1), K.detection(2), K.status("gateway"), K.alive("gateway", "a"), K.clock,
            K.sim_truth, K.sim_current, K.operator_action("gcs"), K.action_ack]
    assert len(set(keys)) == len(keys)
    for k in keys:
        assert k.startswith(f"{ROOT}/valun_bay/")
        zenoh.KeyExpr(k)  # raises on an invalid key expression
    assert K.drifter_fix(7) == "valun/valun_bay/drifters/7/fix"
    assert K.uav_telemetry(1) == "valun/valun_bay/uav/1/telemetry"


def test_wildcards_match_the_concrete_keys():
    pairs = [(K.drifter_fix(), K.drifter_fix(12)), (K.uav_command(), K.uav_command(2)),
             (K.uav_capture(), K.uav_capture(1)), (K.status(), K.status("flow-fit")),
             (K.alive(), K.alive("uav-agent", "2")), (K.everything, K.flow_field), (K.everything, K.drifter_fix(1))]
    for pattern, concrete in pairs:
        assert zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(concrete)), (pattern, concrete)
    assert not zenoh.KeyExpr(K.drifter_fix()).intersects(zenoh.KeyExpr(K.uav_telemetry(1)))
    assert not zenoh.KeyExpr(Keys("other").everything).intersects(zenoh.KeyExpr(K.flow_field))


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x$y", "q?", "h#"])
def test_bad_scenario_names(bad):
    with pytest.raises(ValueError, match="scenario"):
        Keys(bad)
