"""Skeletal points → minimally connected strokes (paper §3.2.2, preprocessing steps 1–2).

:func:`thin` reduces each group of adjacent points to a one-pixel-wide, 8-connected stroke
(Guo & Hall 1989, algorithm A1, the rule ``skimage.morphology.thin`` implements; equal to it,
tested). :func:`prune` cuts branches shorter than a length at junctions and removes strokes
shorter than twice it (peeled from both ends; the classic prune: peel end points, then regrow
the surviving ends inside the original strokes; Gonzalez & Woods, *Digital Image Processing*,
§9.5.8). Both are JAX kernels on one (H, W) bool image, jit- and vmap-compatible.

References: Z. Guo, R. W. Hall, "Parallel thinning with two-subiteration algorithms",
Comm. ACM 32(3):359–373, 1989, doi:10.1145/62065.62074.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool

# Neighbour offsets (dy, dx) in the order E, NE, N, NW, W, SW, S, SE (counter-clockwise).
_RING = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))


def _neighbours(image):
    """The eight neighbours of every pixel, zero beyond the border: list of 8 (H, W) bool."""
    p = jnp.pad(image, 1)
    H, W = image.shape
    return [p[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] for dy, dx in _RING]


def _count(image):
    """Number of set 8-neighbours per pixel, (H, W) int32."""
    return sum(n.astype(jnp.int32) for n in _neighbours(image))


def _end_points(image):
    """Stroke ends: pixels whose set neighbours form one run of at most three around them
    (an isolated pixel, a line's last pixel, or a one-pixel bump beside a line)."""
    b = _neighbours(image)
    runs = sum((~b[i] & b[(i + 1) % 8]).astype(jnp.int32) for i in range(8))
    return image & (runs <= 1) & (_count(image) <= 3)


def _guo_hall_removable(image, first: bool):
    """Pixels Guo–Hall A1 deletes in one subiteration (``first`` or the second)."""
    b = _neighbours(image)
    crossings = sum(
        (~b[i] & (b[i + 1] | b[(i + 2) % 8])).astype(jnp.int32) for i in (0, 2, 4, 6)
    )
    n1 = sum((b[k] | b[k - 1]).astype(jnp.int32) for k in (1, 3, 5, 7))
    n2 = sum((b[k] | b[(k + 1) % 8]).astype(jnp.int32) for k in (1, 3, 5, 7))
    n = jnp.minimum(n1, n2)
    if first:
        side = (b[1] | b[2] | ~b[7]) & b[0]
    else:
        side = (b[5] | b[6] | ~b[3]) & b[4]
    return image & (crossings == 1) & (n >= 2) & (n <= 3) & ~side


@jax.jit
def thin(points: Bool[Array, "H W"]) -> Bool[Array, "H W"]:
    """Thin (H, W) bool points to one-pixel-wide 8-connected strokes, keeping topology.

    Iterates the two Guo–Hall subiterations until nothing changes (``lax.while_loop``).
    """
    points = jnp.asarray(points, bool)

    def step(state):
        image, _ = state
        new = image & ~_guo_hall_removable(image, True)
        new = new & ~_guo_hall_removable(new, False)
        return new, jnp.any(new != image)

    image, _ = lax.while_loop(lambda s: s[1], step, (points, jnp.array(True)))
    return image


def _dilate(image):
    out = image
    for n in _neighbours(image):
        out = out | n
    return out


@jax.jit
def prune(strokes: Bool[Array, "H W"], length: int = 8) -> Bool[Array, "H W"]:
    """Cut branches shorter than ``length`` pixels off (H, W) bool one-pixel strokes.

    ``length`` rounds peel the end points (``_end_points``), recording the round that removed
    each pixel: every branch shorter than ``length`` vanishes, and so does every whole stroke
    shorter than ``2 · length`` (it is peeled from both ends). The ends of longer strokes then
    grow back along the peeled pixels in reverse round order (round ``length`` next to the
    survivors, then ``length − 1`` next to those, …), so long strokes keep their full length
    and a short branch near an end stays cut.
    A closed loop has no end point and is kept.
    """
    strokes = jnp.asarray(strokes, bool)

    def peel(k, state):
        image, rounds = state
        removed = _end_points(image)
        return image & ~removed, jnp.where(removed, k + 1, rounds)

    survivors, rounds = lax.fori_loop(0, length, peel,
                                      (strokes, jnp.zeros(strokes.shape, jnp.int32)))

    def regrow(i, state):
        front, kept = state
        front = (rounds == length - i) & _dilate(front)
        return front, kept | front

    _, kept = lax.fori_loop(0, length, regrow, (survivors, survivors))
    return kept


@jax.jit
def junction_points(strokes: Bool[Array, "H W"]) -> Bool[Array, "H W"]:
    """Stroke pixels with three or more 8-neighbours: where strokes branch or touch."""
    strokes = jnp.asarray(strokes, bool)
    return strokes & (_count(strokes) >= 3)


@jax.jit
def euler_number(mask: Bool[Array, "H W"]) -> Array:
    """Euler number of a (H, W) bool mask, 8-connected foreground: components − holes.

    Gray's bit-quad count over 2×2 windows, ``(n1 − n3 − 2 n_diagonal) / 4`` (Gray 1971,
    IEEE Trans. Computers C-20:551, doi:10.1109/T-C.1971.223289).
    """
    p = jnp.pad(jnp.asarray(mask, bool), 1).astype(jnp.int32)
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    n = a + b + c + d
    diagonal = (n == 2) & (a == d)
    return (jnp.sum(n == 1) - jnp.sum(n == 3) - 2 * jnp.sum(diagonal)) // 4
