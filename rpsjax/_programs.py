"""How rpsjax compiles its programs: :func:`jit` (``jax.jit`` with rpsjax's compiler options),
and programs kept across processes: a jitted function whose traced and lowered programs are
stored (``jax.export``) beside JAX's persistent compilation cache.

On the CPU, XLA compiles rpsjax's programs with its loop emitters rather than its MLIR fusion
emitters (:data:`CPU_OPTIONS`): rpsjax's programs are hundreds of small fusions inside while
loops, which the loop emitters compile in less time; the calibration loop also runs faster,
the solves somewhat slower (``benchmarks/bench_compile.py`` measures both in one process).

The compilation cache lets a later process skip compiling a program; it still traces the
Python function and lowers it to find the cache entry, which for rpsjax's larger programs takes
longer than loading the compiled program. A :class:`Kept` function called with concrete arrays
while the compilation cache is on loads the lowered program stored by an earlier process with
the same code, static arguments, argument shapes and JAX settings, and runs it; the compiled
program then comes from the compilation cache as before. Traced arguments (a call inside
``jit``, ``vmap`` or ``grad``), arrays on several devices, or no compilation cache: the jitted
function as it is.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import inspect
import os
import pickle
import sys
import threading
from collections.abc import Callable

import jax
import numpy as np

#: XLA options of rpsjax's programs on the CPU (module docstring); none where its XLA lacks them.
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: Lowered programs a process keeps in memory (each with its compiled program), per function.
MAX_KEPT = 64
_SCALARS = (bool, int, float, complex)


_top_level: Callable[[], bool] | None  # whether a call is made at the top level, not in another's trace
try:
    from jax._src.core import trace_state_clean as _top_level
except ImportError:  # (a JAX without it: XLA's own options everywhere)
    _top_level = None


@functools.cache
def compiler_options() -> dict | None:
    """The compiler options of rpsjax's programs on the default backend: :data:`CPU_OPTIONS` on a
    CPU whose XLA accepts them (tried once on a one-element program), else None (XLA's own)."""
    if _top_level is None or jax.default_backend() != "cpu":
        return None
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_OPTIONS).lower(np.float32(0)).compile()
    except Exception:  # (an XLA without the option: "No such compile option")
        return None
    return dict(CPU_OPTIONS)


class jit:  # noqa: N801  (named as the function it stands for)
    """``jax.jit(fn, **kwargs)``, compiled with :func:`compiler_options` when called at the top level
    (JAX takes compiler options only there; inside another function's trace it is that
    program's part). The options are settled at the first top-level call, once the backend is
    known, not at import. Its attributes (``lower``, ``trace``) are the jitted function's."""

    def __init__(self, fn, **kwargs):
        self._fn, self._kwargs = fn, kwargs
        self._plain, self._top = jax.jit(fn, **kwargs), None
        functools.update_wrapper(self, fn)

    def _jitted(self):
        if _top_level is None or not _top_level():
            return self._plain
        if self._top is None:
            options = compiler_options()
            self._top = self._plain if options is None else jax.jit(self._fn, compiler_options=options, **self._kwargs)
        return self._top

    def __call__(self, *args, **kwargs):
        return self._jitted()(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._jitted(), name)

    def _cache_size(self) -> int:
        """Programs compiled for the function in this process (``jax.jit``'s count of its own)."""
        own = [self._plain] + ([self._top] if self._top not in (None, self._plain) else [])
        return sum(j._cache_size() for j in own)


def _folder() -> str | None:
    """The folder for kept programs: ``rpsjax-programs`` in JAX's compilation cache folder, if set
    (and jit is not disabled: then every call runs as the jitted function does, eagerly)."""
    base = getattr(jax.config, "jax_compilation_cache_dir")  # (flags the type stubs do not name)
    return os.path.join(base, "rpsjax-programs") if base and not getattr(jax.config, "jax_disable_jit") else None


@functools.cache
def _code_digest() -> str:
    """What a stored program depends on besides its arguments: rpsjax's source files, and the
    versions of Python, JAX, jaxlib and NumPy."""
    h = hashlib.sha256()
    here = os.path.dirname(os.path.abspath(__file__))
    for root, dirs, files in os.walk(here):
        dirs.sort()
        for name in sorted(f for f in files if f.endswith(".py")):
            with open(os.path.join(root, name), "rb") as f:
                h.update(name.encode() + f.read())
    versions = (sys.version, jax.__version__, importlib.metadata.version("jaxlib"), np.__version__)
    h.update(repr(versions).encode())
    return h.hexdigest()


try:
    from jax._src.config import trace_context as _trace_context
except ImportError:  # (a JAX without it: the public settings that change a trace)
    _trace_context = None


def _settings() -> tuple:
    """The JAX settings a trace depends on (those ``jax.jit`` keys its own programs on), and x64."""
    x64 = getattr(jax.config, "jax_enable_x64")
    if _trace_context is not None:
        return _trace_context() + (x64,)
    names = ("jax_numpy_dtype_promotion", "jax_numpy_rank_promotion", "jax_default_matmul_precision")
    return tuple(getattr(jax.config, n) for n in names) + (x64,)


def _leaf_signature(x):
    """A leaf's shape, dtype and weak type; None for one that is traced or not an array on one device."""
    if isinstance(x, jax.core.Tracer):
        return None
    if isinstance(x, jax.Array):
        return x.aval if len(x.sharding.device_set) == 1 else None
    if isinstance(x, (np.ndarray, np.generic)):
        return ("numpy", x.shape, x.dtype.str)
    if isinstance(x, _SCALARS):
        return type(x).__name__
    return None


def _runner(exported, name: str):
    """The jitted call of a lowered program, named ``<name>_stored``."""

    def run(*leaves):
        return exported.call(*leaves)

    run.__name__ = run.__qualname__ = f"{name}_stored"
    return jit(run)


class Kept:
    """:func:`jit` of ``fn`` with ``static_argnames`` whose programs are kept across processes
    (module docstring). Its attributes (``trace``, ``lower``) are the jitted function's."""

    def __init__(self, fn, static_argnames: tuple[str, ...] = ()):
        self._jitted = jit(fn, static_argnames=static_argnames)
        self._static = frozenset(static_argnames)
        self._signature = inspect.signature(fn)
        self._params = tuple(self._signature.parameters)
        self._static_at = tuple(i for i, n in enumerate(self._params) if n in self._static)
        self._dynamic_at = tuple(i for i, n in enumerate(self._params) if n not in self._static)
        self._static_names = tuple(self._params[i] for i in self._static_at)
        self._dynamic_names = tuple(self._params[i] for i in self._dynamic_at)
        self._name = f"{fn.__module__}.{fn.__qualname__}"
        self._memory: dict = {}
        self._lock = threading.Lock()
        functools.update_wrapper(self, fn)

    def __getattr__(self, name):
        return getattr(self._jitted, name)

    def programs(self) -> int:
        """How many programs this process holds for the function (kept and jitted)."""
        return sum(1 for v in self._memory.values() if v) + self._jitted._cache_size()

    def _split(self, args, kwargs):
        """``(static arguments, the others)`` of a call, each a tuple in the function's order."""
        if not kwargs and len(args) == len(self._params):
            return tuple(args[i] for i in self._static_at), tuple(args[i] for i in self._dynamic_at)
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        values = [bound.arguments[n] for n in self._params]
        return tuple(values[i] for i in self._static_at), tuple(values[i] for i in self._dynamic_at)

    def __call__(self, *args, **kwargs):
        folder = _folder()
        if folder is None:
            return self._jitted(*args, **kwargs)
        statics, dynamic = self._split(args, kwargs)
        leaves, tree = jax.tree_util.tree_flatten(dynamic)
        signature = tuple(map(_leaf_signature, leaves))
        if None in signature:
            return self._jitted(*args, **kwargs)
        key = (statics, tree, signature, _settings())
        with self._lock:  # (a calibration study calls some functions from two threads)
            entry = self._memory.get(key)
            if entry is None:
                entry = self._load_or_export(folder, key, leaves)
                if len(self._memory) >= MAX_KEPT:
                    self._memory.pop(next(iter(self._memory)))
                self._memory[key] = entry
        if not entry:
            return self._jitted(*args, **kwargs)
        call, out_tree = entry
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _load_or_export(self, folder, key, leaves):
        """``(jitted call of the lowered program, its output tree)``; False where the program
        cannot be kept (static arguments without a stable name, a program JAX cannot export)."""
        statics, tree, signature, settings = key
        stable = tuple(v if type(v).__repr__ is not object.__repr__ else type(v).__name__ for v in settings)
        text = repr((self._name, statics, str(tree), signature, stable, jax.default_backend(), _code_digest()))
        if " at 0x" in text:
            return False
        path = os.path.join(folder, f"{self._name.rsplit('.', 1)[-1]}-{hashlib.sha256(text.encode()).hexdigest()}.bin")
        try:
            with open(path, "rb") as f:
                blob, out_tree = pickle.load(f)
            return _runner(jax.export.deserialize(blob), self.__name__), out_tree
        except Exception:  # none stored yet, or unreadable: lowered afresh
            pass
        outs = []

        def flat(*flat_leaves):
            values = dict(zip(self._static_names, statics)) | dict(
                zip(self._dynamic_names, jax.tree_util.tree_unflatten(tree, flat_leaves))
            )
            out = self._jitted(**values)
            out_leaves, out_tree = jax.tree_util.tree_flatten(out)
            outs.append(out_tree)
            return out_leaves

        flat.__name__ = flat.__qualname__ = self.__name__  # (the program's name, as jitted)
        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            blob = exported.serialize()
        except Exception:
            return False
        try:
            os.makedirs(folder, exist_ok=True)
            part = f"{path}.{os.getpid()}.part"
            with open(part, "wb") as f:
                pickle.dump((blob, outs[0]), f)
            os.replace(part, path)
        except OSError:
            pass  # (kept in this process only)
        return _runner(exported, self.__name__), outs[0]


def kept(*, static_argnames: tuple[str, ...] = ()):
    """Decorator: :class:`Kept` of the function with these static arguments."""
    return lambda fn: Kept(fn, static_argnames)
