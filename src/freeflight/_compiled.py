"""Compiled programs kept across processes: traced and compiled once, their
executables written to disk, loaded by the next process without tracing again.

JAX's persistent compilation cache (`freeflight._cache`) saves only XLA's
compilation: every process still traces and lowers the program in Python, which for
a fit's differential corrections (forward-mode derivatives through diffrax inside
optimistix's steps, vmapped) is most of a one-off call's time. Here a program is
compiled once per *identity* (what its Python objects are, `identity`) and per
shapes of its arrays; the executable (``jax.experimental.serialize_executable``) is
written to ``$FREEFLIGHT_CACHE/programs/`` and loaded from there by the next process.

The identity is text: freeflight's source, the versions of JAX and the libraries
that trace into the program, Python's, the device and the processor, and the
program's static objects (models, integrators, solvers, settings) written out field
by field. A function counts by its module, name, closure, defaults and the source
file that defines it (those of freeflight and the libraries by the source and
versions above); an object that cannot be written out (a lambda typed at a prompt,
an object of a class without fields) makes the program one of this process only,
traced as before. Stale files are never read: any change of the source, of a
version or of the machine changes the file's name. ``FREEFLIGHT_CACHE=off`` keeps
everything in the process. The files are pickles of executables, as JAX's own cache
holds: load only a folder you trust (your own).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import functools
import gc
import hashlib
import importlib.metadata
import inspect
import itertools
import os
import pathlib
import pickle
import re
import sys
import threading
import time
import types
from collections.abc import Callable, Mapping

import jax
import numpy as np
from jax.experimental import serialize_executable

from . import _cpu as cpu
from ._cache import checks_as_nan, folder as cache_folder

#: Distributions whose code traces into freeflight's programs.
LIBRARIES = ("jax", "jaxlib", "diffrax", "optimistix", "equinox", "lineax", "numpy")

_PACKAGE = pathlib.Path(__file__).resolve().parent


class Unstable(Exception):
    """An object of a program's identity that has no text that another process
    would write alike."""


# -- identity ----------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _file_digest(path: str) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def environment() -> str:
    """What every stored program depends on beyond its own objects: freeflight's
    source files, the libraries' versions, Python's, the devices, the processor,
    XLA's flags (``XLA_FLAGS``) and freeflight's compile options
    (`freeflight._cpu.compile_options`: both change how a program is compiled) and
    JAX's precision."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(_PACKAGE)).encode() + b"\0" + path.read_bytes())
    versions = []
    for name in LIBRARIES:
        try:
            versions.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{name}=?")
    device = jax.devices()[0]
    return "|".join([digest.hexdigest()[:20], *versions, f"python={sys.version_info[:3]}",
                     f"{device.platform}:{getattr(device, 'device_kind', '')}:{len(jax.devices())}", _processor(),
                     f"xla={' '.join(sorted(os.environ.get('XLA_FLAGS', '').split()))}",
                     f"options={sorted(cpu.compile_options(device.platform).items())}",
                     f"x64={jax.config.jax_enable_x64}"])


def _processor() -> str:
    """The processor's model and instruction-set flags (an executable compiled for
    one may not run on another sharing the folder); empty where not readable."""
    try:
        lines = pathlib.Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        import platform

        return platform.processor()
    wanted = [line.split(":", 1)[1].strip() for line in lines if line.startswith(("model name", "flags"))][:2]
    return hashlib.sha256("|".join(wanted).encode()).hexdigest()[:12]


def _defined_in(obj) -> str:
    """Where `obj` (a function or class) is defined: freeflight's and the libraries'
    modules by name alone (their source and versions are in `environment`), others
    by their source file's digest."""
    module = getattr(obj, "__module__", None) or ""
    top = module.split(".")[0]
    if top == "freeflight" or top in LIBRARIES or top in sys.stdlib_module_names or top == "builtins":
        return module
    try:
        path = inspect.getsourcefile(obj) or inspect.getfile(obj)
    except (TypeError, OSError) as error:
        raise Unstable(f"{obj!r} has no source file") from error
    if not path or not os.path.isfile(path):
        raise Unstable(f"{obj!r} is not defined in a file")
    return f"{module}@{_file_digest(path)}"


def identity(obj, _seen=None) -> str:
    """`obj` written out as text that another process writes alike for an equal
    object (`Unstable` where it cannot be): the key of a program's static part."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen:
        return "<cycle>"
    if obj is None or isinstance(obj, (bool, int, str, bytes)):
        return repr(obj)
    if isinstance(obj, float):
        return repr(float(obj))
    if isinstance(obj, enum.Enum):
        return f"{type(obj).__qualname__}.{obj.name}"
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(obj)
        return f"array({a.dtype.str},{a.shape},{hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]})"
    if isinstance(obj, np.dtype):
        return f"dtype({obj.str})"
    seen = seen | {id(obj)}
    if isinstance(obj, (tuple, list, frozenset, set)):
        items = [identity(v, seen) for v in obj]
        if isinstance(obj, (frozenset, set)):
            items.sort()
        return f"{type(obj).__name__}({','.join(items)})"
    if isinstance(obj, Mapping):
        return "{" + ",".join(sorted(f"{identity(k, seen)}:{identity(v, seen)}" for k, v in obj.items())) + "}"
    if isinstance(obj, functools.partial):
        return f"partial({identity(obj.func, seen)},{identity(obj.args, seen)},{identity(obj.keywords, seen)})"
    if isinstance(obj, types.MethodType):
        return f"method({identity(obj.__func__, seen)},{identity(obj.__self__, seen)})"
    if isinstance(obj, types.FunctionType):  # one typed at a prompt has no file: `_defined_in` refuses it
        cells = tuple(c.cell_contents for c in obj.__closure__ or () if _filled(c))
        return (f"function({_defined_in(obj)}:{obj.__qualname__}:{obj.__code__.co_firstlineno},"
                f"{identity(cells, seen)},{identity(obj.__defaults__, seen)},{identity(obj.__kwdefaults__, seen)})")
    if isinstance(obj, (types.BuiltinFunctionType, type)):
        return f"{type(obj).__name__}({_defined_in(obj)}:{obj.__qualname__})"
    if dataclasses.is_dataclass(obj):  # freeflight's records, equinox Modules
        fields = [f"{f.name}={identity(getattr(obj, f.name, None), seen)}" for f in dataclasses.fields(obj)]
        return f"{type(obj).__qualname__}@{_defined_in(type(obj))}({','.join(fields)})"
    if isinstance(obj, np.ufunc):
        return f"ufunc({obj.__name__})"
    raise Unstable(f"no stable text for a {type(obj).__qualname__}")


def _filled(cell) -> bool:
    try:
        cell.cell_contents
    except ValueError:
        return False
    return True


def key_of(name: str, static, leaves) -> str | None:
    """The identity of program `name` of `static` for array `leaves` (a digest,
    the name of its ``.key`` file), or None where `static` has no stable text (the
    program stays in this process)."""
    try:
        text = identity(static)
    except Unstable:
        return None
    shapes = ";".join(f"{tuple(a.shape)}{np.dtype(a.dtype).str}" for a in leaves)
    return hashlib.sha256("\n".join([environment(), name, text, shapes]).encode()).hexdigest()


# -- time spent ---------------------------------------------------------------------------

#: Open `timing()` records: seconds by phase.
_TIMES: list[dict] = []
_LOCK = threading.Lock()
_ACTIVE = threading.local()  # this thread's open phases: [[phase, since], ...]

#: The phases, in the order a call passes them.
PHASES = ("read", "start", "load", "trace", "compile", "store", "solve", "other")


@contextlib.contextmanager
def timing():
    """Collect where the time inside the block goes, seconds by phase (`PHASES`:
    ``read`` the data, ``start`` the starting values, ``load`` stored programs,
    ``trace`` and ``compile`` new ones, ``store`` them, ``solve``; `spent`);
    yields the dict, filled as the block runs."""
    times: dict[str, float] = {}
    with _LOCK:
        _TIMES.append(times)
    try:
        yield times
    finally:
        with _LOCK:
            del _TIMES[next(i for i, t in enumerate(_TIMES) if t is times)]


def _charge(phase: str, seconds: float) -> None:
    with _LOCK:
        for times in _TIMES:
            times[phase] = times.get(phase, 0.0) + seconds


@contextlib.contextmanager
def spent(phase: str):
    """Charge the block's wall time to `phase` of every open `timing()`; a phase
    opened inside another pauses it (each second is charged once)."""
    stack = getattr(_ACTIVE, "stack", None)
    if stack is None:
        stack = _ACTIVE.stack = []
    now = time.perf_counter()
    if stack:
        _charge(stack[-1][0], now - stack[-1][1])
    stack.append([phase, now])
    try:
        yield
    finally:
        now = time.perf_counter()
        done = stack.pop()
        _charge(done[0], now - done[1])
        if stack:
            stack[-1][1] = now


# -- programs ----------------------------------------------------------------------------

#: Compiled executables a process holds at most, all programs together: beyond, the
#: least recently called is dropped, and loaded from disk again (~1 s) if called
#: again. Each keeps its machine code in memory maps of its own (~630 for the solve of
#: a fit on the CPU), and Linux refuses a process more than ``vm.max_map_count``
#: (65,530): a long session that met a hundred programs crashed in its next
#: compilation. 32 fit solves hold ~20,000 maps.
HELD = 32

_HELD: collections.OrderedDict = collections.OrderedDict()  # (program, signature, device) -> compiled
_HELD_LOCK = threading.Lock()
_PROGRAMS = itertools.count()  # each Program's own number in `_HELD`'s keys (an id may be reused)


def _held(key):
    with _HELD_LOCK:
        compiled = _HELD.get(key)
        if compiled is not None:
            _HELD.move_to_end(key)
        return compiled


def _hold(key, compiled) -> None:
    with _HELD_LOCK:
        _HELD[key] = compiled
        _HELD.move_to_end(key)
        while len(_HELD) > HELD:
            _HELD.popitem(last=False)


def release_programs() -> None:
    """Drop every compiled program this process holds: freeflight's (`HELD` at most)
    and JAX's in-memory caches. Each program keeps memory (its machine code in memory
    maps of its own, ~630 for a fit's solve); the next call of a dropped one loads it
    from the cache folder again (``$FREEFLIGHT_CACHE``; traced and compiled again
    where that is off). For long sessions that compile many distinct models or
    station layouts outside `fit`'s own programs (`simulate`, `jacobian`)."""
    with _HELD_LOCK:
        _HELD.clear()
    jax.clear_caches()
    gc.collect()


class Program:
    """`function(*args)` (pytrees of arrays in, pytrees of arrays out) compiled once
    per shapes and kept on disk under its identity where `static` (the objects it
    closes over) has one. Called with its arguments; returns the flat leaves of its
    outputs (`output_structure` rebuilds them where needed). The process holds the
    `HELD` executables called last, of all programs.

    - `name`: the program's name among those of the same `static`.
    - `function`: the Python function; `static` fixes everything but its arrays.
    """

    def __init__(self, name: str, function: Callable, static):
        self.name, self.function, self.static = name, function, static
        self._number = next(_PROGRAMS)
        self._structures: dict = {}  # signature -> output structure, once traced here

    @staticmethod
    def _signature(leaves, treedef):
        return treedef, tuple((tuple(np.shape(a)), np.dtype(a.dtype).str) for a in leaves)

    def output_structure(self, *args):
        """The pytree structure of ``function(*args)`` (arrays or tracers): as traced
        in this process, else from ``jax.eval_shape``."""
        leaves, treedef = jax.tree.flatten(args)
        known = self._structures.get(self._signature(leaves, treedef))
        return known if known is not None else jax.tree.structure(jax.eval_shape(self.function, *args))

    def __call__(self, *args, device=None) -> list:
        leaves, treedef = jax.tree.flatten(args)
        leaves = [a if hasattr(a, "dtype") else np.asarray(a) for a in leaves]
        key = (self._number, self._signature(leaves, treedef), device)
        compiled = _held(key)
        if compiled is None:
            compiled = self._prepare(leaves, treedef, device)
            _hold(key, compiled)
        with spent("solve"):
            out = compiled(*leaves)
            jax.block_until_ready(out)
        return list(out)

    def _flat(self, treedef):
        def flat(*leaves):
            out = self.function(*jax.tree.unflatten(treedef, leaves))
            out_leaves, structure = jax.tree.flatten(out)
            self._structures[self._signature(leaves, treedef)] = structure
            return tuple(out_leaves)

        return flat

    def _prepare(self, leaves, treedef, device):
        """The compiled program for these leaves: the one stored under its identity
        (no trace); else traced and lowered, then the one stored under its text (the
        same program of another identity: a model under another name), else compiled
        and stored under both."""
        avals = [jax.ShapeDtypeStruct(np.shape(a), a.dtype) for a in leaves]
        key = key_of(self.name, self.static, avals)
        folder = _folder(device) if key is not None else None
        compiled = _load(folder, _read_pointer(folder, key), device)
        if compiled is not None:
            return compiled
        if device is not None:
            placed = jax.sharding.SingleDeviceSharding(device)
            avals = [jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=placed) for a in avals]
        # The name carries the environment's digest, so that JAX's persistent cache (whose
        # key knows neither freeflight's source nor the libraries beside JAX) never holds
        # a program of this environment that the folder lacks, unless the folder lost
        # its file: then it is compiled once more under a second name, since an
        # executable from JAX's cache cannot be stored.
        tag = hashlib.sha256(environment().encode()).hexdigest()[:10]
        platform = device.platform if device is not None else jax.default_backend()
        for again in ("", "_again")[: 2 if folder is not None else 1]:
            flat = self._flat(treedef)
            flat.__name__ = flat.__qualname__ = f"{self.name.replace('-', '_')}{again}_{tag}"
            with spent("trace"), checks_as_nan():
                lowered = jax.jit(flat).lower(*avals)
            if folder is None:
                break
            with spent("trace"):
                text = lowered.as_text()
                program = hashlib.sha256(f"{environment()}\n{text}".encode()).hexdigest()
            compiled = _load(folder, program, device)
            if compiled is not None:
                _write(folder / f"{key}.key", program.encode())
                return compiled
            with spent("compile"):
                compiled, from_cache = _compile(lowered, platform)
            if not from_cache:
                with spent("store"):
                    if _store(folder / f"{program}.bin", compiled, text):
                        _write(folder / f"{key}.key", program.encode())
                return compiled
        with spent("compile"):
            return cpu.compile_program(lowered, platform)


def _folder(device) -> pathlib.Path | None:
    """Where programs for `device` (default: JAX's) are kept; None: the cache is off,
    or this JAX cannot load a stored program (`freeflight._cpu.can_load_programs`), so
    that nothing is stored that no process could use."""
    root = cache_folder()
    if root is None or not cpu.can_load_programs():
        return None
    return root / "programs" / ("default" if device is None else f"{device.platform}{device.id}")


def _read_pointer(folder, key) -> str | None:
    """The program stored for identity `key` (its text's digest), or None."""
    try:
        return (folder / f"{key}.key").read_text().strip() if folder is not None else None
    except OSError:
        return None


#: Custom calls a loaded executable may make: LAPACK's, whose handlers JAX
#: registers as it does for a loaded `jax.export` program (`freeflight._cpu.lapack_ready`).
#: An executable calling any other is not stored (its handler may be missing in the
#: next process, which would crash it).
LOADABLE_CALLS = re.compile(r"lapack_\w+")


_HITS = threading.local()  # JAX's persistent-cache hits in this thread


def _count_hit(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS.count = getattr(_HITS, "count", 0) + 1


jax.monitoring.register_event_listener(_count_hit)


def _compile(lowered, platform: str):
    """``(lowered.compile(), whether it came from JAX's persistent cache)``
    (`freeflight._cpu.compile_program`): an executable loaded from that cache serialises
    without its code (it loads, then fails with "Function ... not found"), so only
    fresh ones are stored."""
    before = getattr(_HITS, "count", 0)
    compiled = cpu.compile_program(lowered, platform)
    return compiled, getattr(_HITS, "count", 0) > before


def _load(folder, program: str | None, device):
    """The executable stored as `program` in `folder`, loaded onto `device`
    (default: JAX's), or None (none stored, or one that does not load: compiled
    again and replaced)."""
    if folder is None or program is None:
        return None
    path = folder / f"{program}.bin"
    if not path.is_file():
        return None
    with spent("load"):
        try:
            payload, in_tree, out_tree = pickle.loads(path.read_bytes())
            if not cpu.lapack_ready():
                return None
            return serialize_executable.deserialize_and_load(
                payload, in_tree, out_tree, execution_devices=None if device is None else [device])
        except Exception:  # noqa: BLE001  (a damaged or foreign file)
            return None


def _store(path: pathlib.Path, compiled, text: str) -> bool:
    """Write `compiled` (lowered as `text`) to `path`; whether it was. An executable
    that makes custom calls other than `LOADABLE_CALLS`, one that cannot be
    serialised, or a folder that cannot be written keeps it in this process only."""
    calls = set(re.findall(r'custom_call @?"?([\w.]+)', text))
    if not all(LOADABLE_CALLS.fullmatch(call) for call in calls):
        return False
    try:
        data = pickle.dumps(serialize_executable.serialize(compiled))
    except (ValueError, NotImplementedError, pickle.PicklingError):
        return False
    return _write(path, data)


def _write(path: pathlib.Path, data: bytes) -> bool:
    """Write `data` to `path` atomically (a concurrent reader sees all or nothing)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.part")
        partial.write_bytes(data)
        os.replace(partial, path)
    except OSError:
        return False
    return True
