"""Schemathesis over the server's own /openapi.json, against a real server on loopback (the
API without its 3D view, this module's own): every operation, the scoped
(``/api/sessions/{key}/...``, on a real session's key) and the unscoped ones, the teacher's
(with and without the token), valid and invalid input (positive and negative generation),
and not one 5xx; every JSON answer is strict JSON; the server's log holds no traceback.

Bounded: MAX_EXAMPLES per operation, no shrinking. Valid horizons are mapped to the default
ones (5, 3) and a valid comparison to 0.5 s, so the run never starts minutes of C compiles or
long comparisons (those paths have their own tests); everything else goes to the server as
generated. The WebSocket is not in the OpenAPI schema (tests/test_security.py and
scripts/soak.py cover it)."""

from __future__ import annotations

import json
import time

import pytest
import requests
import schemathesis
from helpers import running_server, server_errors
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

MAX_EXAMPLES = 30  # per operation: half positive, half negative (fewer when fewer exist)


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    # sessions made by the fuzzer pause soon, so their races stop using the CPU
    # idle sessions pause after 3 s (exercised); none is reaped while the fuzzing runs
    env = {"MPCLAB_IDLE_PAUSE_S": "3", "MPCLAB_IDLE_REAP_S": "600"}
    with running_server(tmp_path_factory.mktemp("mpclab-fuzz"), env, viser=False) as server:
        yield server


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def tame(case) -> None:
    """Valid horizons -> (5, 3); a valid comparison -> 0.5 s; a valid study -> 2 trials of
    1 s on the standard move. Invalid values stay."""
    body = case.body
    if not isinstance(body, dict):
        return
    if case.method == "PUT" and case.path.endswith("/config"):
        mpc = body.get("mpc")
        if isinstance(mpc, dict):
            for name, default in (("prediction_horizon", 5), ("control_horizon", 3)):
                v = mpc.get(name)
                if _is_int(v) and 1 <= v <= 100:
                    mpc[name] = default
    if case.method == "POST" and case.path.endswith("/compare"):
        v = body.get("duration_s")
        if isinstance(v, (int, float)) and not isinstance(v, bool) and 0.5 <= v <= 60:
            body["duration_s"] = 0.5
    if case.method == "POST" and case.path.endswith("/study"):  # a valid study: 2 short trials
        v = body.get("trials")
        if _is_int(v) and 1 <= v <= 200:
            body["trials"] = min(v, 2)
        v = body.get("duration_s")
        if isinstance(v, (int, float)) and not isinstance(v, bool) and 1 <= v <= 30:
            body["duration_s"] = 1.0
        if isinstance(body.get("moves"), str) and "random" in body["moves"]:
            body["moves"] = "standard"


def _strict(text: str):
    def bad(name):
        raise ValueError(f"bare {name} in a JSON answer")

    return json.loads(text, parse_constant=bad)


def _teacher_op(path: str) -> bool:
    return path.startswith("/api/teacher/") or path == "/api/sessions"


@pytest.mark.timeout(600)
def test_schemathesis_finds_no_server_error(fuzz_server):
    """Every operation of /openapi.json, positive and negative cases. (Driven through
    schemathesis' strategies here: its pytest plugin's lazy loader does not run on this
    pytest.)"""
    schema = schemathesis.openapi.from_url(f"{fuzz_server.base}/openapi.json")
    schema.config.update(base_url=fuzz_server.base)
    operations = [r.ok() for r in schema.get_all_operations()]
    paths = {op.path for op in operations}
    scoped = {p for p in paths if p.startswith("/api/sessions/{key}/")}
    unscoped = {p.replace("/api/sessions/{key}", "/api") for p in scoped}
    assert len(scoped) >= 20 and unscoped <= paths, unscoped - paths  # each route both ways
    # the {key} routes get a real session's key (random keys are only 404s); not the lesson
    # variants, which run simulations (their own tests cover them), nor DELETE, which would
    # close it
    lab = fuzz_server.new_session(label="fuzzed")
    http = requests.Session()
    http.trust_env = False  # loopback only, never a proxy
    counts = {"cases": 0, "by_status": {}}
    errors = []
    teacher_headers: dict[str, bool] = {}  # operations called with the token now
    t0 = time.monotonic()
    for op in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            real_key = (
                "{key}" in op.path
                and not op.path.endswith("/variants")
                and op.method.upper() != "DELETE"
            )
            strategy = op.as_strategy(mode, path_parameters={"key": lab.id} if real_key else None)
            if _teacher_op(op.path) and mode is GenerationMode.POSITIVE:
                teacher_headers[op.label] = True  # the teacher's routes do their work
            else:
                teacher_headers.pop(op.label, None)

            @given(case=strategy)
            @settings(
                max_examples=MAX_EXAMPLES // 2 + 1,
                deadline=None,
                derandomize=True,
                database=None,
                phases=[Phase.explicit, Phase.generate],
                suppress_health_check=list(HealthCheck),
            )
            def run(case):
                tame(case)
                headers = {}
                if case.path and teacher_headers.get(case.operation.label):
                    headers["X-Teacher-Token"] = fuzz_server.teacher_token
                response = case.call(session=http, timeout=120, headers=headers)
                counts["cases"] += 1
                code = response.status_code
                counts["by_status"][code] = counts["by_status"].get(code, 0) + 1
                if code >= 500 and code != 503:  # (503: seats full, a refusal by design)
                    errors.append(
                        (
                            case.method,
                            case.formatted_path,
                            repr(case.body)[:300],
                            repr(case.query)[:200],
                            repr(case.headers)[:200],
                            response.text[:300],
                        )
                    )
                if code == 503:
                    assert "full" in response.json()["detail"][0]["msg"], response.text
                content_type = response.headers.get("content-type") or [""]
                if str(content_type[0]).startswith("application/json"):
                    _strict(response.text)

            try:
                run()
            except (Unsatisfiable, schemathesis.errors.SchemathesisError) as exc:
                if mode is GenerationMode.POSITIVE:
                    raise
                print(f"  {op.label} {mode.value}: {type(exc).__name__}")
    wall = time.monotonic() - t0
    print(
        f"schemathesis: {len(operations)} operations, {counts['cases']} cases in {wall:.0f} s, "
        f"{len(errors)} 5xx, by status {dict(sorted(counts['by_status'].items()))}"
    )
    assert not errors, errors[:5]
    assert counts["cases"] >= 5 * len(operations)
    assert sum(n for code, n in counts["by_status"].items() if code < 300) >= len(operations)
    assert not server_errors(fuzz_server.log_text()), server_errors(fuzz_server.log_text())[:3]
    # and the live loops still run: the shared arm and the fuzzed session
    for scope in (fuzz_server.shared, lab):
        scope.standard()
        t1 = scope.state()["t"]
        s = scope.wait_for(lambda s, t1=t1: s["t"] > t1 + 0.2 or s["t"] < t1, timeout=10)
        assert s["t"] > t1 + 0.2 or s["t"] < t1, scope
