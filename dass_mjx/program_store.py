"""Traced programs kept on disk, so that a warm start skips tracing and lowering them.

The persistent compilation cache (dass_mjx.compile_cache) keeps compiled executables, but finding
one needs the program's text: every process first traces and lowers each program in Python, with
the device idle. On an H100's host that is about 20 s of a guided design iteration (the guide's
collection 6.8 s, the initial state 5.1 s, the train iteration 6.7 s;
benchmarks/results/design-iteration-*.json, its programs). A stored program is the lowered text
(jax.export's serialized StableHLO): a later process reads it in milliseconds, lowers a call of it
in a fraction of a second, and its compile is then a hit in the persistent cache.

A program is found by a key of everything its text depends on: the files of dass_mjx and
cassie_model, the versions of jax, jaxlib, mujoco, mujoco-mjx, flax, optax and numpy, the
backend and its device, JAX's tracing options (and dass_mjx.xla_cpu's CPU lowering), the function,
its static arguments, and its arguments' tree (the static fields of the configs and the MJX model
in it) and shapes. Anything else changes nothing a trace could see. Each file carries a schema
version and its key, checked on load; one that does not read is traced again and overwritten.

Kept in a programs/ folder inside the compilation cache's, so a cache emptied is emptied of both.
On by default where the backend is a GPU, whose host traces while the device waits; off on a CPU
(where compiles dominate) unless DASS_MJX_PROGRAM_STORE=1; DASS_MJX_PROGRAM_STORE=0 turns it off.
Off as well where the compilation cache is off, on several devices (shardings would be part of
the text), and inside another trace (a stored program called under jit or vmap runs traced, as
jax.jit's function would).
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import importlib.metadata
import io
import os
import pickle
import threading
import warnings
import weakref
from pathlib import Path

import jax

from dass_mjx import provenance

ENV = "DASS_MJX_PROGRAM_STORE"
SCHEMA = "dass-mjx-program"
SCHEMA_VERSION = 1
FOLDER = "programs"
_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy")
_TRACING_OPTIONS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_rank_promotion",
    "jax_default_prng_impl",
    "jax_threefry_partitionable",
)
_ROOT = Path(__file__).resolve().parent
_ALL: weakref.WeakSet = weakref.WeakSet()  # every StoredJit, for forget()


class ProgramStoreError(ValueError):
    """A stored program's file is not one this code wrote (another schema, key or a damaged file)."""


def enabled() -> bool:
    """Whether programs are stored and loaded in this process (see the module docstring)."""
    value = os.environ.get(ENV, "")
    if value not in ("", "0", "1"):
        raise ValueError(f"{ENV} must be 0 or 1 (or unset), not {value!r}")
    if value == "0" or folder() is None or jax.device_count() != 1:
        return False
    return value == "1" or jax.default_backend() == "gpu"


def folder() -> Path | None:
    cache = jax.config.jax_compilation_cache_dir
    return Path(cache) / FOLDER if cache else None


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of the files a program's text may come from: dass_mjx's and cassie_model's."""
    import cassie_model

    digest = hashlib.sha256()
    for root in (_ROOT, Path(cassie_model.__file__).resolve().parent):
        for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            digest.update(str(path.relative_to(root.parent)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _versions() -> tuple:
    out = []
    for name in _PACKAGES:
        try:
            out.append((name, importlib.metadata.version(name)))
        except importlib.metadata.PackageNotFoundError:
            out.append((name, None))
    return tuple(out)


def _environment() -> tuple:
    """What, beyond the function and its arguments, decides a program's text in this process."""
    from dass_mjx import xla_cpu

    device = jax.devices()[0]
    options = tuple((name, str(getattr(jax.config, name, None))) for name in _TRACING_OPTIONS)
    return (code_fingerprint(), _versions(), device.platform, device.device_kind, options, xla_cpu._applied)


def program_key(name: str, statics: tuple, treedef, avals: tuple) -> str:
    parts = (SCHEMA_VERSION, _environment(), name, repr(statics), avals)
    digest = hashlib.sha256(repr(parts).encode())
    digest.update(_canonical_pickle(treedef))  # the static fields of configs and the MJX model, in full
    return digest.hexdigest()


def _canonical_pickle(obj) -> bytes:
    """pickle without its memo: equal objects give equal bytes however their parts are shared."""
    buffer = io.BytesIO()
    pickler = pickle.Pickler(buffer, protocol=5)
    pickler.fast = True
    pickler.dump(obj)
    return buffer.getvalue()


def _aval(x) -> tuple:
    a = jax.api_util.shaped_abstractify(x)
    return (tuple(a.shape), str(a.dtype), bool(a.weak_type))


def _shape(x) -> jax.ShapeDtypeStruct:
    a = jax.api_util.shaped_abstractify(x)
    return jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)


def save(path: Path, key: str, exported: jax.export.Exported, out_tree) -> None:
    blob = pickle.dumps(
        {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "key": key,
            "out_tree": out_tree,
            "exported": bytes(exported.serialize()),
        }
    )
    provenance.write_bytes_atomic(path, blob)


def load(path: Path, key: str) -> tuple[jax.export.Exported, object]:
    """(exported program, output tree) of the file; ProgramStoreError if it is not this key's."""
    data = path.read_bytes()  # FileNotFoundError: not stored yet
    try:
        record = pickle.loads(data)
        schema, version = record["schema"], record["schema_version"]
    except Exception as err:  # pickle, truncation and layout errors all mean "not our file"
        raise ProgramStoreError(
            f"{path}: not a readable stored program ({type(err).__name__}: {err})"
        ) from err
    if schema != SCHEMA or version != SCHEMA_VERSION:
        raise ProgramStoreError(
            f"{path}: schema {schema!r} version {version}, this code reads {SCHEMA!r} {SCHEMA_VERSION}"
        )
    if record["key"] != key:
        raise ProgramStoreError(
            f"{path}: holds another program (key {record['key'][:16]}, expected {key[:16]})"
        )
    try:
        return jax.export.deserialize(bytearray(record["exported"])), record["out_tree"]
    except Exception as err:
        raise ProgramStoreError(
            f"{path}: the program does not deserialize ({type(err).__name__}: {err})"
        ) from err


class _Program:
    """One stored program, lowered for this process: called with the original (dynamic) arguments."""

    def __init__(self, exported, out_tree, donate: tuple[int, ...], name: str):
        def call(*leaves):
            return exported.call(*leaves)

        call.__name__ = call.__qualname__ = f"{name}_stored"  # in compile logs: the function, from the store
        self._lowered = jax.jit(call, donate_argnums=donate).lower(*exported.in_avals)
        self.out_tree, self.out_avals = out_tree, exported.out_avals

    def compile(self):
        compiled = self._lowered.compile()

        def run(*dynamic):
            return jax.tree.unflatten(self.out_tree, compiled(*jax.tree.leaves(dynamic)))

        return run


class StoredJit:
    """jax.jit(fun, static_argnums, donate_argnums) whose programs are stored (module docstring).

    Called, lowered (.lower(*args).compile()) or shape-evaluated (.eval_shape) like the jitted
    function; where the store is off, or inside another trace, it is the jitted function."""

    def __init__(
        self,
        fun,
        static_argnums: tuple[int, ...] = (),
        donate_argnums: tuple[int, ...] = (),
        closure: str = "",
        **jit_kwargs,
    ):
        """closure: what fun closes over that shapes its program (repr of a config), for the key."""
        self._fun, self._static, self._donate = fun, tuple(static_argnums), tuple(donate_argnums)
        self._jitted = jax.jit(
            fun, static_argnums=static_argnums, donate_argnums=donate_argnums, **jit_kwargs
        )
        self._name = f"{fun.__module__}.{fun.__qualname__}({closure})"
        self._lowered: dict[tuple, _Program] = {}  # by signature, this process's
        self._compiled: dict[tuple, concurrent.futures.Future] = {}
        self._lock = threading.Lock()  # a compile ahead (a background thread) and a call may meet
        functools.update_wrapper(self, fun)
        _ALL.add(self)

    def forget(self) -> None:
        self._lowered.clear()
        self._compiled.clear()

    def _split(self, args) -> tuple[tuple, tuple]:
        statics = tuple(args[i] for i in self._static)
        dynamic = tuple(a for i, a in enumerate(args) if i not in self._static)
        return statics, dynamic

    def _program(self, args) -> tuple[tuple, _Program, tuple] | None:
        """(signature, program, dynamic arguments) of these arguments from the store (traced and
        stored if absent), or None where the jitted function serves."""
        if not enabled():
            return None
        statics, dynamic = self._split(args)
        leaves, treedef = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None
        avals = tuple(_aval(x) for x in leaves)
        signature = (statics, treedef, avals)
        if signature not in self._lowered:
            self._lowered[signature] = self._stored(args, statics, dynamic, treedef, avals)
        program = self._lowered[signature]
        return (signature, program, dynamic) if program is not None else None

    def _compiled_for(self, signature, program: _Program):
        """The stored program compiled, once per signature in this process: a second thread that
        asks while the first compiles waits for its result."""
        with self._lock:
            future = self._compiled.get(signature)
            owner = future is None
            if owner:
                future = self._compiled[signature] = concurrent.futures.Future()
        if owner:
            try:
                future.set_result(program.compile())
            except BaseException as err:
                with self._lock:
                    del self._compiled[signature]
                future.set_exception(err)
        return future.result()

    def compile_ahead(self, *args) -> bool:
        """Compile (or load from the persistent cache) the program of these arguments (arrays or
        their ShapeDtypeStructs) in a background thread; a later call with their shapes runs it,
        waiting for the compile if need be. Lowered here, in the caller's thread (a trace beside
        another thread's gives other text each time, which the persistent cache never finds).
        False, doing nothing, where the store is off: a jitted function keeps no program compiled
        apart from its calls."""
        found = self._program(args)
        if found is None:
            return False
        signature, program, _ = found
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"{self._fun.__name__}-compile")
        pool.submit(self._compiled_for, signature, program)
        pool.shutdown(wait=False)
        return True

    def _donated_leaves(self, dynamic) -> tuple[int, ...]:
        positions = [i for i in range(len(dynamic) + len(self._static)) if i not in self._static]
        out, start = [], 0
        for position, arg in zip(positions, dynamic):
            n = len(jax.tree.leaves(arg))
            if position in self._donate:
                out.extend(range(start, start + n))
            start += n
        return tuple(out)

    def _stored(self, args, statics, dynamic, treedef, avals) -> _Program | None:
        try:
            key = program_key(self._name, statics, treedef, avals)
        except Exception as err:  # static fields pickle cannot write (a recursive one)
            return self._not_stored(err)
        path = folder() / f"{self._fun.__qualname__.replace('.<locals>', '').strip('_')}-{key[:24]}.program"
        donate = self._donated_leaves(dynamic)
        try:
            exported, out_tree = load(path, key)
        except FileNotFoundError:
            exported = None
        except ProgramStoreError as err:
            warnings.warn(f"{err}; tracing it again", RuntimeWarning, stacklevel=3)
            exported = None
        try:
            if exported is None:
                exported, out_tree = self._export(args, treedef, dynamic, donate)
                save(path, key, exported, out_tree)
            return _Program(exported, out_tree, donate, self._fun.__name__)
        except Exception as err:  # a program jax.export cannot keep (a custom call, an effect)
            return self._not_stored(err)

    def _not_stored(self, err: Exception) -> None:
        warnings.warn(f"{self._name}: not stored ({type(err).__name__}: {err})", RuntimeWarning, stacklevel=4)

    def _export(self, args, treedef, dynamic, donate):
        """Trace and lower the function (jax.export) on the arguments' shapes: (program, output tree)."""
        trees = []

        def flat(*leaves):
            dynamic = iter(jax.tree.unflatten(treedef, leaves))
            full = [args[i] if i in self._static else next(dynamic) for i in range(len(args))]
            out_leaves, out_tree = jax.tree.flatten(self._fun(*full))
            trees.append(out_tree)
            return out_leaves

        flat.__name__ = flat.__qualname__ = self._fun.__name__
        shapes = [_shape(x) for x in jax.tree.leaves(dynamic)]
        return jax.export.export(jax.jit(flat, donate_argnums=donate))(*shapes), trees[-1]

    def __call__(self, *args, **kwargs):
        found = None if kwargs else self._program(args)
        if found is None:
            return self._jitted(*args, **kwargs)
        signature, program, dynamic = found
        return self._compiled_for(signature, program)(*dynamic)

    def lower(self, *args, **kwargs):
        found = None if kwargs else self._program(args)
        if found is None:
            return self._jitted.lower(*args, **kwargs)
        signature, program, _ = found
        return _Lowered(lambda: self._compiled_for(signature, program))

    def eval_shape(self, *args):
        """The outputs' shapes and dtypes, from the stored program where there is one (no trace)."""
        found = self._program(args)
        if found is None:
            return jax.eval_shape(self._jitted, *args)
        _, program, _ = found
        return jax.tree.unflatten(program.out_tree, [_shape(a) for a in program.out_avals])

    def _cache_size(self) -> int:
        """Programs this process compiled for it: the jitted function's and the stored ones."""
        return self._jitted._cache_size() + len(self._compiled)


class _Lowered:
    """What StoredJit.lower returns: compile() as jax's Lowered has, sharing the calls' compiled program."""

    def __init__(self, compile_once):
        self.compile = compile_once


def forget() -> None:
    """Drop this process's loaded and compiled stored programs (as jax.clear_caches does its own):
    the next call reads the store again, as a new process would."""
    for stored in list(_ALL):
        stored.forget()


def jit(
    fun=None, *, static_argnums: tuple[int, ...] = (), donate_argnums: tuple[int, ...] = (), **jit_kwargs
):
    """StoredJit as a decorator: @program_store.jit or @program_store.jit(static_argnums=...)."""
    if fun is None:
        return functools.partial(
            jit, static_argnums=static_argnums, donate_argnums=donate_argnums, **jit_kwargs
        )
    return StoredJit(fun, static_argnums=static_argnums, donate_argnums=donate_argnums, **jit_kwargs)
