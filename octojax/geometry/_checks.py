"""Host-side input checks for the public geometry functions.

Shape checks always run (shapes are static, also under `jit`); value checks (finite, enough
points, degeneracy) run only on concrete arrays, since a traced value cannot be inspected.
"""

from __future__ import annotations

import jax
import numpy as np

from octojax.errors import InputError


def is_concrete(x) -> bool:
    """True when `x` holds values (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def check_trailing_shape(name: str, x, trailing: tuple[int, ...], min_ndim: int | None = None):
    """Require `x.shape[-len(trailing):] == trailing` (and ndim >= min_ndim)."""
    shape = np.shape(x)
    n = len(trailing)
    if len(shape) < max(n, min_ndim or 0) or tuple(shape[len(shape) - n :]) != trailing:
        want = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise InputError(f"`{name}` must have shape {want}; got shape {tuple(shape)}.")


def check_finite(name: str, x) -> None:
    """Raise if a concrete `x` holds NaN or inf."""
    if is_concrete(x):
        a = np.asarray(x)
        if not np.all(np.isfinite(a)):
            bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            raise InputError(
                f"`{name}` contains {bad} NaN/inf value(s); remove or mask them before calling."
            )
