"""Matrix products (BLAS's, called by address from inside the compiled kernels), tanh and exp for
the kernels, and the pool of their scratch buffers.

A numba kernel that runs a whole rollout calls BLAS's gemm directly, with no Python between the
steps, through the first of these that loads (Routines.find): a private OpenBLAS (the
scipy-openblas32 wheel's library) in one thread, torch's own MKL where its CPU build exports it
(x86-64 wheels do), scipy's BLAS; all have the Fortran interface. tanh (float32: a rational
approximation within 5 ulp; float64: through expm1) and float64 exp (within 1 ulp) are compiled
loops that vectorize. The addresses travel as integer arguments, not globals, so numba's on-disk
cache stays valid across processes.

`ROUTINES` holds what this process found; `Routines.portable()` is the fallback everywhere (the
tests run every set that loads).
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

# Reassociation and reciprocals (the loops vectorize), but not fastmath's no-NaN/no-inf assumptions:
# a NaN weight must come out of the layers as NaN, for the trainers to reject the step.
FINITE_SAFE = {"nsz", "contract", "reassoc", "arcp"}


@dataclass(frozen=True)
class Routines:
    """Addresses of the Fortran sgemm and dgemm the kernels call; provider names where they came
    from. tanh and exp are compiled loops that vectorize: in one thread they ran 2.2–13× faster
    than MKL's VML on this project's AVX-512 machine (docs/design.md)."""

    sgemm: int
    dgemm: int
    provider: str

    @property
    def gemms(self) -> tuple[int, int]:
        """(sgemm, dgemm): what gemm takes, choosing by its arrays' dtype."""
        return self.sgemm, self.dgemm

    @staticmethod
    def portable() -> "Routines":
        """scipy's BLAS: available wherever scipy is."""
        from scipy.linalg import cython_blas
        return Routines(_capsule_address(cython_blas.__pyx_capi__["sgemm"]),
                        _capsule_address(cython_blas.__pyx_capi__["dgemm"]), "scipy")

    @staticmethod
    def mkl() -> "Routines | None":
        """torch's own MKL where its library exports Fortran gemm (x86-64 CPU wheels), else None."""
        import torch
        if not torch.backends.mkl.is_available():
            return None
        for name in ("libtorch_cpu.so", "libtorch_cpu.dylib", "torch_cpu.dll"):
            path = Path(torch.__file__).parent / "lib" / name
            if not path.is_file():
                continue
            try:
                lib = ctypes.CDLL(str(path))
                gemms = [ctypes.cast(getattr(lib, symbol), ctypes.c_void_p).value for symbol in ("sgemm_", "dgemm_")]
            except (OSError, AttributeError):
                continue
            return Routines(*gemms, "mkl")
        return None

    @staticmethod
    def openblas() -> "Routines | None":
        """OpenBLAS from the scipy-openblas32 wheel (OpenBLAS.load()), else None where it is not
        installed or does not load."""
        library = OpenBLAS.load()
        if library is None:
            return None
        return Routines(library.address("sgemm_"), library.address("dgemm_"), f"openblas-{library.core}")

    @staticmethod
    def available() -> "dict[str, Routines]":
        """Every provider that loads in this process, by its BLAS_ENVIRONMENT name, in find()'s order."""
        return {name: routines for name, routines in ((name, _LOADERS[name]()) for name in BLAS_PROVIDERS)
                if routines is not None}

    @staticmethod
    def find() -> "Routines":
        """The provider BLAS_ENVIRONMENT names, else the first of OpenBLAS, torch's MKL and
        portable() that loads. OpenBLAS comes first: it ran the kernels' square products faster
        than MKL in one thread, with its AVX2 kernels and, twice as fast, with its AVX-512 ones
        (docs/design.md, "The kernels' BLAS")."""
        choice = os.environ.get(BLAS_ENVIRONMENT, "").strip().lower()
        if choice not in ("",) + BLAS_PROVIDERS:
            raise ValueError(f"{BLAS_ENVIRONMENT}={os.environ[BLAS_ENVIRONMENT]!r}: expected one of "
                             f"{', '.join(BLAS_PROVIDERS)} (or unset: the first that loads)")
        for name in (choice,) if choice else BLAS_PROVIDERS:
            routines = _LOADERS[name]()
            if routines is not None:
                return routines
        reason = f" ({OpenBLAS.failure})" if choice == "openblas" and OpenBLAS.failure else ""
        raise RuntimeError(f"{BLAS_ENVIRONMENT}={choice}: that BLAS did not load in this process{reason}")


BLAS_ENVIRONMENT = "GAMP_DRAKE_BLAS"
BLAS_PROVIDERS = ("openblas", "mkl", "scipy")
_LOADERS = {"openblas": Routines.openblas, "mkl": Routines.mkl, "scipy": Routines.portable}


class OpenBLAS:
    """This process's private copy of OpenBLAS (the scipy-openblas32 wheel's library), loaded once
    by path with its symbols kept local: importing the wheel's package would load it into the
    global namespace, where scipy's own BLAS, which exports the same names, would bind to it.
    numpy's and scipy's OpenBLAS and their settings stay untouched. One thread, and no pool
    started: the kernels' products are small, and a pool would contend with torch's and with the
    project's worker processes for the cores. Its kernels are the ones its runtime detection
    picks, or OPENBLAS_CORETYPE names (core says which). Where something imported the wheel's
    package before, its library is already loaded and this is that copy: it then runs one
    thread for its other users too."""

    _lock = threading.Lock()
    _tried = False
    _loaded: "OpenBLAS | None" = None
    failure = ""  # why it did not load, for the error of a provider chosen by name

    def __init__(self, lib: ctypes.CDLL, core: str):
        self._lib, self.core = lib, core

    def address(self, fortran_name: str) -> int:
        return ctypes.cast(getattr(self._lib, "scipy_" + fortran_name), ctypes.c_void_p).value

    @classmethod
    def load(cls) -> "OpenBLAS | None":
        with cls._lock:
            if not cls._tried:
                cls._tried = True
                try:
                    cls._loaded = cls._load(cls._library_path())
                except (ImportError, ValueError, OSError, AttributeError) as error:
                    cls.failure = f"{type(error).__name__}: {error}"
            return cls._loaded

    @staticmethod
    def _library_path() -> Path:
        """The wheel's shared library, found without importing its package."""
        import importlib.util
        spec = importlib.util.find_spec("scipy_openblas32")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("scipy-openblas32 is not installed")
        folder = Path(list(spec.submodule_search_locations)[0]) / "lib"
        suffixes = (".dll",) if sys.platform == "win32" else (".so", ".dylib")
        found = sorted(path for path in folder.glob("*") if path.suffix in suffixes and
                       (sys.platform == "win32" or path.name.startswith("libscipy_openblas")))
        if not found:
            raise OSError(f"no OpenBLAS library in {folder}")
        return found[0]

    @staticmethod
    def _load(path: Path) -> "OpenBLAS":
        previous = os.environ.get("OPENBLAS_NUM_THREADS")
        os.environ["OPENBLAS_NUM_THREADS"] = "1"  # read once, as the library loads: no pool is started
        try:
            lib = ctypes.CDLL(str(path), mode=getattr(os, "RTLD_LOCAL", 0))
        finally:
            if previous is None:
                os.environ.pop("OPENBLAS_NUM_THREADS", None)
            else:
                os.environ["OPENBLAS_NUM_THREADS"] = previous
        corename = lib.scipy_openblas_get_corename
        corename.restype = ctypes.c_char_p
        lib.scipy_openblas_set_num_threads(1)
        for symbol in ("scipy_sgemm_", "scipy_dgemm_"):
            getattr(lib, symbol)
        return OpenBLAS(lib, corename().decode())


def _capsule_address(capsule) -> int:
    """The function pointer in a Cython capsule (scipy's __pyx_capi__), through prototypes of our own."""
    get_name = ctypes.PYFUNCTYPE(ctypes.c_char_p, ctypes.py_object)(("PyCapsule_GetName", ctypes.pythonapi))
    get_pointer = ctypes.PYFUNCTYPE(ctypes.c_void_p, ctypes.py_object, ctypes.c_char_p)(
        ("PyCapsule_GetPointer", ctypes.pythonapi))
    return get_pointer(capsule, get_name(capsule))


ROUTINES = Routines.find()


def _by_reference(context, builder, value, from_type, to_type):
    """A stack slot holding value cast to to_type, as the i8* the Fortran interface takes."""
    slot = cgutils.alloca_once_value(builder, context.cast(builder, value, from_type, to_type))
    return builder.bitcast(slot, ir.IntType(8).as_pointer())


def _data_pointer(context, builder, value, array_type):
    return builder.bitcast(context.make_array(array_type)(context, builder, value).data, ir.IntType(8).as_pointer())


@intrinsic
def _call_gemm(typingctx, address, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc):
    """The Fortran gemm at address on arrays a, b, c of one float dtype: the scalars are stored in
    stack slots of the call's frame (characters, int32 dimensions, alpha and beta in the dtype) and
    passed by pointer, the arrays by their data pointers (they stay referenced through the call)."""
    arrays = (a, b, c)
    if not (isinstance(address, types.Integer) and all(isinstance(x, types.Array) for x in arrays)
            and a.dtype == b.dtype == c.dtype and c.dtype in (types.float32, types.float64)):
        return None
    signature = types.void(address, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)

    def codegen(context, builder, sig, llargs):
        t = sig.args
        ref = lambda i, to: _by_reference(context, builder, llargs[i], t[i], to)
        data = lambda i: _data_pointer(context, builder, llargs[i], t[i])
        i32, char, dtype = types.int32, types.uint8, t[12].dtype
        values = [ref(1, char), ref(2, char), ref(3, i32), ref(4, i32), ref(5, i32), ref(6, dtype), data(7),
                  ref(8, i32), data(9), ref(10, i32), ref(11, dtype), data(12), ref(13, i32)]
        pointer = ir.IntType(8).as_pointer()
        function = builder.inttoptr(llargs[0], ir.FunctionType(ir.VoidType(), [pointer] * 13).as_pointer())
        builder.call(function, values)
        return context.get_dummy_value()

    return signature, codegen


@numba.njit(cache=True)
def _is_rows(a):
    """Whether the 2-D array's rows are contiguous and packed (row-major, leading dimension = width)."""
    return a.size == 0 or (a.strides[1] == a.itemsize and (a.shape[0] <= 1 or a.strides[0] == a.shape[1] * a.itemsize))


INT32_MAX = 2 ** 31 - 1


@numba.njit(cache=True)
def gemm(addresses, a, b, c, trans_a, trans_b, beta):
    """c = op(a) op(b) + beta c for row-major 2-D arrays of one dtype, through the Fortran gemm of
    that dtype, addresses = (sgemm, dgemm) (Routines.gemms; column-major: cᵀ = op(b)ᵀ op(a)ᵀ).
    op transposes where trans_*."""
    M, N = c.shape
    K = a.shape[0] if trans_a else a.shape[1]
    if (a.shape[1] if trans_a else a.shape[0]) != M or (b.shape[1] if trans_b else b.shape[0]) != K \
            or (b.shape[0] if trans_b else b.shape[1]) != N:
        raise ValueError("gemm: the shapes of op(a) op(b) do not match c")
    if not (_is_rows(a) and _is_rows(b) and _is_rows(c)):
        raise ValueError("gemm: expected row-major arrays with packed rows")
    if max(M, N, K, a.shape[1], b.shape[1]) > INT32_MAX:
        raise ValueError("gemm: a dimension exceeds BLAS's 32-bit integers")
    if M == 0 or N == 0:
        return
    address = addresses[0] if c.itemsize == 4 else addresses[1]
    _call_gemm(address, 84 if trans_b else 78, 84 if trans_a else 78, N, M, K, 1.0, b, max(b.shape[1], 1),
               a, max(a.shape[1], 1), beta, c, max(N, 1))  # 84, 78: 'T', 'N'


@numba.njit(cache=True, fastmath=FINITE_SAFE, inline="always", error_model="numpy")
def tanh64(v):
    """tanh through one exp (exact to rounding in absolute terms), for scalar loops: numba's
    np.tanh is ~4× slower. Rows of float64 layers go through bias_tanh, which vectorizes."""
    e = np.exp(-2.0 * abs(v))
    t = (1.0 - e) / (1.0 + e)
    return t if v >= 0.0 else -t


@numba.njit(cache=True, fastmath=FINITE_SAFE, inline="always", error_model="numpy")
def tanh32(v):
    """float32 tanh as a rational function of odd degree 13 over even degree 6 (Eigen's), within
    5 ulp, |tanh| ≤ 1, NaN to NaN; the input is clamped to |v| ≤ 7.9 (tanh there is 1 − 2.7e-7,
    within 5 ulp of 1). Vectorizes, unlike exp."""
    v = min(max(v, np.float32(-7.90531110763549805)), np.float32(7.90531110763549805))
    v2 = v * v
    p = v2 * np.float32(-2.76076847742355e-16) + np.float32(2.00018790482477e-13)
    p = v2 * p + np.float32(-8.60467152213735e-11)
    p = v2 * p + np.float32(5.12229709037114e-08)
    p = v2 * p + np.float32(1.48572235717979e-05)
    p = v2 * p + np.float32(6.37261928875436e-04)
    p = v2 * p + np.float32(4.89352455891786e-03)
    q = v2 * np.float32(1.19825839466702e-06) + np.float32(1.18534705686654e-04)
    q = v2 * q + np.float32(2.26843463243900e-03)
    q = v2 * q + np.float32(4.89352518554385e-03)
    return v * p / q


@numba.njit(cache=True, fastmath=FINITE_SAFE, error_model="numpy")
def _bias_tanh32(y, b):
    N, M = y.shape
    for i in range(N):
        for j in range(M):
            y[i, j] = tanh32(y[i, j] + b[j])


@numba.njit(cache=True)
def bias_tanh(y, b):
    """y = tanh(y + b) in place, for a row-major (N, M) array y and a bias b (M,): float32 through
    the rational approximation, float64 through the vectorized exp (_bias_tanh64)."""
    if y.itemsize == 4:
        _bias_tanh32(y, b)
    else:
        _bias_tanh64(y, b)


EXP_BLOCK = 256  # entries per pass of the exp blocks: their powers of two stay in L1


@numba.njit(cache=True, inline="always", error_model="numpy")
def _exp_reduced(x):
    """(p, r, k) with exp(x) = 2^k (1 + p r): x = k ln 2 + r (Cody–Waite, |r| ≤ ln 2 / 2) and p r
    the Taylor polynomial of degree 13 of expm1(r) (error < 5e-18). x is clamped to
    [−746, 710], where exp underflows to 0 and overflows to inf (comparisons that keep NaN);
    k ∈ [−1076, 1024] through int32 (AVX2 converts int32 in vectors too; int64 only AVX-512);
    NaN gives k = 0 (a NaN's integer conversion is undefined) and p = NaN. Inlined, it compiles
    under its callers' fastmath flags, which must not include reassoc: it would fold ln 2's two
    parts."""
    x = -746.0 if x < -746.0 else x
    x = 710.0 if x > 710.0 else x
    n = np.floor(x * 1.4426950408889634 + 0.5)
    r = (x - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10
    p = r * (1.0 / 6227020800.0) + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    k = np.int32(n) if n == n else np.int32(0)
    return p, r, k


@numba.njit(cache=True, inline="always")
def _store_power(powers, j, k):
    """2^k as two powers of two 2^⌊k/2⌋ 2^⌈k/2⌉ from their bits (each normal for k ≥ −1076, so
    that products down to the smallest subnormal round once)."""
    half = np.int64(k >> 1)
    powers[0, j] = (half + 1023) << 52
    powers[1, j] = (np.int64(k) - half + 1023) << 52


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")  # no reassoc (_exp_reduced)
def _exp_block(y, powers):
    """y = exp(y) in place for a 1-D y of at most powers.shape[1] entries (int64 (2, block)
    scratch), within 1 ulp (0.9 measured against x86's 80-bit exp), subnormal results included;
    NaN stays NaN, +inf and overflow give inf, −inf and underflow 0. Both loops vectorize:
    0.5 ns an entry on AVX-512 against 2.9 for numba's scalar np.exp."""
    n_entries = min(y.shape[0], powers.shape[1])
    for j in range(n_entries):
        p, r, k = _exp_reduced(y[j])
        y[j] = p * r + 1.0
        _store_power(powers, j, k)
    scales = powers.view(np.float64)
    for j in range(n_entries):
        y[j] = y[j] * scales[0, j] * scales[1, j]


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")  # no reassoc (_exp_reduced)
def _expm1_block(y, powers):
    """y = exp(y) − 1 in place, as _exp_block: accurate relative to the result near 0 too (where
    k = 0 it is p r itself, no 1 added and taken away)."""
    n_entries = min(y.shape[0], powers.shape[1])
    for j in range(n_entries):
        p, r, k = _exp_reduced(y[j])
        y[j] = p * r if k == 0 else p * r + 1.0
        _store_power(powers, j, k)
    scales = powers.view(np.float64)
    for j in range(n_entries):  # k = 0 exactly where both halves are 2^0
        if scales[0, j] != 1.0 or scales[1, j] != 1.0:
            y[j] = y[j] * scales[0, j] * scales[1, j] - 1.0  # in this order: 2^1024 alone overflows


@numba.njit(cache=True)
def exp_in_place(y):
    """y = exp(y) in place for a 2-D float64 array (_exp_block over each row, a block at a time:
    long rows vectorize best)."""
    powers = np.empty((2, EXP_BLOCK), np.int64)
    for i in range(y.shape[0]):
        row = y[i]
        for start in range(0, row.shape[0], EXP_BLOCK):
            _exp_block(row[start:start + EXP_BLOCK], powers)


@numba.njit(cache=True, fastmath=FINITE_SAFE, error_model="numpy")
def _shift_and_fold(v, b, m):
    """v += b, m = −2|v| (entry by entry: indices from 0 keep the loop free of negative-index
    checks, so it vectorizes)."""
    for j in range(v.shape[0]):
        x = v[j] + b[j]
        v[j] = x
        m[j] = -2.0 * abs(x)


@numba.njit(cache=True, fastmath=FINITE_SAFE, error_model="numpy")
def _tanh_from_expm1(v, m):
    """v = sign(v) · −m / (2 + m) = tanh(v), m = expm1(−2|v|) (NaN stays NaN; the sign of a zero
    is not kept)."""
    for j in range(v.shape[0]):
        t = -m[j] / (2.0 + m[j])
        x = v[j]
        v[j] = t if x >= 0.0 else (-t if x < 0.0 else x)


@numba.njit(cache=True)
def _bias_tanh64(y, b):
    """float64 y = tanh(y + b) row by row, a block at a time, through _expm1_block: within a few
    ulp, small arguments included; 2.2× MKL's VML vmdTanh in one thread."""
    powers = np.empty((2, EXP_BLOCK), np.int64)
    m = np.empty(EXP_BLOCK)
    for i in range(y.shape[0]):
        row = y[i]
        for start in range(0, row.shape[0], EXP_BLOCK):
            stop = min(start + EXP_BLOCK, row.shape[0])
            block, folded = row[start:stop], m[:stop - start]
            _shift_and_fold(block, b[start:stop], folded)
            _expm1_block(folded, powers)
            _tanh_from_expm1(block, folded)


class BufferPool:
    """Flat scratch arrays kept for reuse between calls of the kernels. A fresh multi-megabyte
    array costs a page fault per 4 KiB page when first written, and glibc hands such memory back
    to the system once freed, so a trainer allocating its rollout's layer outputs every step
    would pay for it every step. take() hands
    out an array that nobody else holds; give() returns it once its user is done with it (an
    array never given back is simply garbage-collected). Per thread, `keep` arrays per size."""

    def __init__(self, keep: int = 2):
        self.keep = keep
        self._local = threading.local()

    def _free(self) -> dict:
        if not hasattr(self._local, "free"):
            self._local.free = {}
        return self._local.free

    def take(self, size: int, dtype) -> np.ndarray:
        """An uninitialized 1-D array of `size` elements of dtype."""
        stack = self._free().get((int(size), np.dtype(dtype).str))
        return stack.pop() if stack else np.empty(int(size), dtype)

    def give(self, *arrays) -> None:
        """Return arrays from take() for later calls; the caller must hold no views of them."""
        free = self._free()
        for array in arrays:
            stack = free.setdefault((array.size, array.dtype.str), [])
            if len(stack) < self.keep:
                stack.append(array)


#: The pool of the rollouts' layer buffers.
SCRATCH = BufferPool()
