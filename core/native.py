"""CasADi functions compiled to native code once and cached on disk, and called through
preallocated numpy buffers; shared by the controllers' QP builders and the plant.

``compiled(f)`` generates C for ``f``, compiles it with the C compiler found (``$CC``, else
``gcc`` or ``cc``) at :data:`CFLAGS` and loads it; the library is cached under
``$MPCLAB_CACHE_DIR`` (else ``~/.cache/mpclab``) by a hash of its source, the CasADi version
and the flags. With no compiler (or ``MPCLAB_NO_COMPILE`` set) the function runs in CasADi's
virtual machine: slower, the same numbers. :class:`Buffered` calls a function on numpy
buffers with no per-call conversion; :func:`cholesky_solve` is a symbolic SPD solve.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import casadi as ca
import numpy as np

_lock = threading.Lock()
_loaded: dict[str, ca.Function] = {}


def cache_dir() -> Path:
    d = os.environ.get("MPCLAB_CACHE_DIR")
    return Path(d) if d else Path.home() / ".cache" / "mpclab"


def cholesky_solve(H: ca.SX, b: ca.SX) -> ca.SX:
    """x = H^-1 b for a symmetric positive definite H, as a symbolic Cholesky
    factorisation H = L L^T and two triangular solves: about n^3 / 6 multiplications,
    a quarter of the instructions of ``ca.solve`` (symbolic QR) at n = 18. A singular H
    gives inf or NaN, which the caller's finiteness check catches."""
    n = H.shape[0]
    # placeholders, each written before it is read (only the lower triangle is)
    L = [[ca.SX(0.0)] * n for _ in range(n)]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = ca.sqrt(s)
        inv = 1 / L[j][j]
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv
    y = [ca.SX(0.0)] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [ca.SX(0.0)] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return ca.vertcat(*x)


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


# -O2: the builder calls 25 % faster than at -O1 for a compile 15 % longer; no -march=native
# (a cache built in an image must run on any x86-64 it is started on)
CFLAGS = ("-O2", "-fPIC", "-shared")

_background = False
_compiling: set[str] = set()


def set_background_compile(enabled: bool) -> None:
    """Compile in a background thread and use CasADi's virtual machine meanwhile (the live
    server turns this on, so a new horizon never stalls a request for the C compiler)."""
    global _background
    _background = bool(enabled)


def _compile_to(so: Path, source: bytes, cc: str) -> bool:
    try:
        so.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
            c_file = Path(tmp, so.stem + ".c")
            c_file.write_bytes(source)
            out = Path(tmp, so.name)
            subprocess.run(
                [cc, *CFLAGS, str(c_file), "-o", str(out), "-lm"],
                check=True,
                capture_output=True,
                timeout=300,
            )
            os.replace(out, so)  # atomic: concurrent builders never see half a file
        return True
    except (OSError, subprocess.SubprocessError):
        return False


def compiled(function: ca.Function, on_ready=None, index: Path | None = None) -> ca.Function:
    """The function compiled to a shared library (cached on disk by a hash of its C code),
    or the function itself where that is not possible. With background compiling on and no
    library on disk yet, returns the function itself at once and calls ``on_ready(compiled)``
    from a worker thread when the library is built. ``index``: a file to note the library
    in once it exists (see :func:`compiled_cached`)."""
    if os.environ.get("MPCLAB_NO_COMPILE"):
        return function
    cc = _compiler()
    if cc is None:
        return function
    name = function.name()
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(function)
        cg.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes()
    key = hashlib.sha256(
        source + ca.CasadiMeta.version().encode() + " ".join(CFLAGS).encode()
    ).hexdigest()[:16]
    so = cache_dir() / f"{name}_{key}.so"

    def load() -> ca.Function:
        with _lock:
            if key not in _loaded:
                _loaded[key] = _external(name, so)
            fn = _loaded[key]
        if index is not None:
            _write_index(index, name, so)
        return fn

    with _lock:
        if key in _loaded:
            return _loaded[key]
    if so.exists():
        return load()
    if _background:
        with _lock:
            if key in _compiling:
                return function
            _compiling.add(key)

        def work():
            try:
                if _compile_to(so, source, cc) and on_ready is not None:
                    on_ready(load())
            finally:
                with _lock:
                    _compiling.discard(key)

        threading.Thread(target=work, name=f"compile-{name}", daemon=True).start()
        return function
    return load() if _compile_to(so, source, cc) else function


_blas_setters: list | None = None
_blas_thread = threading.local()  # .single: this thread's BLAS already set to one thread


def _openblas_setters() -> list:
    """``openblas_set_num_threads_local`` of every OpenBLAS loaded in this process (numpy
    and scipy each bundle one); empty where none is found (not Linux, another BLAS, an
    OpenBLAS older than 0.3.27)."""
    global _blas_setters
    if _blas_setters is None:
        found = []
        try:
            with open("/proc/self/maps") as maps:
                paths = {line.split()[-1] for line in maps if "openblas" in line.lower()}
        except OSError:
            paths = set()
        for path in sorted(paths):
            try:
                fn = ctypes.CDLL(path).openblas_set_num_threads_local
            except (OSError, AttributeError):
                continue
            fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int]
            found.append(fn)
        _blas_setters = found
    return _blas_setters


def single_threaded_blas() -> None:
    """Run the calling thread's BLAS and LAPACK calls on that thread alone (once per
    thread; other threads keep their setting). Measured here on 2 cores under load: a
    Cholesky of a (180, 180) matrix took 63 ms with OpenBLAS's 2 threads, 1 ms with one;
    at the sizes of an MPC step the threads only wait for each other."""
    if getattr(_blas_thread, "single", False):
        return
    for setter in _openblas_setters():
        setter(1)
    _blas_thread.single = True


_LIBRARY_ATTR = "_mpclab_library"  # the path of the library a loaded function comes from


def _external(name: str, so: Path) -> ca.Function:
    """A compiled library's function, noted with its library so that :class:`Buffered` can
    call its C entry point directly (:class:`NativeCall`)."""
    fn = ca.external(name, str(so))
    setattr(fn, _LIBRARY_ATTR, str(so))
    return fn


class NativeCall:
    """The C entry point of a function compiled by :func:`compiled`, called through
    ``ctypes.PyDLL``: the GIL stays held for the few microseconds of the call. CasADi's own
    call releases and retakes it, and in a server whose event loop thread is busy each
    release cost the loop up to a GIL switch interval (5 ms) to get it back: measured, a
    compiled QP builder's calls ran 400-600x slower beside one busy Python thread, against
    2x (a fair share) for Python code."""

    def __init__(self, function: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]):
        name = function.name()
        lib = ctypes.PyDLL(getattr(function, _LIBRARY_ATTR))
        int_size = getattr(lib, f"{name}_casadi_int_size")
        real_size = getattr(lib, f"{name}_casadi_real_size")
        if int_size() != 8 or real_size() != 8:
            raise OSError(f"{name}: casadi_int or casadi_real is not 8 bytes")
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        if work(*[ctypes.byref(v) for v in sizes]):
            raise OSError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        if n_arg < len(inputs) or n_res < len(outputs):
            raise OSError(f"{name}: the library does not match the function")
        ptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (ptr * max(n_arg, 1))()
        self._res = (ptr * max(n_res, 1))()
        for i, a in enumerate(inputs):
            self._arg[i] = a.ctypes.data_as(ptr)
        for i, a in enumerate(outputs):
            self._res[i] = a.ctypes.data_as(ptr)
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._arrays = (inputs, outputs)  # kept alive with the pointers to them
        checkout = getattr(lib, f"{name}_checkout")
        checkout.restype = ctypes.c_int
        getattr(lib, f"{name}_incref")()
        mem = checkout()
        self.name = name
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        self._args = (
            self._arg,
            self._res,
            ctypes.c_void_p(self._iw.ctypes.data),
            ctypes.c_void_p(self._w.ctypes.data),
            ctypes.c_int(mem),
        )

    def __call__(self) -> None:
        if self._fn(*self._args):
            raise RuntimeError(f"{self.name}: evaluation failed")


class Buffered:
    """Calls a CasADi function through preallocated numpy buffers. CasADi is column-major:
    an output declared as M^T (b, a) reads here as the C-ordered numpy array M (a, b).

    ``inputs`` / ``outputs`` may pass arrays to share (e.g. one function's outputs as the
    next one's inputs); the arrays must stay alive as long as this object."""

    def __init__(self, function: ca.Function, out_shapes=None, inputs=None, outputs=None):
        self.function = function
        n_in, n_out = function.n_in(), function.n_out()
        given_in = list(inputs) if inputs is not None else [None] * n_in
        given_out = list(outputs) if outputs is not None else [None] * n_out
        self.inputs: list[np.ndarray] = [
            np.zeros(function.nnz_in(i)) if a is None else a for i, a in enumerate(given_in)
        ]
        self.outputs: list[np.ndarray] = [
            (np.zeros(out_shapes[i] if out_shapes else (function.nnz_out(i),)) if a is None else a)
            for i, a in enumerate(given_out)
        ]
        for i, a in enumerate(self.inputs):
            if a.size != function.nnz_in(i) or not a.flags.c_contiguous:
                raise ValueError(f"{function.name()} input {i}: bad buffer")
        for i, a in enumerate(self.outputs):
            if a.size != function.nnz_out(i) or not a.flags.c_contiguous:
                raise ValueError(f"{function.name()} output {i}: bad buffer")
        self._buffer, self._trigger = function.buffer()
        for i, a in enumerate(self.inputs):
            # casadi's stub asks for a size too (the SWIG wrapper takes it from the buffer);
            # numpy's stubs give ndarray __buffer__ only from Python 3.12
            self._buffer.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))  # type: ignore[call-arg, arg-type]  # as above
        self.trigger = self._trigger  # the virtual machine's function, or ...
        if getattr(function, _LIBRARY_ATTR, None):
            try:  # ... a compiled one's C entry point, with the GIL held
                self.trigger = NativeCall(function, self.inputs, self.outputs)
            except (OSError, AttributeError):
                pass  # CasADi's call: the same numbers

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, src in zip(self.inputs, args, strict=True):
            dst[...] = np.ravel(src)
        self.trigger()
        return self.outputs


_CACHED: dict[tuple, list] = {}
_code_digest: str | None = None

#: The modules whose code shapes the generated functions: an index entry is only trusted
#: for the same code (a changed builder must never load an old library).
_BUILDER_MODULES = (
    "native.py",
    "kinematics_casadi.py",
    "dynamics_casadi.py",
    "controllers/codegen.py",
    "controllers/numeric.py",
)


def _builders_digest() -> str:
    global _code_digest
    if _code_digest is None:
        from importlib import resources

        root = resources.files("mpclab.core")
        h = hashlib.sha256(ca.CasadiMeta.version().encode() + " ".join(CFLAGS).encode())
        for rel in _BUILDER_MODULES:
            item = root.joinpath(*rel.split("/"))
            h.update(item.read_bytes() if item.is_file() else rel.encode())
        _code_digest = h.hexdigest()
    return _code_digest


def index_path(key: tuple) -> Path:
    """Where the library of the function of ``key`` is noted on disk (a key of stable
    values: names, sizes, a model digest; never an object id)."""
    digest = hashlib.sha256((repr(key) + _builders_digest()).encode()).hexdigest()[:24]
    return cache_dir() / "index" / digest


def _write_index(index: Path, name: str, so: Path) -> None:
    try:
        index.parent.mkdir(parents=True, exist_ok=True)
        tmp = index.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(f"{name}\n{so.name}\n")
        os.replace(tmp, index)
    except OSError:
        pass  # the index only saves time


def _from_index(index: Path) -> ca.Function | None:
    """The compiled library noted for a key, loaded without building the function."""
    if os.environ.get("MPCLAB_NO_COMPILE"):
        return None
    try:
        name, so_name = index.read_text().split()
    except (OSError, ValueError):
        return None
    so = cache_dir() / so_name
    if not so.exists():
        return None
    with _lock:
        if so_name not in _loaded:
            try:
                _loaded[so_name] = _external(name, so)
            except RuntimeError:
                return None
        return _loaded[so_name]


def is_built(key: tuple) -> bool:
    """Whether the function of ``key`` is at hand without building it: in this process,
    or compiled on disk (another process built it: a worker, an earlier server)."""
    with _lock:
        if key in _CACHED:
            return True
    return _from_index(index_path(key)) is not None


def compiled_cached(key: tuple, build) -> ca.Function:
    """The function ``build()`` makes, compiled (:func:`compiled`) once per process for
    ``key``: later calls return the cached one. A library compiled before for the same key
    (by this code, in any process) is loaded from its on-disk index without building the
    function. While a background compile runs the virtual-machine function is returned;
    calls after it finishes get the compiled one."""
    with _lock:
        entry = _CACHED.get(key)
    if entry is None:
        index = index_path(key)
        fn = _from_index(index)
        if fn is None:
            entry = [None]

            def on_ready(fn):
                with _lock:
                    _CACHED[key][0] = fn

            entry[0] = compiled(build(), on_ready, index)
        else:
            entry = [fn]
        with _lock:
            entry = _CACHED.setdefault(key, entry)
    return entry[0]
