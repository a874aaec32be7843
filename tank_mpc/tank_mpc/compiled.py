r"""CasADi functions compiled to machine code with the machine's C compiler, cached per user.

:func:`load_compiled` turns a :class:`casadi.Function` with dense inputs and outputs
into a shared library: CasADi writes its C code (``Function.generate``), the C
compiler builds it (``cc -O1 -shared -fPIC``, the compiler from ``$CC``, else the
first of ``cc``/``gcc``/``clang`` on ``PATH``) and the library is stored in the cache
directory under the SHA-256 of the C source and the compiler command, so the same
function is compiled once per machine and user, and a changed formulation, CasADi
version or option never meets a stale library. The library is written under a
temporary name and renamed into place, so processes that build the same function
at the same time never load a half-written file.

Cache directory: ``$TANK_MPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/tank_mpc``, else
``~/.cache/tank_mpc``. ``TANK_MPC_COMPILER=none`` (or no compiler on ``PATH``)
disables compilation: :func:`load_compiled` returns None and the caller keeps the
in-process function.

:class:`CompiledFunction` calls the compiled code through ``ctypes`` with its input
and output buffers allocated once (NumPy arrays it owns), about 2 us a call instead
of the 15-20 us of a call of the in-process function from Python (which converts
every argument to a CasADi matrix). ``ctypes`` releases the GIL during the call.
:class:`InProcessFunction` offers the same buffer interface around the in-process
function, and :func:`load_or_in_process` returns the compiled function or, without
a compiler, that wrapper; :func:`load_shared` does so once per process for functions
built alike, which then share their code but not their buffers.
"""
from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

#: Compiler flags. -O1 compiles the generated code about twice as fast as -O2 and runs
#: it within a few per cent of it (measured on the NMPC's solver function).
CFLAGS = ("-O1", "-shared", "-fPIC")
#: Environment variable that names the C compiler ("none" disables compilation).
COMPILER_ENV = "TANK_MPC_COMPILER"
#: Environment variable that names the cache directory.
CACHE_ENV = "TANK_MPC_CACHE_DIR"
#: Longest a compilation may take [s]; a slower one counts as failed.
COMPILE_TIMEOUT = 600.0
#: Age [s] after which a work directory left in the cache (by a killed process) is removed.
STALE_AGE = 3600.0

_running: dict[subprocess.Popen, Path] = {}
_running_lock = threading.Lock()


@atexit.register
def _stop_compilers() -> None:
    """A process that ends while a compiler runs for it stops the compiler and removes its
    work directory (the library is built again by the next process that needs it)."""
    with _running_lock:
        for process, directory in _running.items():
            process.kill()
            process.wait()
            shutil.rmtree(directory, ignore_errors=True)
        _running.clear()


def compiler() -> str | None:
    """The C compiler to use, or None if there is none (or it is disabled)."""
    choice = os.environ.get(COMPILER_ENV) or os.environ.get("CC")
    if choice:
        return None if choice.strip().lower() == "none" else shutil.which(choice)
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    """The per-user directory of compiled functions (see the module docstring)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tank_mpc"


class CompiledFunction:
    """A compiled CasADi function with dense inputs and outputs, called via ``ctypes``.

    ``inputs[i]`` and ``outputs[j]`` are the buffers (float64 arrays): write the
    inputs, call, read the outputs (overwritten by the next call).
    """

    def __init__(self, library: Path, name: str, input_sizes: Sequence[int], output_sizes: Sequence[int]) -> None:
        self.path = library
        self._lib = ctypes.CDLL(str(library))
        casadi_int = ctypes.c_longlong
        if self._lib[f"{name}_casadi_int_size"]() != ctypes.sizeof(casadi_int):
            raise RuntimeError(f"{library}: unexpected casadi_int size")
        sizes = [casadi_int() for _ in range(4)]
        self._lib[f"{name}_work"](*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self._lib[f"{name}_incref"]()
        self._mem = self._lib[f"{name}_checkout"]()
        self.inputs = [np.zeros(n) for n in input_sizes]
        self.outputs = [np.zeros(n) for n in output_sizes]
        pointer = ctypes.POINTER(ctypes.c_double)
        arg = (pointer * n_arg)(*[a.ctypes.data_as(pointer) for a in self.inputs])
        res = (pointer * n_res)(*[a.ctypes.data_as(pointer) for a in self.outputs])
        self._work = (arg, res, (casadi_int * max(n_iw, 1))(), (ctypes.c_double * max(n_w, 1))())
        self._function = self._lib[name]
        self._function.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._function.restype = ctypes.c_int
        self._args = [ctypes.cast(buffer, ctypes.c_void_p) for buffer in self._work] + [self._mem]

    def __call__(self) -> int:
        """Evaluate with the current input buffers; the return flag of the C function (0: ok)."""
        return self._function(*self._args)


def _dense_sizes(function: ca.Function) -> tuple[list[int], list[int]]:
    def sizes(count: int, sparsity) -> list[int]:
        out = []
        for i in range(count):
            sp = sparsity(i)
            if not sp.is_dense():
                raise ValueError(f"{function.name()}: only dense inputs and outputs can be compiled")
            out.append(sp.numel())
        return out

    return sizes(function.n_in(), function.sparsity_in), sizes(function.n_out(), function.sparsity_out)


@dataclass(frozen=True)
class Source:
    """The generated C code of a function, where its library belongs in the cache, and
    its buffer sizes (:func:`generate`)."""

    name: str
    directory: Path
    source: Path
    command: tuple[str, ...]
    library: Path
    inputs: list[int]
    outputs: list[int]


def generate(function: ca.Function) -> Source | None:
    """Write the C code of ``function`` into a new directory inside the cache; None
    without a compiler. Call from the thread that owns ``function``; :func:`build`
    may then run in any thread."""
    cc = compiler()
    if cc is None:
        return None
    name = function.name()
    inputs, outputs = _dense_sizes(function)
    cache = cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
        _remove_stale(cache)
        directory = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=cache))
        source = directory / f"{name}.c"
        generator = ca.CodeGenerator(source.name, {"with_header": False})
        generator.add(function)
        generator.generate(f"{directory}{os.sep}")
    except (OSError, RuntimeError):
        if "directory" in locals():
            shutil.rmtree(directory, ignore_errors=True)
        return None
    command = (cc, *CFLAGS)
    digest = hashlib.sha256(source.read_bytes() + "\0".join(command).encode()).hexdigest()[:24]
    return Source(name, directory, source, command, cache / f"{name}-{digest}.so", inputs, outputs)


def _remove_stale(cache: Path) -> None:
    for entry in cache.glob(".*-*"):
        try:
            if entry.is_dir() and time.time() - entry.stat().st_mtime > STALE_AGE:
                shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            pass


def _compile(source: Source, built: Path) -> None:
    process = subprocess.Popen([*source.command, str(source.source), "-o", str(built), "-lm"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with _running_lock:
        _running[process] = source.directory
    try:
        if process.wait(COMPILE_TIMEOUT) != 0:
            raise subprocess.CalledProcessError(process.returncode, process.args)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        with _running_lock:
            _running.pop(process, None)


def build(source: Source) -> CompiledFunction | None:
    """Compile ``source`` unless its library is cached, load it; None if that failed."""
    try:
        if not source.library.exists():
            built = source.directory / f"{source.name}.so"
            _compile(source, built)
            os.replace(built, source.library)
        return load(source)
    except (OSError, subprocess.SubprocessError):
        return None
    finally:
        shutil.rmtree(source.directory, ignore_errors=True)


def load(source: Source) -> CompiledFunction | None:
    """The library of ``source``, compiled already, loaded with buffers and memory of its own;
    None if that failed."""
    try:
        return CompiledFunction(source.library, source.name, source.inputs, source.outputs)
    except (OSError, RuntimeError, AttributeError):
        return None


def load_compiled(function: ca.Function) -> CompiledFunction | None:
    """``function`` compiled (or found in the cache) and loaded; None without a compiler
    or if compiling failed (the caller then keeps the in-process function)."""
    source = generate(function)
    return None if source is None else build(source)


class InProcessFunction:
    """The buffer interface of :class:`CompiledFunction` around an in-process CasADi
    function (where there is no C compiler, or until the library is compiled)."""

    def __init__(self, function: ca.Function) -> None:
        self._function = function
        self.inputs = [np.zeros(function.sparsity_in(i).numel()) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.sparsity_out(i).numel()) for i in range(function.n_out())]

    def __call__(self) -> int:
        """Evaluate with the current input buffers into the output buffers; 0 (ok)."""
        for out, value in zip(self.outputs, self._function(*self.inputs)):
            out[:] = np.asarray(value, dtype=float).ravel()
        return 0


def load_or_in_process(function: ca.Function) -> CompiledFunction | InProcessFunction:
    """``function`` compiled (or found in the cache), else in-process (:func:`load_compiled`)."""
    compiled = load_compiled(function)
    return InProcessFunction(function) if compiled is None else compiled


#: The functions :func:`load_shared` made in this process, by key and C compiler, with their code.
_SHARED: dict[tuple[Hashable, str | None], tuple[ca.Function, Source | None]] = {}


def load_shared(key: Hashable, make: Callable[[], ca.Function]) -> CompiledFunction | InProcessFunction:
    """:func:`load_or_in_process` of ``make()``, made and compiled once per ``key`` (what the
    function is built from) in this process; after, the same function or library with buffers
    and memory of its own (the 350 controllers of a fleet child build 350 alike)."""
    cc = compiler()
    known = _SHARED.get((key, cc))
    if known is None:
        function = make()
        source = generate(function)
        compiled = None if source is None else build(source)
        _SHARED[(key, cc)] = (function, source if compiled is not None else None)
        return InProcessFunction(function) if compiled is None else compiled
    function, source = known
    compiled = None if source is None else load(source)
    return InProcessFunction(function) if compiled is None else compiled
