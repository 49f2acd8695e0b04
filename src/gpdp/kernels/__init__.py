"""bfloat16 matrix products for the training update: Intel AMX through an XLA FFI custom call, or XLA.

`bf16_matmul(x, w)` rounds both operands to bfloat16 and multiplies them with float32 accumulation and a
float32 result; its gradient does the same for the two backward products (dx = g w^T, dw = x^T g), so every
matmul of a network's forward and backward pass reads bfloat16 while parameters, optimiser state and every
other operation stay float32 (mixed precision as in Micikevicius et al. 2018, with bfloat16 instead of
float16 so no loss scaling is needed).

Where it runs:
- x86-64 Linux CPU with AMX-BF16 (Intel Sapphire Rapids and later): `amx_matmul.cc`, compiled on first use
  with the system C++ compiler against JAX's FFI headers into a cache folder (GPDP_KERNEL_CACHE, default
  ~/.cache/gpdp/kernels), loaded and registered with XLA. XLA's own CPU dot does not use AMX: on the 2-core
  development VM a 256^3 product ran at about 190 GFLOP/s in float32 under XLA and its bfloat16 dot only
  paid in one of the three layouts a backward pass needs (benchmarks/matmul_layouts.py).
- GPU: XLA's native bfloat16 dot (preferred_element_type=float32).
- any other CPU: the operands are rounded to bfloat16 and multiplied in float32 by XLA: the same numbers up
  to summation order, no faster. `acceleration()` says which of the three is in use.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gpdp.errors import GPDPError

MATMUL_PRECISIONS = ("auto", "float32", "bfloat16", "float32-blas")
_TARGET = "gpdp_amx_matmul"
_SOURCE = Path(__file__).with_name("amx_matmul.cc")
_BLAS_TARGET = "gpdp_blas_matmul"
_BLAS_SOURCE = Path(__file__).with_name("blas_matmul.cc")
# CBLAS sgemm names, most specific first, with the width of their integer arguments: numpy's wheels carry an
# ILP64 OpenBLAS with prefixed, suffixed symbols; a system OpenBLAS, BLIS or MKL exports plain cblas_sgemm (LP64).
_SGEMM_SYMBOLS = (("scipy_cblas_sgemm64_", 64), ("cblas_sgemm64_", 64), ("scipy_cblas_sgemm", 32),
                  ("cblas_sgemm", 32))
_lock = threading.Lock()
_state: dict = {}


def check_precision(precision: str) -> str:
    if precision not in MATMUL_PRECISIONS:
        raise GPDPError(f"unknown matmul precision {precision!r}; choose one of {', '.join(MATMUL_PRECISIONS)}")
    return precision


def resolve_precision(precision: str) -> str:
    """'auto' -> 'bfloat16' where its products are accelerated (AMX, GPU), else 'float32'; others unchanged.

    bfloat16 is the default where it runs faster because it measured 1.6x float32 on the AMX VM and learned
    the same within seed noise (results/bench/precision/equivalence.md); where it would only be emulated it
    is slower than float32, so auto keeps float32 there. 'float32-blas' (XLA's float32 products handed to the
    BLAS numpy uses) is only taken when asked for: auto does not pick it before a training equivalence check
    like bfloat16's has been made on the CPUs where it is faster (docs/performance.md)."""
    if check_precision(precision) != "auto":
        return precision
    return "bfloat16" if acceleration() in ("amx", "gpu") else "float32"


def cpu_has_amx() -> bool:
    """Linux x86-64 with the AMX-BF16 and AVX512-BF16 flags in /proc/cpuinfo."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text().split("flags", 2)[1].split("\n", 1)[0].split()
    except (OSError, IndexError):
        return False
    return {"amx_bf16", "amx_tile", "avx512_bf16", "avx512bw"} <= set(flags)


def _cache_dir() -> Path:
    return Path(os.environ.get("GPDP_KERNEL_CACHE") or Path.home() / ".cache" / "gpdp" / "kernels")


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def build(verbose: bool = False, source: Path = _SOURCE) -> Path:
    """Compile a kernel source (amx_matmul.cc by default; once per source, compiler and jaxlib version) and
    return the library's path.

    The library is written to a temporary name and renamed, so an interrupted build leaves nothing half-written.
    Raises GPDPError when there is no C++ compiler or the compiler fails."""
    import jaxlib

    amx = source == _SOURCE
    cxx = _compiler()
    if cxx is None:
        what = "bfloat16 matmuls on AMX" if amx else "matmul precision float32-blas"
        raise GPDPError(f"{what} needs a C++ compiler (c++, g++ or clang++ on PATH, or CXX)")
    include = jax.ffi.include_dir()
    flags = ["-O3", "-std=c++17", "-shared", "-fPIC", "-w"]
    if amx:
        flags[4:4] = ["-mamx-tile", "-mamx-bf16", "-mavx512f", "-mavx512bw", "-mavx512bf16"]
    key = hashlib.sha256(source.read_bytes() + " ".join([cxx, jaxlib.__version__, *flags]).encode()).hexdigest()
    lib = _cache_dir() / f"libgpdp_{'amx' if amx else 'blas'}_{key[:16]}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=lib.parent, suffix=".so.part")
    os.close(fd)
    try:
        proc = subprocess.run([cxx, *flags, f"-I{include}", str(source), "-o", tmp], capture_output=True,
                              text=True)
        if proc.returncode != 0:
            raise GPDPError(f"compiling {source.name} with {cxx} failed:\n{proc.stderr.strip()[-2000:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    if verbose:
        print(f"built {lib}", file=sys.stderr)
    return lib


def _load_amx() -> bool:
    """Build, load and register the AMX kernel once; False (and why, in _state) when it cannot run here."""
    with _lock:
        if "amx" in _state:
            return _state["amx"]
        ok, why = False, ""
        if os.environ.get("GPDP_DISABLE_AMX"):
            why = "GPDP_DISABLE_AMX is set"
        elif not cpu_has_amx():
            why = "this CPU has no AMX-BF16"
        else:
            try:
                handle = ctypes.cdll.LoadLibrary(str(build()))
                if handle.gpdp_amx_request() != 1:
                    why = "Linux refused the AMX tile state (arch_prctl)"
                else:
                    jax.ffi.register_ffi_target(_TARGET, jax.ffi.pycapsule(handle.GpdpAmxMatmul), platform="cpu")
                    _state["handle"] = handle
                    ok = True
            except (GPDPError, OSError) as e:
                why = str(e).splitlines()[0]
        _state["amx"], _state["why"] = ok, why
        return ok


def _loaded_blas_libraries() -> list[str]:
    """The shared libraries with "blas" or "mkl" in their name that this process has mapped (numpy's first)."""
    import numpy  # noqa: F401  (maps the BLAS numpy links to)

    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = []
    for line in maps:
        path = line.split()[-1] if len(line.split()) >= 6 else ""
        name = os.path.basename(path).lower()
        if path.startswith("/") and (".so" in name) and ("blas" in name or "mkl_rt" in name) and path not in paths:
            paths.append(path)
    return sorted(paths, key=lambda p: "numpy" not in p)


def find_sgemm() -> tuple[str, str, int, int] | None:
    """(library path, symbol, its integer width, address) of a CBLAS sgemm this process can call, or None."""
    for path in _loaded_blas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol, bits in _SGEMM_SYMBOLS:
            fn = getattr(lib, symbol, None)
            if fn is not None:
                return path, symbol, bits, ctypes.cast(fn, ctypes.c_void_p).value
    return None


def _load_blas() -> bool:
    """Build, load and register the BLAS kernel once; False (and why, in _state) when it cannot run here."""
    with _lock:
        if "blas" in _state:
            return _state["blas"]
        ok, why = False, ""
        found = find_sgemm()
        if found is None:
            why = "no CBLAS sgemm found among this process's libraries"
        else:
            path, symbol, bits, address = found
            try:
                handle = ctypes.cdll.LoadLibrary(str(build(source=_BLAS_SOURCE)))
                if handle.gpdp_blas_set_sgemm(ctypes.c_void_p(address), bits) != 1:
                    why = "the kernel refused the sgemm it was given"
                else:
                    jax.ffi.register_ffi_target(_BLAS_TARGET, jax.ffi.pycapsule(handle.GpdpBlasMatmul), platform="cpu")
                    _state["blas_handle"] = handle
                    _state["blas_library"] = f"{os.path.basename(path)}:{symbol}"
                    ok = True
            except (GPDPError, OSError) as e:
                why = str(e).splitlines()[0]
        _state["blas"], _state["blas_why"] = ok, why
        return ok


def blas_route() -> str:
    """Where float32-blas products run in this process: 'blas (LIBRARY:SYMBOL)', 'gpu' (XLA's dot there) or
    'unavailable (reason)'."""
    if jax.default_backend() != "cpu":
        return "gpu"
    return f"blas ({_state['blas_library']})" if _load_blas() else f"unavailable ({_state['blas_why']})"


def acceleration() -> str:
    """How bfloat16 matmuls run in this process: 'amx', 'gpu' or 'emulated (reason)'."""
    if jax.default_backend() != "cpu":
        return "gpu"
    if _load_amx():
        return "amx"
    return f"emulated ({_state['why']})"


def prepare(precision: str) -> str:
    """Called by an agent built with `precision`: for bfloat16, builds and loads the kernel now (so that run
    records name the route) and warns once when the products are only emulated. Returns acceleration()."""
    if resolve_precision(precision) == "float32":
        return "float32"
    if precision == "float32-blas":
        route = blas_route()
        if route.startswith("unavailable"):
            raise GPDPError(f"matmul precision float32-blas cannot run here: {route[13:-1]}; use float32")
        return route
    route = acceleration()
    if route.startswith("emulated") and not _state.get("warned"):
        _state["warned"] = True
        warnings.warn(f"bfloat16 matmuls are emulated here, {route[10:-1]}: the numbers of an AMX run, but slower "
                      "than float32", stacklevel=2)
    return route


def status() -> str:
    """What this process has used for bfloat16 matmuls so far, without building anything: 'amx',
    'emulated (reason)' or 'unused' (for provenance records)."""
    if "amx" not in _state:
        return "gpu" if _state.get("gpu") else "unused"
    return "amx" if _state["amx"] else f"emulated ({_state['why']})"


def blas_status() -> str:
    """What this process has used for float32-blas products so far, without building anything."""
    if "blas" not in _state:
        return "unused"
    return f"blas ({_state['blas_library']})" if _state["blas"] else f"unavailable ({_state['blas_why']})"


def _ffi_product(target: str, a: jax.Array, b: jax.Array, trans_a: bool, trans_b: bool) -> jax.Array:
    """op(a) @ op(b) by one of the kernels' FFI targets (both take the operands untransposed, with the flags)."""
    m = a.shape[-1] if trans_a else a.shape[-2]
    n = b.shape[-2] if trans_b else b.shape[-1]
    call = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct((m, n), jnp.float32), vmap_method="expand_dims")
    return call(a, b, trans_a=np.int32(trans_a), trans_b=np.int32(trans_b))


def _product(a: jax.Array, b: jax.Array, trans_a: bool = False, trans_b: bool = False) -> jax.Array:
    """bf16(op(a)) @ bf16(op(b)) in float32, op = transpose where asked; op(a): (M, K), op(b): (K, N).

    The AMX kernel transposes while packing, so no transposed copy is made in XLA first."""
    if jax.default_backend() == "cpu" and _load_amx():
        return _ffi_product(_TARGET, a, b, trans_a, trans_b)
    a, b = (a.T if trans_a else a), (b.T if trans_b else b)
    if jax.default_backend() == "cpu":  # no AMX here: XLA's dot on bfloat16-rounded operands
        return jnp.dot(a.astype(jnp.bfloat16).astype(jnp.float32), b.astype(jnp.bfloat16).astype(jnp.float32))
    _state["gpu"] = True
    return jnp.dot(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def _blas_product(a: jax.Array, b: jax.Array, trans_a: bool = False, trans_b: bool = False) -> jax.Array:
    """op(a) @ op(b) in float32 by the process's BLAS (on CPU; XLA's dot elsewhere), op = transpose where asked."""
    if jax.default_backend() != "cpu":
        return jnp.dot(a.T if trans_a else a, b.T if trans_b else b)
    if not _load_blas():
        raise GPDPError(f"matmul precision float32-blas cannot run here: {_state['blas_why']}; use float32")
    return _ffi_product(_BLAS_TARGET, a, b, trans_a, trans_b)


def _dense_matmul(product, name: str, what: str):
    """A matmul x: (..., K), w: (K, N) float32 -> (..., N) float32 whose forward product and both backward
    products (dx = g w^T, dw = x^T g) are `product`'s, and the `dot_general` that gives it to
    flax.linen.Dense (contracting lhs's last axis with rhs's first, no batch axes)."""

    @jax.custom_vjp
    def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
        lead = x.shape[:-1]
        y = product(x.reshape(-1, x.shape[-1]).astype(jnp.float32), w.astype(jnp.float32))
        return y.reshape(*lead, w.shape[-1])

    def fwd(x, w):
        return matmul(x, w), (x, w)

    def bwd(res, g):
        x, w = res
        x2, g2 = x.reshape(-1, x.shape[-1]).astype(jnp.float32), g.reshape(-1, g.shape[-1]).astype(jnp.float32)
        dx = product(g2, w.astype(jnp.float32), trans_b=True).reshape(x.shape).astype(x.dtype)
        dw = product(x2, g2, trans_a=True).astype(w.dtype)
        return dx, dw

    matmul.defvjp(fwd, bwd)
    matmul.__doc__ = f"x: (..., K), w: (K, N) float32 -> (..., N) float32, {what}."

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        (lc, rc), (lb, rb) = dimension_numbers
        if tuple(lc) != (lhs.ndim - 1,) or tuple(rc) != (0,) or lb or rb or rhs.ndim != 2:
            raise ValueError(f"{name}_dot_general supports Dense's contraction only, got {dimension_numbers}")
        return matmul(lhs, rhs)

    dot_general.__doc__ = f"A `dot_general` for flax.linen.Dense: {what}."
    return matmul, dot_general


bf16_matmul, bf16_dot_general = _dense_matmul(_product, "bf16", "from bfloat16-rounded operands")
blas_matmul, blas_dot_general = _dense_matmul(_blas_product, "blas",
                                              "every product (and its gradient's) through BLAS (float32-blas)")


def dot_general_for(precision: str):
    """The dot_general flax.linen.Dense should use for `precision` (None: flax's own, float32)."""
    resolved = resolve_precision(precision)
    if resolved == "float32":
        return None
    return blas_dot_general if resolved == "float32-blas" else bf16_dot_general
