"""Matrix products and tanh for the compiled kernels, called by address from inside them.

A numba kernel that runs a whole rollout calls BLAS's gemm directly, with no Python between the
steps: through torch's own MKL where its CPU build exports it (x86-64 wheels do), else through
scipy's BLAS, which has the same Fortran interface. float64 tanh goes through MKL's VML where it
is exported, else through a compiled loop; float32 tanh is a compiled rational approximation
(within 5 ulp, vectorized). The addresses travel as integer arguments, not globals, so numba's
on-disk cache stays valid across processes.

`ROUTINES` holds what this process found; `Routines.portable()` is the fallback everywhere (the
tests run both).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

VML_HIGH_ACCURACY = 2  # VML's mode flag: within 1 ulp, as torch's tanh


@dataclass(frozen=True)
class Routines:
    """Addresses of the routines the kernels call: Fortran sgemm/dgemm, and float64 tanh
    (VML's vmdTanh; 0: the compiled loop). provider names where they came from."""

    sgemm: int
    dgemm: int
    tanh64: int
    provider: str

    def gemm(self, dtype) -> int:
        return self.sgemm if np.dtype(dtype) == np.float32 else self.dgemm

    @staticmethod
    def portable() -> "Routines":
        """scipy's BLAS and the compiled tanh: available wherever scipy is."""
        from scipy.linalg import cython_blas
        return Routines(_capsule_address(cython_blas.__pyx_capi__["sgemm"]),
                        _capsule_address(cython_blas.__pyx_capi__["dgemm"]), 0, "scipy")

    @staticmethod
    def find() -> "Routines":
        """torch's MKL when its library exports gemm and VML's tanh, else portable()."""
        import torch
        if torch.backends.mkl.is_available():
            for name in ("libtorch_cpu.so", "libtorch_cpu.dylib", "torch_cpu.dll"):
                path = Path(torch.__file__).parent / "lib" / name
                if not path.is_file():
                    continue
                try:
                    lib = ctypes.CDLL(str(path))
                    addresses = [ctypes.cast(getattr(lib, s), ctypes.c_void_p).value for s in ("sgemm_", "dgemm_", "vmdTanh")]
                except (OSError, AttributeError):
                    continue
                return Routines(*addresses, "mkl")
        return Routines.portable()


def _capsule_address(capsule) -> int:
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get_pointer(capsule, get_name(capsule))


ROUTINES = Routines.find()


@intrinsic
def _call_gemm(typingctx, address, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13):
    """Calls the Fortran gemm at address with its 13 arguments, integers taken as pointers."""
    args = (address, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13)
    if not all(isinstance(a, types.Integer) for a in args):
        return None

    def codegen(context, builder, sig, llargs):
        pointer = ir.IntType(8).as_pointer()
        function = builder.inttoptr(llargs[0], ir.FunctionType(ir.VoidType(), [pointer] * 13).as_pointer())
        builder.call(function, [builder.inttoptr(v, pointer) for v in llargs[1:]])
        return context.get_dummy_value()

    return types.void(*args), codegen


@intrinsic
def _call_vml(typingctx, address, n, source, target, mode):
    """VML's v?Tanh-style call at address: (int32 n, const T* a, T* r, int64 mode)."""
    signature = types.void(address, n, source, target, mode)

    def codegen(context, builder, sig, llargs):
        pointer = ir.IntType(8).as_pointer()
        function = builder.inttoptr(llargs[0], ir.FunctionType(
            ir.VoidType(), [ir.IntType(32), pointer, pointer, ir.IntType(64)]).as_pointer())
        builder.call(function, [builder.trunc(llargs[1], ir.IntType(32)) if llargs[1].type.width > 32 else llargs[1],
                                builder.inttoptr(llargs[2], pointer), builder.inttoptr(llargs[3], pointer),
                                builder.sext(llargs[4], ir.IntType(64)) if llargs[4].type.width < 64 else llargs[4]])
        return context.get_dummy_value()

    return signature, codegen


@numba.njit(cache=True)
def _is_rows(a):
    """Whether the 2-D array's rows are contiguous and packed (row-major, leading dimension = width)."""
    return a.size == 0 or (a.strides[1] == a.itemsize and (a.shape[0] <= 1 or a.strides[0] == a.shape[1] * a.itemsize))


@numba.njit(cache=True)
def gemm(address, a, b, c, trans_a, trans_b, beta):
    """c = op(a) op(b) + beta c for row-major 2-D arrays of one dtype, through the Fortran gemm at
    address (column-major: cᵀ = op(b)ᵀ op(a)ᵀ). op transposes where trans_*."""
    M, N = c.shape
    K = a.shape[0] if trans_a else a.shape[1]
    if (a.shape[1] if trans_a else a.shape[0]) != M or (b.shape[1] if trans_b else b.shape[0]) != K \
            or (b.shape[0] if trans_b else b.shape[1]) != N:
        raise ValueError("gemm: the shapes of op(a) op(b) do not match c")
    if not (_is_rows(a) and _is_rows(b) and _is_rows(c)):
        raise ValueError("gemm: expected row-major arrays with packed rows")
    if M == 0 or N == 0:
        return
    ints = np.empty(6, np.int32)  # m, n, k, lda, ldb, ldc of the column-major call
    ints[0], ints[1], ints[2] = N, M, K
    ints[3], ints[4], ints[5] = max(b.shape[1], 1), max(a.shape[1], 1), max(N, 1)
    scalars = np.empty(2, c.dtype)
    scalars[0], scalars[1] = 1.0, beta
    flags = np.empty(2, np.uint8)
    flags[0] = 84 if trans_b else 78  # 'T' / 'N'
    flags[1] = 84 if trans_a else 78
    i, s, f = ints.ctypes.data, scalars.ctypes.data, flags.ctypes.data
    w = scalars.itemsize
    _call_gemm(address, f, f + 1, i, i + 4, i + 8, s, b.ctypes.data, i + 12, a.ctypes.data, i + 16, s + w,
                   c.ctypes.data, i + 20)


@numba.njit(cache=True, fastmath=True, inline="always", error_model="numpy")
def tanh64(v):
    """tanh through one exp (exact to rounding in absolute terms): numba's np.tanh is ~4× slower."""
    e = np.exp(-2.0 * abs(v))
    t = (1.0 - e) / (1.0 + e)
    return t if v >= 0.0 else -t


@numba.njit(cache=True, fastmath=True, inline="always", error_model="numpy")
def tanh32(v):
    """float32 tanh as a rational function of odd degree 13 over even degree 6 (Eigen's), within
    5 ulp, |tanh| ≤ 1; the input is clamped to |v| ≤ 7.9, where tanh is 1 to float32's rounding.
    Vectorizes, unlike exp."""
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


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def _bias_tanh32(y, b):
    N, M = y.shape
    for i in range(N):
        for j in range(M):
            y[i, j] = tanh32(y[i, j] + b[j])


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def _bias_tanh64(y, b):
    N, M = y.shape
    for i in range(N):
        for j in range(M):
            y[i, j] = tanh64(y[i, j] + b[j])


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def _add_bias(y, b):
    N, M = y.shape
    for i in range(N):
        for j in range(M):
            y[i, j] += b[j]


@numba.njit(cache=True)
def bias_tanh(tanh64_address, y, b):
    """y = tanh(y + b) in place, for a row-major (N, M) array y and a bias b (M,): float32 by the
    rational approximation, float64 through VML at tanh64_address (0: the compiled loop)."""
    if y.itemsize == 4:
        _bias_tanh32(y, b)
    elif tanh64_address != 0 and _is_rows(y) and y.size > 0:
        _add_bias(y, b)
        _call_vml(tanh64_address, np.int32(y.size), y.ctypes.data, y.ctypes.data, np.int64(VML_HIGH_ACCURACY))
    else:
        _bias_tanh64(y, b)
