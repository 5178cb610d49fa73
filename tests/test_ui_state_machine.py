"""A Hypothesis state machine over what a student does in the page, driving the scoped routes
(``/api/sessions/{id}/...``) of a session of their own on a real server on loopback (the API
without its 3D view, this module's own; one server and one session for the whole run,
brought back to the standard scenario at the start of each example: a server per example
would cost ~3 s each). A follower of the same session tries to write now and then: 403, and
nothing changes.

Rules: set the target (valid, and out of range / NaN / garbage: 422 and nothing changes),
switch the controller, change weights, horizons and speed limits (valid and invalid), reset,
pause and resume, name the session, let time pass. Invariants after every step: the state is
finite (strict JSON); the command ``u`` is within the joints' speed limits, and within the MV
limits except while it falls to a just-lowered one (at the rate bound: never growing
meanwhile); the configuration equals the last one accepted; the target, pause state and
label are the last accepted ones; the loop is alive; the shared arm is never touched.

Horizons stay on ones the rest of the suite compiles anyway ((5, 3) for every controller,
(8, 4) for AMPC): a new horizon starts a C compile that takes minutes."""

from __future__ import annotations

import collections
import json
import math
import time

import httpx
import pytest
from helpers import running_server
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

SERVER = {}  # the module's server, for the machine (Hypothesis builds it without fixtures)
STATS = collections.Counter()  # steps checked, changes rejected, accepted
MV_TOL = 1e-6  # rad/s over the limit tolerated (float round trip)


@pytest.fixture(scope="module", autouse=True)
def ui_server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("mpclab-ui"), viser=False) as server:
        lab = server.new_session(label="student")
        SERVER["s"] = lab
        SERVER["server"] = server
        try:
            yield server
        finally:
            SERVER.clear()


def _strict(text: str):
    def bad(name):
        raise AssertionError(f"bare {name} in a JSON answer")

    return json.loads(text, parse_constant=bad)


def _finite(x) -> bool:
    if isinstance(x, float):
        return math.isfinite(x)
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return True


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


finite = st.floats(allow_nan=False, allow_infinity=False)
garbage = st.one_of(
    st.just(float("nan")),
    st.just(float("inf")),
    st.just(-float("inf")),
    st.text(max_size=5),
    st.booleans(),
    st.none(),
    st.lists(finite, max_size=2),
    st.dictionaries(st.text(max_size=3), finite, max_size=2),
)
weights = st.lists(st.floats(0.0, 1e4), min_size=6, max_size=6)

#: invalid configuration changes: (body, the field the 422 names)
BAD_CONFIG = [
    ({"mpc": {"prediction_horizon": 3, "control_horizon": 4}}, "mpc.control_horizon"),
    ({"mpc": {"control_horizon": 9}}, "mpc.control_horizon"),
    ({"mpc": {"prediction_horizon": 0}}, "mpc.prediction_horizon"),
    ({"mpc": {"prediction_horizon": 1000}}, "mpc.prediction_horizon"),
    ({"mpc": {"mv_max_deg_s": [0, 250, 250, 320, 320, 420]}}, "mpc.mv_max_deg_s[0]"),
    ({"mpc": {"mv_max_deg_s": [250, 250, 250, 320, 320, 500]}}, "mpc.mv_max_deg_s[5]"),
    ({"mpc": {"mv_rate_max_deg": [10, 10, 10, -1, 10, 10]}}, "mpc.mv_rate_max_deg[3]"),
    ({"mpc": {"ecr": -1.0}}, "mpc.ecr"),
    ({"mpc": {"position_min_m": [0.7, -0.58, -0.112]}}, "mpc.position_min_m[0]"),
    ({"pid": {"kp": [1, 1, 1, 1, 1, -1]}}, "pid.kp[5]"),
    ({"controller": "pid"}, "controller"),
]


class UIMachine(RuleBasedStateMachine):
    """The model: the last accepted configuration, target, pause state."""

    def __init__(self):
        super().__init__()
        self.s = SERVER["s"]
        self.config = None
        self.limit = None  # rad/s: the accepted MV limits
        self.allow = None  # rad/s: what |u| may be now (above the limit while it decelerates)
        self.urdf = None  # rad/s: the joints' own speed limits
        self.target = None
        self.paused = False
        self.label = None
        self.rejected = 0
        self.shared = None  # the shared arm's target: a session's changes never reach it

    # ------------------------------------------------------------------ helpers
    def _accept_config(self, cfg: dict) -> None:
        """A new accepted configuration. A lower MV limit cannot hold at once: the command
        falls to it at the rate bound, so |u| may stay above it, never growing, until it is
        within."""
        self.config = cfg
        STATS["accepted configurations"] += 1
        limit = [math.radians(v) for v in cfg["mpc"]["mv_max_deg_s"]]
        self.urdf = [math.radians(v) for v in cfg["limits"]["joint_speed_deg_s"]]
        if self.limit is None:
            self.allow = list(limit)
        else:
            self.allow = [max(a, old) for a, old in zip(self.allow, self.limit, strict=True)]
        self.limit = limit

    def _check_command(self, u: list[float]) -> None:
        for i, v in enumerate(u):
            assert abs(v) <= self.urdf[i] + MV_TOL, ("u over the joint's speed limit", i, v)
            assert abs(v) <= max(self.limit[i], self.allow[i]) + MV_TOL, (
                "u over the MV limit (and not falling to it)",
                i,
                v,
                self.limit[i],
                self.allow[i],
            )
            self.allow[i] = abs(v) if abs(v) > self.limit[i] else self.limit[i]

    def _reject(self, r: httpx.Response, field: str | None = None) -> None:
        assert r.status_code == 422, (r.status_code, r.text)
        body = _strict(r.text)
        if field is not None:
            assert field in {d["field"] for d in body["detail"]}, body
        self.rejected += 1
        STATS["rejected"] += 1

    def _horizons(self) -> tuple[int, int]:
        m = self.config["mpc"]
        return m["prediction_horizon"], m["control_horizon"]

    # ------------------------------------------------------------------ start
    @initialize()
    def standard(self):
        self.s.standard()
        self.limit = None
        self._accept_config(self.s.config())
        state = self.s.state()
        self.target = state["target"]
        self.label = state["label"]
        self.paused = False
        self.shared = SERVER["server"].state()["target"]

    # ------------------------------------------------------------------ target
    @rule(
        fx=st.floats(0, 1),
        fy=st.floats(0, 1),
        fz=st.floats(0, 1),
        roll=st.floats(-180, 180),
        pitch=st.floats(-180, 180),
        yaw=st.floats(-180, 180),
    )
    def set_target(self, fx, fy, fz, roll, pitch, yaw):
        lo, hi = self.config["mpc"]["position_min_m"], self.config["mpc"]["position_max_m"]
        xyz = [
            min(max(lo[i] + f * (hi[i] - lo[i]), lo[i]), hi[i]) for i, f in enumerate((fx, fy, fz))
        ]
        body = {"x": xyz[0], "y": xyz[1], "z": xyz[2], "roll": roll, "pitch": pitch, "yaw": yaw}
        r = self.s.post("/target", body)
        assert r.status_code == 200, r.text
        self.target = [*xyz, *(math.radians(a) for a in (roll, pitch, yaw))]

    @rule(field=st.sampled_from(["x", "y", "z", "roll", "pitch", "yaw"]), value=garbage)
    def set_target_garbage(self, field, value):
        body = {"x": 0.4, "y": 0.0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0, field: value}
        raw = json.dumps(body)  # NaN and Infinity go as the bare tokens a client may send
        self._reject(self.s.post("/target", raw=raw), field)

    @rule(
        field=st.sampled_from(["x", "y", "z", "roll", "pitch", "yaw"]), excess=st.floats(1e-3, 1e6)
    )
    def set_target_out_of_range(self, field, excess):
        body = {"x": 0.4, "y": 0.0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}
        if field in ("x", "y", "z"):
            i = "xyz".index(field)
            body[field] = self.config["mpc"]["position_max_m"][i] + excess
        else:
            body[field] = 180 + excess
        self._reject(self.s.post("/target", body), field)

    @rule(raw=st.sampled_from(["", "null", "[]", '"go"', "{", '{"x": 0.4}', "x" * 50]))
    def set_target_malformed(self, raw):
        r = self.s.post("/target", raw=raw)
        assert r.status_code in (400, 422), r.text
        _strict(r.text)
        self.rejected += 1
        STATS["rejected"] += 1

    # ------------------------------------------------------------------ controller
    @precondition(lambda self: self._horizons() == (5, 3))
    @rule(name=st.sampled_from(["lmpc", "ampc", "nmpc"]))
    def switch_controller(self, name):
        r = self.s.post("/controller", {"name": name})
        assert r.status_code == 200, r.text
        self._accept_config(r.json())
        assert self.config["controller"] == name

    @rule(name=st.one_of(st.sampled_from(["pid", "LMPC", "", "mpc"]), st.integers(), st.none()))
    def switch_controller_garbage(self, name):
        self._reject(self.s.post("/controller", {"name": name}), "name")

    # ------------------------------------------------------------------ configuration
    @rule(output=weights, mv=weights, rate=weights)
    def change_weights(self, output, mv, rate):
        r = self.s.put(
            "/config",
            {"mpc": {"output_weights": output, "mv_weights": mv, "mv_rate_weights": rate}},
        )
        assert r.status_code == 200, r.text
        self._accept_config(r.json())

    @rule(fractions=st.lists(st.floats(0.05, 1.0), min_size=6, max_size=6))
    def change_speed_limits(self, fractions):
        urdf = self.config["limits"]["joint_speed_deg_s"]
        limits = [f * v for f, v in zip(fractions, urdf, strict=True)]
        r = self.s.put("/config", {"mpc": {"mv_max_deg_s": limits}})
        assert r.status_code == 200, r.text
        self._accept_config(r.json())

    @rule(horizons=st.sampled_from([(5, 3), (8, 4)]))
    def change_horizons(self, horizons):
        if horizons == (8, 4) and self.config["controller"] != "ampc":
            horizons = (5, 3)  # (8, 4) is compiled for AMPC only
        p, m = horizons
        r = self.s.put("/config", {"mpc": {"prediction_horizon": p, "control_horizon": m}})
        assert r.status_code == 200, r.text
        self._accept_config(r.json())

    @rule(case=st.sampled_from(BAD_CONFIG), with_valid=st.booleans())
    def change_config_invalid(self, case, with_valid):
        body, field = case
        body = json.loads(json.dumps(body))
        if with_valid:  # a valid change that travels with it must not be applied either
            body["plant"] = "ideal" if self.config["plant"] == "dynamic" else "dynamic"
        self._reject(self.s.put("/config", body), field)

    @rule(
        name=st.sampled_from(["output_weights", "mv_weights", "mv_rate_weights"]),
        index=st.integers(0, 5),
        value=st.one_of(
            st.floats(max_value=-1e-9, allow_nan=False),
            st.floats(1e4 + 1, 1e300),
            st.just(float("nan")),
            st.just(float("inf")),
        ),
    )
    def change_weight_invalid(self, name, index, value):
        w = [1.0] * 6
        w[index] = value
        raw = json.dumps({"mpc": {name: w}})
        self._reject(self.s.put("/config", raw=raw), f"mpc.{name}[{index}]")

    # ------------------------------------------------------------------ run control
    @rule()
    def reset(self):
        r = self.s.post("/reset")
        assert r.status_code == 200, r.text
        assert r.json()["t"] < 0.5

    @rule()
    def pause(self):
        assert self.s.post("/pause").json()["paused"] is True
        self.paused = True

    @rule()
    def resume(self):
        assert self.s.post("/resume").json()["paused"] is False
        self.paused = False

    # ------------------------------------------------------------------ label, follower
    @rule(label=st.text(alphabet="abcXYZ019 .,'()-_", max_size=40))
    def set_label(self, label):
        r = self.s.put("/label", {"label": label})
        assert r.status_code == 200, r.text
        self.label = label.strip()
        assert r.json() == {"label": self.label}

    @rule(
        label=st.one_of(st.text(min_size=41, max_size=60), st.sampled_from(["<b>", "a;b", "é\n"]))
    )
    def set_label_invalid(self, label):
        if len(label) <= 40 and all(c.isalnum() or c in " .,'()-_" for c in label):
            label = label + "<"
        self._reject(self.s.put("/label", {"label": label}), "label")

    @rule(
        write=st.sampled_from(
            [
                ("POST", "/target", {"x": 0.3, "y": 0, "z": 0.3, "roll": 0, "pitch": 0, "yaw": 0}),
                ("POST", "/pause", None),
                ("POST", "/resume", None),
                ("POST", "/reset", None),
                ("PUT", "/config", {"mpc": {"ecr": 1.0}}),
                ("POST", "/controller", {"name": "lmpc"}),
                ("PUT", "/label", {"label": "follower"}),
            ]
        )
    )
    def follower_writes(self, write):
        method, path, body = write
        r = self.s.follower().request(method, path, json=body)
        assert r.status_code == 403, (path, r.status_code, r.text)
        assert _strict(r.text)["detail"][0]["field"] == "session"
        STATS["follower refused"] += 1

    @rule(seconds=st.sampled_from([0.05, 0.2]))
    def time_passes(self, seconds):
        t0 = self.s.state()["t"]
        time.sleep(seconds)
        t1 = self.s.state()["t"]
        if self.paused:
            assert t1 == t0
        else:
            self.s.wait_for(lambda st: st["t"] > t0, timeout=5)

    # ------------------------------------------------------------------ invariants
    @invariant()
    def consistent(self):
        if self.config is None:
            return
        STATS["checks"] += 1
        r = self.s.get("/state")
        assert r.status_code == 200
        state = _strict(r.text)
        for key in ("t", "q", "qd", "u", "y", "target"):
            assert _finite(state[key]), (key, state[key])
        self._check_command(state["u"])
        assert self.s.config() == self.config  # the last accepted configuration
        assert state["controller"] == self.config["controller"]
        assert state["paused"] is self.paused
        assert state["label"] == self.label and state["role"] == "leader"
        for i, (a, b) in enumerate(zip(state["target"], self.target, strict=True)):
            d = a - b if i < 3 else _wrap(a - b)
            assert abs(d) < 1e-9, ("target", i, state["target"], self.target)
        if not self.paused:  # the loop is alive (its counters restart with a reset)
            alive = self.s.wait_for(lambda st: st["loop"]["steps"] > 0, timeout=5)
            assert alive["loop"]["steps"] > 0, alive["loop"]
        assert SERVER["server"].state()["target"] == self.shared  # the shared arm: untouched


UIMachine.TestCase.settings = settings(
    max_examples=20,
    stateful_step_count=20,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)


@pytest.mark.timeout(300)
def test_ui_state_machine():
    t0 = time.monotonic()
    STATS.clear()
    UIMachine.TestCase("runTest").runTest()
    wall = time.monotonic() - t0
    print(f"UI state machine: {dict(STATS)} in {wall:.0f} s")
    assert STATS["rejected"] > 30 and STATS["accepted configurations"] > 15
    assert STATS["follower refused"] >= 2
    assert wall < 120
