"""Large per-sample CasADi Functions compiled to C once and cached on disk.

CasADi evaluates an SX Function in its virtual machine at about 6 ns per instruction. The
Jenkins-monodromy state function of the 3D drum has ~6500 instructions and is evaluated at
every Magnus node of every orbit: 36 us a column in the virtual machine, 2 us compiled
(``gcc -O1``, measured on this code). :func:`compiled` generates the C code of such a Function,
builds it with the system C compiler into a shared library and loads it with
:func:`casadi.external`; the library is cached under a key of the C source, the compiler, its
flags and the CasADi version, so the build (about 1 s) is paid once per machine.

The generated code does the same floating-point operations in the same order as the virtual
machine (contraction to fused multiply-add is switched off), so the results are identical.

Failure paths: no compiler, a failing build, an unwritable cache or a broken cached library
give the original Function back (the reason is in :func:`status` and warned once); a library
is written to a temporary file and renamed, so two processes building the same key, or an
interrupt during the build, never leave a half-written library behind.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import ConfigError

#: ``hb.compile`` values
POLICIES = ("auto", "always", "never")
#: "auto" compiles Functions with at least this many SX instructions (below, the virtual
#: machine's per-call cost is small and the build would not pay for itself)
MIN_INSTRUCTIONS = 500
#: "auto" compiles the harmonic-balance graphs that are only evaluated when one evaluation runs at
#: least this many SX instructions (~20 us in the virtual machine, the order of the calls'
#: overhead in the MX graph around the compiled parts; measured on the continuation: the main
#: job 1.7 -> 1.0 s CPU, a 2D located branch 14 -> 9 s); an SX-expanded graph's transforms count
#: too (:meth:`wm_casadi.hb.HarmonicBalance._compiles`: Duffing H = 7, N = 64, 1 408 of physics and
#: 7 680 of transforms, 45 -> 12 us a residual compiled)
MIN_WORK = 4000
#: compiler flags: -O1 builds the 3D state function in 0.8 s and runs it as fast as -O3
FLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")

_loaded: dict = {}
_status: dict = {}
_warned: set = set()


def check_policy(policy) -> None:
    if policy not in POLICIES:
        raise ConfigError(f"hb.compile = {policy!r}: must be one of " + ", ".join(repr(p) for p in POLICIES))


def cache_dir() -> Path:
    """Where compiled libraries are kept: ``$WM_CASADI_CACHE``, else ``$XDG_CACHE_HOME/wm_casadi``
    (``~/.cache/wm_casadi``)."""
    env = os.environ.get("WM_CASADI_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "wm_casadi"


def compiler() -> str | None:
    """The C compiler: ``$CC`` if set (None if it is not found), else ``cc`` or ``gcc`` on the PATH."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc")


def status() -> dict:
    """Per Function name: ``"compiled"``, ``"cached"`` or why it runs in the virtual machine."""
    return dict(_status)


def is_compiled(f: ca.Function) -> bool:
    """Whether ``f`` is a compiled (external) Function: it has no SX graph to expand or differentiate."""
    return f.class_name() == "External"


def _declined(name: str, state: str, why: str, message: str) -> None:
    """Record in :func:`status` that ``name`` runs as ``state`` because of ``why``, and warn
    ``message`` once per (state, why), at the caller of the function that declined."""
    _status[name] = f"{state} ({why})"
    if (state, why) not in _warned:
        _warned.add((state, why))
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _fallback(f: ca.Function, why: str) -> ca.Function:
    _declined(f.name(), "virtual machine", why,
              f"wm_casadi: {f.name()} runs in CasADi's virtual machine, not compiled: {why}")
    return f


def _source(f: ca.Function) -> str:
    cg = ca.CodeGenerator(f.name(), {"with_header": False})
    cg.add(f)
    return cg.dump()


def library_path(f: ca.Function, source: str | None = None, cc: str | None = None) -> Path:
    """Where the compiled library of ``f`` is cached: named by a hash of its C source (``source``,
    generated if None), the compiler (``cc``, found if None), the flags and the CasADi version."""
    return _cache_path(f.name(), [_source(f) if source is None else source, cc, ca.__version__])


def _cache_path(name: str, parts: list) -> Path:
    """The cached library ``name`` built from ``parts`` (the source first, then the compiler: found
    if None), named by a hash of them and the flags."""
    source, cc, *rest = parts
    key = "\0".join([source, (compiler() if cc is None else cc) or "", *FLAGS, *rest])
    return cache_dir() / f"{name}_{hashlib.sha256(key.encode()).hexdigest()[:24]}.so"


def wanted(f: ca.Function, policy: str = "auto", work: float | None = None) -> bool:
    """Whether :func:`compiled` compiles ``f`` under ``policy`` (by its size; a missing compiler
    or a failing build are found only when it tries).

    ``work``: for ``"auto"``, the SX instructions of one evaluation of the graph ``f`` is part
    of, against :data:`MIN_WORK`; None: ``f``'s own instructions against :data:`MIN_INSTRUCTIONS`.
    """
    check_policy(policy)
    if policy != "auto":
        return policy == "always"
    return f.n_instructions() >= MIN_INSTRUCTIONS if work is None else work >= MIN_WORK


def compiled(f: ca.Function, policy: str = "auto") -> ca.Function:
    """``f`` as a compiled external Function (same inputs, outputs and results), or ``f`` itself.

    Parameters
    ----------
    f : casadi.Function
        A Function without free variables that CasADi can generate C code for (an SX
        Function, a map of one); no derivatives are needed of the result: the compiled
        Function has none.
    policy : str
        ``"auto"``: compile if ``f`` has at least :data:`MIN_INSTRUCTIONS` instructions;
        ``"always"``: compile whatever its size; ``"never"``: return ``f``.
    """
    if not wanted(f, policy):
        return f
    name = f.name()
    cc = compiler()
    if cc is None:
        return _fallback(f, "no C compiler found (set CC, or install cc/gcc)")
    source = _source(f)
    lib = library_path(f, source, cc)
    key = lib.name
    if key in _loaded:
        _status[name] = "cached"
        return _loaded[key]
    if lib.exists():
        try:
            ext = ca.external(name, str(lib))
            _loaded[key] = ext
            _status[name] = "cached"
            return ext
        except RuntimeError:
            # a library that does not load (truncated, other platform): build it again
            lib.unlink(missing_ok=True)
    why = _build(name, source, cc, lib)
    if why is not None:
        return _fallback(f, why)
    try:
        ext = ca.external(name, str(lib))
    except RuntimeError as e:
        return _fallback(f, f"the compiled library does not load ({str(e).splitlines()[0][:200]})")
    _loaded[key] = ext
    _status[name] = "compiled"
    return ext


def _build(name: str, source: str, cc: str, lib: Path) -> str | None:
    """Compile ``source`` into the shared library ``lib`` (via a temporary file and a rename);
    None, or why it failed."""
    d = lib.parent
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=d, prefix=".build-") as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            out = Path(tmp) / "lib.so"
            run = subprocess.run([cc, *FLAGS, str(src), "-o", str(out), "-lm"], capture_output=True, text=True)
            if run.returncode != 0:
                return f"{Path(cc).name} failed: {run.stderr.strip()[:300]}"
            os.replace(out, lib)
    except OSError as e:
        return f"cache {d} not writable ({e.strerror or e})"
    return None


def c_library_path(name: str, source: str, cc: str | None = None) -> Path:
    """Where :func:`c_library` caches ``source``'s library: named by a hash of the source, the
    compiler (``cc``, found if None) and the flags."""
    return _cache_path(name, [source, cc])


def c_library(name: str, source: str, policy: str = "auto"):
    """A hand-written C ``source`` built like :func:`compiled`'s (same compiler, flags and cache)
    and loaded with :mod:`ctypes`; None (the reason in :func:`status`, warned once) if ``policy`` is
    ``"never"`` or there is no compiler, the build fails or the library does not load."""
    import ctypes

    check_policy(policy)
    if policy == "never":
        return None
    cc = compiler()
    if cc is None:
        why = "no C compiler found (set CC, or install cc/gcc)"
    else:
        lib = c_library_path(name, source, cc)
        if lib.name in _loaded:
            _status[name] = "cached"
            return _loaded[lib.name]
        out, built, why = _load_built(name, source, cc, lib, lambda path: ctypes.CDLL(str(path)), OSError)
        if out is not None:
            _loaded[lib.name] = out
            _status[name] = "compiled" if built else "cached"
            return out
    _declined(name, "numpy", why, f"wm_casadi: {name} runs in numpy, not compiled: {why}")
    return None


def _load_built(name: str, source: str, cc: str, lib: Path, load, error):
    """``load(lib)`` of ``source``'s cached library ``lib``, built first if it is absent and built
    again once if it does not load (truncated, another platform; ``load`` raising ``error``).

    Returns ``(loaded, built, None)``, or ``(None, built, why)``.
    """
    why, built = None, False
    for _ in range(2):
        built = not lib.exists()
        if built:
            why = _build(name, source, cc, lib)
            if why is not None:
                return None, built, why
        try:
            return load(lib), built, None
        except error as e:
            why = f"the compiled library does not load ({str(e).splitlines()[0][:200] if str(e) else type(e).__name__})"
            lib.unlink(missing_ok=True)
    return None, built, why


def c_external(f: ca.Function, source: str, trials, policy: str = "auto") -> ca.Function | None:
    """A hand-written C ``source`` in place of ``f``: CasADi's external-function API under
    ``f.name()``, built like :func:`compiled`'s (same compiler, flags and cache) and loaded with
    :func:`casadi.external`.

    It is used only if it has ``f``'s inputs and outputs (sizes and sparsities) and gives ``f``'s
    bits on every input list of ``trials`` (``f`` evaluated as it is: in the virtual machine, whose
    bits the generated code of :func:`compiled` has too). None (the reason in :func:`status`, warned
    once) if ``policy`` is ``"never"``, there is no compiler, the build fails, the library does not
    load or a check fails: the caller then takes ``f`` compiled the usual way.
    """
    check_policy(policy)
    if policy == "never":
        return None
    name = f.name()
    cc = compiler()
    why = "no C compiler found (set CC, or install cc/gcc)" if cc is None else None
    if cc is not None:
        lib = c_library_path(name, source, cc)
        if lib.name in _loaded:
            _status[name] = "cached (hand-written C)"
            return _loaded[lib.name]
        ext, built, why = _load_built(name, source, cc, lib, lambda path: ca.external(name, str(path)), RuntimeError)
        if ext is not None:
            why = _same_as(ext, f, trials)
            if why is None:
                _loaded[lib.name] = ext
                _status[name] = ("compiled" if built else "cached") + " (hand-written C)"
                return ext
    _declined(name, "generated C", why, f"wm_casadi: the hand-written C of {name} is not used: {why}")
    return None


def _same_as(ext: ca.Function, f: ca.Function, trials) -> str | None:
    """None if ``ext`` has ``f``'s interface and bits on ``trials``, else what differs."""
    if (ext.n_in(), ext.n_out()) != (f.n_in(), f.n_out()):
        return "its inputs or outputs differ from the generated code's"
    for i in range(f.n_in()):
        if ext.sparsity_in(i) != f.sparsity_in(i):
            return f"input {f.name_in(i)} has another shape"
    for i in range(f.n_out()):
        if ext.sparsity_out(i) != f.sparsity_out(i):
            return f"output {f.name_out(i)} has another shape"
    for args in trials:
        for a, b, nm in zip(ext.call(list(args)), f.call(list(args)), f.name_out()):
            if np.asarray(a.nonzeros()).tobytes() != np.asarray(b.nonzeros()).tobytes():
                return f"output {nm} differs from the generated code's in its bits"
    return None
