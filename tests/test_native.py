"""The compiled kernels' matrix product (dynamics.native) under every routine set this process
loads (the private OpenBLAS, torch's MKL where this build exports it, the portable one: scipy's
BLAS); their choice; their tanh and exp; the buffer pool."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import DoubleIntegrator, native
from gamp_drake.dynamics.policy_rollout import rollout_compiled
from gamp_drake.policies import ProductOfPolicies
from gamp_drake.taskspaces.maps import FixedFrameMap, IdentityMap

ROUTINE_SETS = native.Routines.available()


@pytest.mark.parametrize("routines", ROUTINE_SETS.values(), ids=ROUTINE_SETS.keys())
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("trans_a", [False, True])
@pytest.mark.parametrize("trans_b", [False, True])
def test_gemm_matches_numpy(routines, dtype, trans_a, trans_b):
    rng = np.random.default_rng(0)
    M, N, K = 7, 5, 3
    a = rng.standard_normal((K, M) if trans_a else (M, K)).astype(dtype)
    b = rng.standard_normal((N, K) if trans_b else (K, N)).astype(dtype)
    c = rng.standard_normal((M, N)).astype(dtype)
    expected = (a.T if trans_a else a).astype(float) @ (b.T if trans_b else b).astype(float) + 0.5 * c
    native.gemm(routines.gemms, a, b, c, trans_a, trans_b, 0.5)
    assert np.abs(c - expected).max() <= (2e-6 if dtype == np.float32 else 1e-14) * np.abs(expected).max()


def test_gemm_refuses_what_it_cannot_multiply():
    address = native.ROUTINES.gemms
    a, c = np.ones((4, 3)), np.zeros((4, 5))
    with pytest.raises(ValueError, match="shapes"):
        native.gemm(address, a, np.ones((4, 5)), c, False, False, 0.0)  # inner dimensions 3 and 4
    with pytest.raises(ValueError, match="row-major"):
        native.gemm(address, np.ones((6, 4))[::2], np.ones((4, 5)), np.zeros((3, 5)), False, False, 0.0)
    untouched = c.copy()
    native.gemm(address, np.ones((4, 0)), np.ones((0, 5)), c, False, False, 1.0)  # an empty inner product
    assert np.array_equal(c, untouched)


def test_float32_tanh_is_within_five_ulp_odd_and_bounded():
    """The compiled rational approximation."""
    x = np.linspace(-12.0, 12.0, 400_001).astype(np.float32).reshape(1, -1)
    x[0, :6] = [0.0, 1e-30, -1e-8, 3e-4, 40.0, -1e4]
    y = x.copy()
    native.bias_tanh(y, np.zeros(x.shape[1], np.float32))
    exact = np.tanh(x.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    assert float(np.max(np.abs(y - exact) / ulp)) <= 5.0
    assert y[0, 0] == 0.0 and y[0, 2] < 0.0 and 0.0 < y[0, 3]
    assert np.all(np.abs(y) <= 1.0) and y[0, 4] == -y[0, 5] >= 1.0 - 5 * np.spacing(np.float32(0.5))


# An extended-precision reference where numpy's longdouble is one (x86's 80 bits, aarch64's 128);
# where it is float64 (MSVC, macOS arm64) the reference is numpy's own, itself within 1 ulp.
EXTENDED = np.finfo(np.longdouble).nmant >= 63
REFERENCE_ULP = 0.0 if EXTENDED else 1.0


def test_exp_in_place_is_within_one_ulp_with_its_limits():
    """Over the whole range, subnormal results included, and through every block boundary."""
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.uniform(-750.0, 712.0, 200_000), rng.uniform(-2.0, 2.0, 200_000),
                        30 * rng.standard_normal(1_001)])
    specials = np.array([0.0, -np.inf, np.inf, np.nan, 710.0, -750.0, -745.2, -745.1, 709.78, 709.79, 1e-300,
                         -1e-300, np.log(2.0), -708.4, 1.0])
    y = np.concatenate([x, specials])
    with np.errstate(over="ignore", under="ignore"):
        expected = np.exp(y.astype(np.longdouble))
        finite = np.isfinite(expected.astype(np.float64))
    native.exp_in_place(y.reshape(1, -1))
    ulp = np.spacing(expected[finite].astype(np.float64))
    assert float(np.max(np.abs(y[finite] - expected[finite]) / ulp)) <= 1.0 + REFERENCE_ULP
    tail = y[-len(specials):]
    assert tail[0] == 1.0 and tail[1] == 0.0 and tail[2] == np.inf and np.isnan(tail[3])
    assert tail[4] == np.inf and tail[5] == 0.0 and tail[6] == 0.0 and tail[7] == 5e-324 and tail[9] == np.inf
    assert tail[10] == tail[11] == 1.0 and abs(tail[-1] - np.e) <= np.spacing(np.e)
    strided = np.zeros((4, 6))[:, ::2]  # rows not packed
    native.exp_in_place(strided)
    assert np.array_equal(strided, np.ones((4, 3)))
    rows = 3 * rng.standard_normal((7, 600))  # row by row, two full blocks and a part in each
    expected = np.exp(rows)
    native.exp_in_place(rows)
    np.testing.assert_allclose(rows, expected, rtol=4.5e-16, atol=0)


def test_expm1_block_is_within_two_ulp_over_the_whole_range():
    """float64 tanh's expm1, on both sides of the reduction's k = 0 and up to its overflow."""
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-40.0, 709.7, 200), rng.standard_normal(56) * 10.0 ** rng.uniform(-300, 0, 56)])
    x[:4] = [709.78, -0.17, 0.17, -800.0]
    y = x.copy()
    native._expm1_block(y, np.empty((2, native.EXP_BLOCK), np.int64))
    exact = np.expm1(x.astype(np.longdouble))
    ulp = np.spacing(np.abs(exact).astype(np.float64))
    assert float(np.max(np.abs(y - exact) / ulp)) <= 2.0 + REFERENCE_ULP
    assert np.isfinite(y[0]) and y[3] == -1.0


@pytest.mark.parametrize("width", [150, 256, 600])  # within one block, one exactly, two and a part
def test_float64_tanh_with_bias_is_within_a_few_ulp_small_arguments_included(width):
    rng = np.random.default_rng(1)
    y = 4 * rng.standard_normal((64, width)) * 10.0 ** rng.uniform(-12, 0, (64, width))
    bias = np.zeros(width)
    bias[width // 2:] = rng.standard_normal(width - width // 2)
    y[0, :6] = [1e-300, -1e-12, 0.17, -0.18, 30.0, -30.0]  # the reduction's k = 0 on both sides of 0.1733
    exact = np.tanh((y + bias).astype(np.longdouble))
    native.bias_tanh(y, bias)
    ulp = np.spacing(np.abs(exact).astype(np.float64))
    assert float(np.max(np.abs(y - exact) / ulp)) <= 4.0 + REFERENCE_ULP
    assert y[0, 0] == 1e-300 and y[0, 4] == 1.0 == -y[0, 5]
    strided = np.full((3, 8), 0.25)[:, ::2]  # rows not packed
    native.bias_tanh(strided, np.zeros(4))
    np.testing.assert_allclose(strided, np.tanh(0.25), rtol=1e-15, atol=0)


def test_the_private_openblas_is_found_first_and_runs_one_thread():
    """OpenBLAS from the scipy-openblas32 wheel (a dependency) comes first, loaded once, and runs
    one thread whatever OPENBLAS_NUM_THREADS says."""
    assert "openblas" in ROUTINE_SETS and 0 not in ROUTINE_SETS["openblas"].gemms
    if not os.environ.get(native.BLAS_ENVIRONMENT):
        assert native.ROUTINES.provider.startswith("openblas-")
    library = native.OpenBLAS.load()
    assert native.OpenBLAS.load() is library
    assert library._lib.scipy_openblas_get_num_threads() == 1
    assert ROUTINE_SETS["scipy"].provider == "scipy" and 0 not in ROUTINE_SETS["scipy"].gemms


def _in_a_fresh_process(code, environment=(), drop=()):
    env = {key: value for key, value in os.environ.items() if key != native.BLAS_ENVIRONMENT and key not in drop}
    env.update(environment)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


PRINT_PROVIDER = ("import os; from gamp_drake.dynamics import native; "
                  "print(native.ROUTINES.provider, os.environ.get('OPENBLAS_NUM_THREADS'))")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts threads in /proc/self/task")
@pytest.mark.parametrize("threads", [None, "3"], ids=["OPENBLAS_NUM_THREADS unset", "OPENBLAS_NUM_THREADS=3"])
def test_loading_the_private_openblas_starts_no_thread_exports_nothing_and_restores_the_environment(threads):
    """Its symbols stay local (scipy's BLAS exports the same names and would bind to a global
    copy), it starts no thread pool whatever OPENBLAS_NUM_THREADS says, and that variable is as
    it was."""
    code = ("import ctypes, os\n"
            "from gamp_drake.dynamics import native\n"
            "assert native.ROUTINES.provider == 'scipy' and native.OpenBLAS._loaded is None\n"
            "before = len(os.listdir('/proc/self/task'))\n"
            "library = native.OpenBLAS.load()\n"
            "print(library is not None, len(os.listdir('/proc/self/task')) - before,\n"
            "      os.environ.get('OPENBLAS_NUM_THREADS'), hasattr(ctypes.CDLL(None), 'scipy_sgemm_'))")
    environment = {native.BLAS_ENVIRONMENT: "scipy", **({"OPENBLAS_NUM_THREADS": threads} if threads else {})}
    result = _in_a_fresh_process(code, environment, drop=("OPENBLAS_NUM_THREADS",))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["True", "0", str(threads), "False"]


def test_openblas_runs_the_kernels_openblas_coretype_names_and_the_choice_can_be_overridden():
    """OPENBLAS_CORETYPE is honoured (some machines set it because older builds fail on their CPU);
    GAMP_DRAKE_BLAS picks a provider, and a value outside the list is refused, naming the list."""
    result = _in_a_fresh_process(PRINT_PROVIDER, {"OPENBLAS_CORETYPE": "Nehalem", "OPENBLAS_NUM_THREADS": "3"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["openblas-Nehalem", "3"]
    result = _in_a_fresh_process(PRINT_PROVIDER, {native.BLAS_ENVIRONMENT: "scipy"})
    assert result.returncode == 0 and result.stdout.split()[0] == "scipy", result.stderr
    result = _in_a_fresh_process(PRINT_PROVIDER, {native.BLAS_ENVIRONMENT: " MKL "})
    if "mkl" in ROUTINE_SETS:
        assert result.returncode == 0 and result.stdout.split()[0] == "mkl", result.stderr
    else:
        assert result.returncode != 0 and "GAMP_DRAKE_BLAS=mkl: that BLAS did not load" in result.stderr
    result = _in_a_fresh_process(PRINT_PROVIDER, {native.BLAS_ENVIRONMENT: "atlas"})
    assert result.returncode != 0 and "GAMP_DRAKE_BLAS='atlas': expected one of openblas, mkl, scipy" in result.stderr


def test_without_the_wheel_the_next_provider_is_found_and_a_request_for_openblas_says_why_not():
    hide = "import sys; sys.modules['scipy_openblas32'] = None\n"  # as if the wheel were not installed
    result = _in_a_fresh_process(hide + PRINT_PROVIDER)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[0] == ("mkl" if "mkl" in ROUTINE_SETS else "scipy")
    result = _in_a_fresh_process(hide + PRINT_PROVIDER, {native.BLAS_ENVIRONMENT: "openblas"})
    assert result.returncode != 0
    assert "GAMP_DRAKE_BLAS=openblas: that BLAS did not load in this process (ImportError: scipy-openblas32 is not installed)" in result.stderr


def test_mkl_is_found_where_torch_exports_it():
    """torch's MKL when its library exports Fortran gemm (x86-64 wheels), else None."""
    import ctypes
    from pathlib import Path
    library = Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"
    exported = False
    if torch.backends.mkl.is_available() and library.is_file():
        lib = ctypes.CDLL(str(library))
        exported = all(hasattr(lib, name) for name in ("sgemm_", "dgemm_"))
    assert ("mkl" in ROUTINE_SETS) == exported


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_tanh_passes_nan_and_infinities_through(dtype):
    """A NaN weight must come out of the layers as NaN (the trainers reject the step on it)."""
    y = np.array([[np.nan, np.inf, -np.inf, 0.5]], dtype)
    native.bias_tanh(y, np.zeros(4, dtype))
    assert np.isnan(y[0, 0]) and y[0, 1] == pytest.approx(1.0, abs=1e-6) and y[0, 2] == pytest.approx(-1.0, abs=1e-6)
    assert y[0, 3] == pytest.approx(np.tanh(0.5), rel=1e-6)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_nan_hidden_weight_gives_non_finite_states(precision):
    torch.manual_seed(0)
    policy = ProductOfPolicies.with_mlp_experts([IdentityMap(2), IdentityMap(2)], 2, hidden=(8, 8))
    with torch.no_grad():
        policy.experts[1].body[2].weight[3, 4] = float("nan")  # the second hidden layer
    g = torch.Generator().manual_seed(1)
    X, U = rollout_compiled(policy, DoubleIntegrator(2, 0.05), np.zeros((4, 4)),
                            torch.randn(6, 4, 2, generator=g, dtype=torch.float64), torch.zeros(4, dtype=torch.float64),
                            torch.randn(6, 4, 2, generator=g, dtype=torch.float64), network_precision=precision)
    assert not torch.isfinite(X).all() and not torch.isfinite(U).all()


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_the_rollout_is_the_same_under_every_routine_set(monkeypatch, precision):
    """The compiled rollout's states and gradients do not depend on where gemm comes from (to
    rounding: the BLAS sum in different orders)."""
    torch.manual_seed(0)
    fixed = FixedFrameMap(np.array([[0.6, -0.8], [0.8, 0.6]]), np.array([0.3, -0.2]))
    policy = ProductOfPolicies.with_mlp_experts([IdentityMap(2), fixed], 2,
                                                hidden=(16, 16))
    dynamics = DoubleIntegrator(2, 0.05)
    g = torch.Generator().manual_seed(1)
    xi0 = torch.randn(5, 4, generator=g, dtype=torch.float64).numpy()
    eps = torch.randn(12, 5, 2, generator=g, dtype=torch.float64)
    eta = torch.randn(12, 5, 2, generator=g, dtype=torch.float64)
    sigma = torch.full((5,), 0.1, dtype=torch.float64)
    results = []
    for routines in ROUTINE_SETS.values():
        monkeypatch.setattr(native, "ROUTINES", routines)
        policy.zero_grad()
        X, U = rollout_compiled(policy, dynamics, xi0, eps, sigma, eta, network_precision=precision)
        ((X ** 2).sum() + U.sum()).backward()
        results.append((X.detach().clone(), torch.cat([p.grad.flatten() for p in policy.parameters()])))
    assert len(results) >= 2
    (X0, g0) = results[0]
    tolerance = 1e-5 if precision == "float32" else 1e-12
    for X1, g1 in results[1:]:
        assert float((X0 - X1).abs().max()) <= tolerance * float(X0.abs().max())
        assert float((g0 - g1).norm()) <= tolerance * float(g0.norm())
    assert float(g0.norm()) > 0


def test_buffer_pool_hands_out_an_array_once_until_it_is_given_back():
    import threading
    pool = native.BufferPool(keep=1)
    a = pool.take(1000, np.float32)
    b = pool.take(1000, np.float32)
    assert a.shape == (1000,) and a.dtype == np.float32 and not np.shares_memory(a, b)
    pool.give(a, b)  # keep=1: b is dropped
    again = pool.take(1000, np.float32)
    assert again is a and pool.take(1000, np.float32) is not b
    assert pool.take(1000, np.float64).dtype == np.float64  # sizes and dtypes are pooled apart
    pool.give(again)
    seen = []
    thread = threading.Thread(target=lambda: seen.append(pool.take(1000, np.float32)))
    thread.start()
    thread.join()
    assert seen[0] is not a and pool.take(1000, np.float32) is a  # per thread
