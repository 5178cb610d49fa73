"""Compiled functions are noted on disk by a stable key: a second process (a worker that
built them, then the server) loads the library without building the symbolic function, and
an index written by other builder code is never trusted."""

import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest
from mpclab.core import native

BUILD = textwrap.dedent(
    """
    import time
    import numpy as np
    from mpclab.core import native
    from mpclab.core.controllers import codegen
    from mpclab.core.robot import default_model
    calls = []
    real = codegen.build_qp_function
    codegen.build_qp_function = lambda *a, **k: calls.append(1) or real(*a, **k)
    f, _ = codegen.qp_functions(default_model(), "ampc", 7, 2, (0, 1, 2), "log")
    x = [np.linspace(0.1, 0.9, f.nnz_in(i)) for i in range(f.n_in())]
    out = np.concatenate([np.ravel(v) for v in f(*x)])
    print(len(calls), repr(float(out.sum())), f.class_name() == "External")
    """
)


def _run(env) -> tuple[int, float, bool]:
    out = subprocess.run(
        [sys.executable, "-c", BUILD], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    return int(out[0]), float(out[1]), out[2] == "True"


@pytest.mark.skipif(native._compiler() is None, reason="needs a C compiler")
def test_a_second_process_loads_the_library_without_building(tmp_path, monkeypatch):
    import os

    env = {**os.environ, "MPCLAB_CACHE_DIR": str(tmp_path)}
    env.pop("MPCLAB_NO_COMPILE", None)
    built, value, _ = _run(env)
    assert built == 1
    assert len(list((tmp_path / "index").iterdir())) == 2  # builder and post function
    again, value2, external = _run(env)
    assert again == 0  # not built: loaded from the index
    assert external
    assert value2 == pytest.approx(value, rel=1e-12)


def test_an_index_of_other_builder_code_is_not_trusted(tmp_path, monkeypatch):
    monkeypatch.setenv("MPCLAB_CACHE_DIR", str(tmp_path))
    key = ("test", "square", 3)
    x = ca.SX.sym("x", 3)
    f = ca.Function("mpclab_test_square", [x], [x * x])
    index = native.index_path(key)
    monkeypatch.setattr(native, "_code_digest", "another version of the builders")
    assert native.index_path(key) != index
    native._write_index(native.index_path(key), "mpclab_test_square", tmp_path / "gone.so")
    assert native._from_index(native.index_path(key)) is None  # no library: not used
    monkeypatch.setattr(native, "_CACHED", {})
    got = native.compiled_cached(key, lambda: f)
    np.testing.assert_allclose(np.ravel(got(np.array([1.0, 2.0, 3.0]))), [1.0, 4.0, 9.0])


@pytest.mark.skipif(native._compiler() is None, reason="needs a C compiler")
def test_a_compiled_function_is_called_at_its_c_entry_point_with_the_same_numbers(
    tmp_path, monkeypatch
):
    """Buffered calls a compiled library's C function directly (ctypes.PyDLL: the GIL held)
    and gets what CasADi's own call gives, sparse outputs and shared buffers included; a
    function of the virtual machine keeps CasADi's call."""
    monkeypatch.setenv("MPCLAB_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("MPCLAB_NO_COMPILE", raising=False)
    x, p = ca.SX.sym("x", 4), ca.SX.sym("p", 2, 2)
    H = ca.SX(4, 4)
    H[0, 0], H[1, 2], H[3, 3] = x[0] * p[0, 1], ca.sin(x[1]), x[2] ** 2 + p[1, 0]  # sparse
    f = ca.Function("mpclab_test_entry", [x, p], [ca.cos(x) * ca.sum1(ca.vec(p)), H])
    fc = native.compiled(f)
    assert fc.class_name() == "External"
    rng = np.random.default_rng(3)
    direct = native.Buffered(fc)
    assert isinstance(direct.trigger, native.NativeCall)
    vm = native.Buffered(f)
    assert not isinstance(vm.trigger, native.NativeCall)
    for _ in range(5):
        args = [rng.normal(size=4), rng.normal(size=4)]
        got = [o.copy() for o in direct(*args)]
        want = vm(*args)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    shared = native.Buffered(fc, inputs=[direct.outputs[0], None])  # one's output the input
    direct(np.ones(4), np.ones(4))
    shared.inputs[1][:] = 0.5
    shared.trigger()
    np.testing.assert_allclose(shared.outputs[0], vm(direct.outputs[0], np.full(4, 0.5))[0])
