"""The arithmetic nsr's bounds assume, checked in the process that computes them.

Every outward-rounding bound of the certifier (the spec's "Rounding") assumes IEEE float64 in
round-to-nearest with gradual underflow. A process can lose either without nsr asking: a library built
with -ffast-math sets flush-to-zero (FTZ) and denormals-are-zero (DAZ) when it is loaded,
``torch.set_flush_denormal(True)`` sets both, and ``fesetround`` (libm, reachable through ctypes) changes
the rounding direction. Under FTZ a negative margin of subnormal size becomes -0.0, which passes
``>= 0``; under a directed rounding a multiply-add bound can round inward. So the environment is tested
by arithmetic whose correct results are known exactly (elementwise in the calling thread, and through a
matrix product that a threaded BLAS runs on its own threads too), at the start of a run, after C1, before
onnxruntime's first session (which clears FTZ/DAZ in its thread), after C2 and C3, and after every C3
block in whichever process computed it; a run whose process fails the test stops with an internal error
(exit 4), never with a verdict. The matrix product costs about a millisecond, so blocks test their own
thread only; it runs at the run's stages and where a worker builds its problem (BLAS threads keep the
mode they were started with, and the product itself starts them where they are started lazily).
"""

from __future__ import annotations

import numpy as np


class ArithmeticEnvironmentError(RuntimeError):
    """This process does not compute float64 as nsr's bounds assume (its rounding or underflow mode)."""


def _bits_are(values: np.ndarray, expected: float) -> bool:
    """Every element of ``values`` is ``expected`` bit for bit (compared as integers: under DAZ a float
    comparison reads a subnormal as zero, so ``0.0 == 2^-1023`` would hold)."""
    return bool(np.all(values.view(np.uint64) == np.array([expected]).view(np.uint64)[0]))


def _matmul_probe() -> np.ndarray:
    """A matrix product whose exact entries are known, large enough that a threaded BLAS splits it over its
    threads (which keep the rounding and underflow modes they were started with, whatever this thread's):
    rows of four kinds, each with one rounding event at most, in any summation order and with or without
    fused multiply-adds, against a column of ones. Entries exactly: 1 (a tie, 1 + 2^-53: upward rounding
    moves it), -1 (downward), 1 + 2^-52 (from 1 + 0.75 2^-52: toward zero or downward moves it) and
    64 * 2^-1060 = 2^-1054 (subnormal operands and partial sums: FTZ or DAZ zero it)."""
    rows, k, cols = 256, 64, 256  # 4.2 M multiply-adds, over OpenBLAS's threading threshold (65536 * 4)
    a = np.zeros((rows, k))
    a[0::4, :2] = (1.0, 2.0**-53)
    a[1::4, :2] = (-1.0, -(2.0**-53))
    a[2::4, :2] = (1.0, 0.75 * 2.0**-52)
    a[3::4, :] = 2.0**-1060
    return a @ np.ones((k, cols))


MATMUL_EXPECTED = (1.0, -1.0, 1.0 + 2.0**-52, 2.0**-1054)


def _probes(blas: bool = True) -> list[str]:
    """What is wrong with this process's float64 arithmetic, as tested by numpy's elementwise loops in
    this thread and (``blas``) by a matrix product (BLAS, perhaps on threads of its own: about a
    millisecond); empty when nothing is."""
    n = 64
    wrong = []
    one = np.ones(n)
    half_ulp = np.full(n, 2.0**-53)  # 1 + 2^-53 is a tie: to nearest (even) gives 1, upward 1 + 2^-52
    three_quarters = np.full(n, 0.75 * 2.0**-52)  # to nearest gives 1 + 2^-52; toward zero or downward 1
    if not (_bits_are(one + half_ulp, 1.0) and _bits_are(-one - half_ulp, -1.0)):
        wrong.append("rounding is directed (upward or downward), not to nearest")
    elif not (_bits_are(one + three_quarters, 1.0 + 2.0**-52) and _bits_are(-one - three_quarters, -1.0 - 2.0**-52)):
        wrong.append("rounding is toward zero, not to nearest")
    if not _bits_are(np.full(n, 2.0**-1022) * np.full(n, 0.5), 2.0**-1023):
        wrong.append("subnormal results are flushed to zero (FTZ)")
    if not _bits_are(np.full(n, 2.0**-1074) * np.full(n, 2.0**60), 2.0**-1014):
        wrong.append("subnormal operands are read as zero (DAZ)")
    product = _matmul_probe() if blas else None
    if product is not None and not all(_bits_are(product[i::4], want) for i, want in enumerate(MATMUL_EXPECTED)):
        wrong.append(
            "a matrix product (BLAS, on its own threads perhaps) does not round to nearest with gradual underflow"
        )
    return wrong


def require_ieee(when: str, blas: bool = True) -> None:
    """Raise ``ArithmeticEnvironmentError`` unless this process's float64 arithmetic rounds to nearest
    with gradual underflow; ``when`` says at which point of the run it was tested. ``blas=False`` tests
    this thread only (after every block: BLAS's threads keep the mode they were started with, so they are
    tested where a process starts computing and at the run's stages)."""
    wrong = _probes(blas)
    if wrong:
        raise ArithmeticEnvironmentError(
            f"{when}: this process's float64 arithmetic is not what nsr's bounds assume (IEEE round-to-nearest "
            f"with gradual underflow): {'; '.join(wrong)}. Something in the process changed it (a library built "
            "with -ffast-math, torch.set_flush_denormal, fesetround; perhaps imported by the case): no verdict"
        )
