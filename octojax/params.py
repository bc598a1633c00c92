"""Parameter classes at the jit boundary.

The stages' parameter classes (``BackboneParams``, ``ReconstructionParams``, …) are equinox
Modules: fields that set shapes, loop counts or Python branches are ``static``; the others are
plain Python floats, which ``eqx.filter_jit`` would also hold static — a new value (a
parameter sweep, a config edit) would then compile the kernel again. :func:`traced_floats`
turns them into weakly typed scalars first (same dtype promotion as the Python floats), so
they are traced and a new value reuses the compiled kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_int(value) -> bool:
    """A whole number given as one (Python or numpy integer; not a bool, not a float) — for
    the parameter classes' checks."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def traced_floats(params):
    """``params`` with every Python-float leaf as a weakly typed JAX scalar (static fields
    are not leaves and stay as they are; arrays — e.g. under ``vmap`` — pass unchanged)."""
    return jax.tree.map(lambda v: jnp.asarray(v) if isinstance(v, float) else v, params)
