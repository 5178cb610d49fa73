"""The state says when the target is unreachable or the arm near a singularity, with the
measure (real server on loopback), on the shared session and on a session of its own."""

from __future__ import annotations


def test_state_says_unreachable_and_then_reachable(lab):
    far = {"x": 0.55, "y": 0.35, "z": 0.35, "roll": 180.0, "pitch": 0.0, "yaw": 180.0}
    assert lab.post("/target", far).status_code == 200
    s = lab.wait_for(
        lambda s: s.get("diagnostics") and s["diagnostics"]["target"]["reachable"] is False,
        timeout=15,
    )
    d = s["diagnostics"]
    assert d["target"]["reachable"] is False, d
    assert d["target"]["wrist_distance_m"] > d["target"]["max_reach_m"]
    assert d["condition_number"] is None or d["condition_number"] >= 1.0
    assert isinstance(d["near_singular"], bool)
    near = {"x": 0.40, "y": 0.20, "z": 0.40, "roll": 180.0, "pitch": 0.0, "yaw": 150.0}
    assert lab.post("/target", near).status_code == 200
    s = lab.wait_for(
        lambda s: s.get("diagnostics") and s["diagnostics"]["target"]["reachable"] is True,
        timeout=15,
    )
    assert s["diagnostics"]["target"]["reachable"] is True, s["diagnostics"]
