"""The model's kernels, compiled where numba is installed and plain Python where it is not.

Two decorators, both free of numba at import (the autopilot deploys without it):

  @kernel    a model component (vehicle, servo, sensors, disturbances, schedule, control law):
             a plain function over floats, tuples and arrays. Called from Python it runs
             interpreted; called from a compiled driver it is compiled into it
             (numba's `register_jitable`).
  @compiled  a driver Python calls (the plant's period, the batch engine's lane loop): numba's
             `njit(cache=True)` on first call, or the plain function without numba. A driver
             allocates no arrays: its caller hands it every one (scratch space included),
             which lets it run without numba's reference counting (below).

The cache never runs stale code. numba keys a cached driver on its own file only, so an edit
to a kernel in another file would go unnoticed (tests/test_kernels.py shows it would). The
cache directory is therefore keyed on a hash of every file that holds kernels or drivers
(KERNEL_FILES) and of numba's version: any edit selects a new directory. An unwritable cache
(a read-only checkout or home) is not an error: the drivers compile in memory and say so once.

Environment:
  LAUNCH_HIL_JIT=0           run everything interpreted even where numba is installed
  LAUNCH_HIL_NUMBA_CACHE=DIR  the cache's base directory (default ~/.cache/launch-hil/numba)
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# Every file with a @kernel or a @compiled function, relative to the checkout.
KERNEL_FILES = (
    "rig_support/jit.py",
    "rig_support/axes.py",
    "rig_support/swing.py",
    "plant_server/vehicle.py",
    "plant_server/actuator.py",
    "plant_server/schedule.py",
    "plant_server/disturbance.py",
    "plant_server/sensors.py",
    "plant_server/period.py",
    "plant_server/flex.py",
    "autopilot/pd.py",
    "autopilot/fuzzy.py",
    "autopilot/filters.py",
    "hil/offline/lanes.py",
    "logs/step_metrics.py",
)
ENV_JIT = "LAUNCH_HIL_JIT"
ENV_CACHE = "LAUNCH_HIL_NUMBA_CACHE"
# numba's "max" optimisation runs its inlining pass at -O3: measured, the batch engine's lanes
# fly 1.0-2.1x faster with it (hil bench campaign). Read when numba is imported, so set here,
# before any kernel can import it; a caller's own NUMBA_OPT wins.
os.environ.setdefault("NUMBA_OPT", "max")

_kernels: list[Callable[..., Any]] = []
_registered: set[int] = set()
_inline_prefixes: list[str] = []  # the registered kernels' mangled-name prefixes
_lock = threading.Lock()
_state: dict[str, Any] = {}


def kernel(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Mark a model component: interpreted from Python, compiled inside a compiled driver."""
    _kernels.append(fn)
    return fn


def freeze_choice() -> bool:
    """Decide compiled or interpreted for this process now, whatever LAUNCH_HIL_JIT becomes
    later (the test suite sets it for the processes it starts, not for itself)."""
    _state["enabled"] = jit_enabled()
    return _state["enabled"]


def jit_enabled() -> bool:
    """numba is installed and not switched off by LAUNCH_HIL_JIT=0."""
    if "enabled" in _state:
        return _state["enabled"]
    if os.environ.get(ENV_JIT, "1").strip() in ("0", "off", "no", "false"):
        return False
    try:
        return importlib.util.find_spec("numba") is not None  # without importing it (0.3 s)
    except (ImportError, ValueError):  # ValueError: an import of it was blocked (sys.modules entry None)
        return False


def sources_hash() -> str:
    """Hash of the kernel files (those present: a deployed autopilot has no plant or hil)."""
    h = hashlib.sha256()
    for rel in KERNEL_FILES:
        path = ROOT / rel
        if path.exists():
            h.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    import numba

    base = os.environ.get(ENV_CACHE) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "launch-hil", "numba")
    return Path(base) / f"numba-{numba.__version__}-opt{os.environ.get('NUMBA_OPT', 'default')}-{sources_hash()}"


def _setup() -> bool:
    """Once per process: choose the cache directory; False if it cannot be written."""
    if "cache" in _state:
        return _state["cache"]
    import numba

    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        print(f"launch-hil: the numba cache {path} cannot be written ({exc.strerror or exc}): the kernels "
              f"compile in memory for this run (set {ENV_CACHE} to a writable directory to keep them)",
              file=sys.stderr)
        _state["cache"] = False
        return False
    # Read when each driver is decorated, which happens below, after this.
    numba.config.CACHE_DIR = str(path)
    _state["cache"] = True
    return True


def _register_kernels() -> None:
    from numba.extending import register_jitable

    for fn in _kernels:
        if id(fn) not in _registered:
            register_jitable(fn)
            _registered.add(id(fn))
            # numba's mangled names start _ZN<len><module part>...<len><function name>.
            _inline_prefixes.append("_ZN" + "".join(f"{len(part)}{part}"
                                                    for part in [*fn.__module__.split("."), fn.__name__]))
    _inline_kernels()


def _inline_kernels() -> None:
    """Mark every kernel's compiled body `alwaysinline` for LLVM, once per process.

    LLVM's cost model leaves the kernels as calls (numba's own inlining threshold cannot be
    raised: llvmlite 0.50 keeps only its low 8 bits), and each call copies its tuples through
    the stack: the period passes some 75 floats. Inlined, the lane loop is one function.
    Measured (hil bench campaign's lanes): 1.1-1.5x faster; the first compile 2-4 s longer.
    The hook is numba's CPUCodeLibrary.add_ir_module, an internal the lock pins; where it is
    missing the kernels stay calls, the same numbers only slower. LLVM inlining changes no
    arithmetic (no fast-math), so the numbers are the same either way (tests/test_kernels.py)."""
    if _state.get("inlining"):
        return
    _state["inlining"] = True
    try:
        from numba.core.codegen import CPUCodeLibrary
    except ImportError:
        return
    original = getattr(CPUCodeLibrary, "add_ir_module", None)
    if original is None:
        return

    def add_ir_module(library: Any, ir_module: Any) -> Any:
        # Read at each call: kernels imported after the first driver was built count too.
        prefixes = tuple(_inline_prefixes)
        for function in ir_module.functions:
            if not function.is_declaration and function.name.startswith(prefixes):
                function.attributes.add("alwaysinline")
        return original(library, ir_module)

    CPUCodeLibrary.add_ir_module = add_ir_module


class _Driver:
    """A @compiled function: built on first call (so importing costs nothing)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.py_func = fn
        self._impl: Callable[..., Any] | None = None
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__
        self.__wrapped__ = fn

    def _build(self) -> Callable[..., Any]:
        with _lock:
            if self._impl is None:
                if jit_enabled():
                    import numba

                    cache = _setup()
                    _register_kernels()
                    # Without the runtime's reference counts: each array passed down a call
                    # that LLVM does not inline costs an atomic increment and decrement, and
                    # the period passes five. Measured: a coupled period 347 -> 221 ns. The
                    # price is that a driver cannot allocate (numba refuses to compile one
                    # that does), so callers pass scratch arrays.
                    self._impl = numba.njit(cache=cache, nogil=True, _nrt=False)(self.py_func)
                else:
                    self._impl = self.py_func
            return self._impl

    def __call__(self, *args: Any) -> Any:
        impl = self._impl or self._build()
        return impl(*args)

    def specialised(self, *args: Any) -> Callable[..., Any]:
        """This driver as compiled for arguments of exactly these types, called without numba's
        dispatch: typing the period's arguments (some 75 numbers, most in tuples) at every call
        cost 5.1 of its 6.2 us (paper-coupled, measured). Where it has not been compiled for them
        (call it first), the driver itself; running interpreted, the plain function.

        The caller must pass every later call arguments of these very types, since the compiled
        entry checks little: it converts a number to the type compiled for (an int where a float
        was) and refuses a tuple of another length, but reads an array of another dtype of the
        same item size, another number of dimensions or another layout as this one (numba's
        boxing: "mismatching dtype will still work and causes potential memory corruption")."""
        impl = self._impl or self._build()
        overloads = getattr(impl, "overloads", None)
        if overloads is None:
            return impl
        compiled_for = overloads.get(tuple(impl.typeof_pyval(a) for a in args))
        return self if compiled_for is None else compiled_for.entry_point

    @property
    def is_compiled(self) -> bool:
        return (self._impl or self._build()) is not self.py_func


def compiled(fn: Callable[..., Any]) -> _Driver:
    """Mark a driver Python calls: njit(cache=True) where numba is, else the plain function."""
    return _Driver(fn)

