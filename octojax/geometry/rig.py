"""A calibrated multi-camera rig: V cameras in calibration order, with names and image sizes."""

from __future__ import annotations

import math
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from octojax.errors import InputError
from octojax.geometry.camera import Camera, check_projection


def _image_size(size) -> tuple[int, int] | None:
    """None, or (width, height) as two positive integers (integral floats accepted)."""
    if size is None:
        return None
    vals = tuple(size) if np.ndim(size) == 1 else ()
    if len(vals) != 2 or not all(
        isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
        and v == int(v) and v > 0 for v in vals
    ):
        raise InputError(
            "Rig `image_sizes`: each must be None (unknown) or (width, height) in pixels, two"
            f" positive integers; got {size!r}."
        )
    return int(vals[0]), int(vals[1])


class Rig(eqx.Module):
    """V cameras as one batched :class:`Camera` (every field has a leading axis V).

    ``names``, ``image_sizes`` ((width, height) in pixels, or None when unknown) and ``units``
    (the world unit of the translations and of every 3D point, e.g. "mm"; None when the
    calibration does not say) are static. Camera order is the calibration order and is never
    re-sorted.
    """

    cameras: Camera
    names: tuple[str, ...] = eqx.field(static=True)
    image_sizes: tuple[tuple[int, int] | None, ...] = eqx.field(static=True)
    units: str | None = eqx.field(static=True)

    def __init__(self, cameras: Camera, names=None, image_sizes=None, units=None):
        V = int(np.shape(cameras.focal)[0]) if np.ndim(cameras.focal) == 2 else -1
        if V < 1:
            raise InputError(
                "`cameras` must be a batched Camera with a leading axis V (use Rig.from_cameras"
                f" for a list); got focal of shape {np.shape(cameras.focal)}."
            )
        names = tuple(f"cam{i}" for i in range(V)) if names is None else tuple(map(str, names))
        sizes = (None,) * V if image_sizes is None else tuple(map(_image_size, image_sizes))
        if len(names) != V or len(sizes) != V:
            raise InputError(
                f"Rig has {V} cameras but {len(names)} names and {len(sizes)} image sizes."
            )
        if len(set(names)) != V:
            raise InputError(f"Rig camera names must be unique; got {names}.")
        if units is not None and (not isinstance(units, str) or not units.strip()):
            raise InputError(f"Rig `units` must be None (unknown) or a unit such as \"mm\"; got "
                             f"{units!r}.")
        self.cameras, self.names, self.image_sizes = cameras, names, sizes
        self.units = None if units is None else units.strip()

    @classmethod
    def from_cameras(cls, cameras, names=None, image_sizes=None, units=None) -> Rig:
        """Stack a sequence of single cameras."""
        cameras = list(cameras)
        if not cameras:
            raise InputError("`cameras` is empty; a rig needs at least one camera.")
        return cls(jax.tree.map(lambda *xs: jnp.stack(xs), *cameras), names, image_sizes, units)

    @classmethod
    def from_projections(cls, P: Float[Array, "V 3 4"], names=None, image_sizes=None,
                         units=None) -> Rig:
        """From projection matrices (V, 3, 4); distortion zero."""
        if np.ndim(P) != 3 or np.shape(P)[1:] != (3, 4):
            raise InputError(f"`P` must have shape (V, 3, 4); got {np.shape(P)}.")
        check_projection("P", P)
        return cls(jax.vmap(Camera.from_projection)(jnp.asarray(P)), names, image_sizes, units)

    def replace(self, cameras: Camera | None = None, **static) -> Rig:
        """This rig with other cameras and/or static fields (names, image_sizes, units)."""
        fields = {"names": self.names, "image_sizes": self.image_sizes, "units": self.units}
        unknown = set(static) - set(fields)
        if unknown:
            raise InputError(f"Rig.replace: unknown field(s) {sorted(unknown)}; give cameras, "
                             "names, image_sizes or units.")
        fields.update(static)
        return Rig(self.cameras if cameras is None else cameras, **fields)

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> Camera:
        return jax.tree.map(lambda x: x[i], self.cameras)

    @property
    def P(self) -> Float[Array, "V 3 4"]:
        """Pinhole projection matrices (V, 3, 4)."""
        return self.cameras.P

    @eqx.filter_jit
    def project(self, points_world: Float[Array, "... 3"]) -> Float[Array, "... V 2"]:
        """World points (..., 3) → distorted pixels in every view (..., V, 2)."""
        out = jax.vmap(lambda c: c.project(points_world))(self.cameras)  # (V, ..., 2)
        return jnp.moveaxis(out, 0, -2)

    @eqx.filter_jit
    def undistort_points(self, points_image: Float[Array, "... V 2"]) -> Float[Array, "... V 2"]:
        """Distorted pixels per view (..., V, 2) → ideal pinhole pixels (..., V, 2)."""
        x = jnp.moveaxis(jnp.asarray(points_image), -2, 0)
        return jnp.moveaxis(jax.vmap(lambda c, p: c.undistort_points(p))(self.cameras, x), 0, -2)
