"""Value quantisers of map payloads: float16 of (theta - theta0), and the lattice theta0 + step * integer code.

Both ends apply exactly these functions (numpy float32/float64 arithmetic, round half to even), so a receiver's
replica is bit for bit what the sender computed. Error bounds: docs/wire-format.md, "Reconstruction".
"""

from __future__ import annotations

import numpy as np

from transport.codec.config import MAX_LATTICE_CODE


def dequantize_fp16(theta0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """theta0 + h in float32, and exactly theta0 where h == 0 (the rule both ends apply)."""
    q = theta0 + h.astype(np.float32)
    np.copyto(q, theta0, where=h == 0)
    return q


def lattice_codes(theta0: np.ndarray, theta: np.ndarray, step: np.float32) -> np.ndarray | None:
    """Nearest lattice codes rint(float32(theta - theta0) * float32(1 / step)), int32 [K], in float32 (the
    bound in wire-format.md allows for its rounding); None when some |code| > MAX_LATTICE_CODE or is NaN (that
    version goes as exact float32)."""
    with np.errstate(over="ignore", invalid="ignore"):
        r = np.rint((theta - theta0) * np.float32(1.0 / float(step)))  # float32 [K]
    if r.size and not float(np.abs(r).max()) <= MAX_LATTICE_CODE:
        return None
    return r.astype(np.int32)


def lattice_values(theta0: np.ndarray, codes: np.ndarray, step: np.float32) -> np.ndarray:
    """float32(theta0 + float32(float32(code) * step)), exactly theta0 where code == 0 (both ends' rule)."""
    q = theta0 + codes.astype(np.float32) * step  # float32 throughout (step is a float32 scalar)
    np.copyto(q, theta0, where=codes == 0)
    return q


def lattice_recover(theta0: np.ndarray, q: np.ndarray, step: np.float32) -> np.ndarray:
    """The code of each float32 value ``q`` (int64 [K]): rint((q - theta0) / step) in float64, clipped to
    +-MAX_LATTICE_CODE. Inverts :func:`lattice_values` exactly (wire-format.md); both ends apply it to the
    same base bits, so a delta is exact even against a base that is not on the lattice."""
    r = np.rint((q.astype(np.float64) - theta0) / np.float64(step))
    return np.clip(r, -MAX_LATTICE_CODE, MAX_LATTICE_CODE, out=r).astype(np.int64)


def counter_codes(counters: np.ndarray, step: int) -> np.ndarray:
    """Nearest counter-lattice codes floor((u + step // 2) / step) of int32 counters, int32 [K], clipped to
    +-MAX // step (MAX = 2**31 - 1, so code * step is an int32 and code differences fit an int32). A power-of-two
    step shifts in int32: u >> k plus the carry of (u mod step) + step // 2, the same codes at half the passes."""
    lim = (2**31 - 1) // step
    u = counters.astype(np.int32, copy=False)
    if step & (step - 1) == 0:
        k = step.bit_length() - 1
        codes = u >> k
        codes += ((u & np.int32(step - 1)) + np.int32(step // 2)) >> k
    else:
        codes = ((u.astype(np.int64) + step // 2) // step).astype(np.int32)
    np.minimum(codes, lim, out=codes)
    return np.maximum(codes, -lim, out=codes)


def counter_values(codes: np.ndarray, step: int) -> np.ndarray:
    """int32 [K] counters ``code * step`` of codes within :func:`counter_codes`' range (where the product is an
    int32: one pass, no int64 temporary)."""
    return np.multiply(codes, np.int32(step), dtype=np.int32, casting="unsafe")
