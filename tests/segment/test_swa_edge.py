"""SWA segmentation on edge-case inputs a researcher could give: narrow float dtypes,
out-of-range voxel indices and labels, mistyped parameters — each a wrong result or a raw
numpy/scipy/Python error before its fix."""

import jax.numpy as jnp
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.segment import (
    SegmentationParams,
    SWAParams,
    build_pyramid,
    labels,
    level_labels,
    segment_video,
    segments,
    select_seeds,
    silhouettes,
    voxel_graph,
)


def _volume(T=2, H=8, W=12):
    """A bright block on a noisy background."""
    rng = np.random.default_rng(0)
    vol = np.full((T, H, W), 0.3)
    vol[:, 2:6, 3:9] = 0.8
    return np.clip(vol + rng.normal(scale=0.02, size=vol.shape), 0, 1)


def test_a_float16_volume_coarsens_as_float32():
    """Defect: a float16 volume gave a pyramid of no levels, silently (the seeds' tie-break
    hash, up to 2²⁴, overflows float16 to inf, so no round chose a seed and every voxel
    became one). Narrow floats are now coarsened in float32."""
    vol = _volume().astype(np.float16)
    pyr = build_pyramid(vol)
    ref = build_pyramid(vol.astype(np.float32))
    assert pyr.n_levels == ref.n_levels > 0
    assert [lv.n for lv in pyr.levels] == [lv.n for lv in ref.levels]
    # the finest graph alone, too: its seeds are a fraction of the voxels, not all
    g = voxel_graph(vol)
    assert g.weight.dtype == jnp.float32
    assert np.asarray(select_seeds(g)).mean() < 0.5


def test_a_bfloat16_volume_is_float_intensities():
    """Defect: a JAX bfloat16 volume was refused as not holding float intensities ("for
    8-bit frames, give volume / 255"): numpy does not count ml_dtypes' bfloat16 as a
    floating type."""
    vol = _volume()
    bf = jnp.asarray(vol, jnp.bfloat16)
    pyr = build_pyramid(bf)
    ref = build_pyramid(np.asarray(bf.astype(jnp.float32)))
    assert [lv.n for lv in pyr.levels] == [lv.n for lv in ref.levels] and pyr.n_levels > 0


def test_voxel_graph_refuses_integer_volumes():
    """Defect: ``voxel_graph`` of 8-bit frames silently truncated every coupling
    exp(−alpha |ΔI|) to the integer 0 (the couplings take the volume's dtype)."""
    with pytest.raises(InputError, match="float"):
        voxel_graph((_volume() * 255).astype(np.uint8))


@pytest.mark.parametrize("voxels, match", [
    ([0, 2 * 8 * 12], "outside"),
    ([-1], "outside"),
    (np.ones((2, 8, 12), bool), "flat indices"),
])
def test_level_labels_checks_the_voxels(voxels, match):
    """Defect: voxel indices past the volume raised scipy's bare ``IndexError: index (192)
    out of range``, a negative one silently wrapped to the last voxels, and a boolean mask
    was read as the indices 0 and 1. Now an InputError, when ``level_labels`` is called
    (not at the first level it yields)."""
    pyr = build_pyramid(_volume())
    with pytest.raises(InputError, match=match):
        level_labels(pyr, voxels)


def test_segments_checks_the_labels_it_is_given():
    """Defect: :func:`segments` with float labels (e.g. read back from a file) raised
    numpy's "Cannot cast array data from dtype('float64') to dtype('int64')", and labels of
    another (finer) level silently lost the segments past this level's count from every
    statistic."""
    pyr = build_pyramid(_volume())
    top = pyr.n_levels
    lab = labels(pyr, top)
    assert np.array_equal(segments(pyr, top, lab.astype(float)).size,
                          segments(pyr, top, lab).size)
    with pytest.raises(InputError, match="lab"):
        segments(pyr, top, labels(pyr, 1))
    with pytest.raises(InputError, match="lab"):
        segments(pyr, top, lab + 0.5)


@pytest.mark.parametrize("make", [
    lambda: SWAParams(alpha="10"),
    lambda: SWAParams(sparsify="no"),
    lambda: SegmentationParams(scale="0.5"),
])
def test_mistyped_parameters_name_the_field(make):
    """Defect: a string for a number (``SWAParams(alpha="10")``) raised Python's
    "'<' not supported between instances of 'int' and 'str'", and ``sparsify="no"`` was
    taken as True."""
    with pytest.raises(InputError, match="alpha|sparsify|scale"):
        make()


def test_a_window_that_does_not_coarsen_names_its_last_frame():
    """Defect: the error for a window that does not coarsen named its frames as [start,
    stop) read as a closed range: "frames 0–4" for the 4 frames 0–3 of a video."""
    checker = (np.indices((4, 6, 6)).sum(0) % 2).astype(float)  # every coupling ≈ 0
    params = SegmentationParams(scale=1.0, window=0, swa=SWAParams(alpha=1000.0))
    with pytest.raises(InputError, match="frames 0–3 do not coarsen"):
        segment_video(checker, [[1, 1, 0]], 1, params)


@pytest.mark.parametrize("call, match", [
    (lambda v: build_pyramid(v, SegmentationParams()), "SWAParams"),
    (lambda v: segment_video(v, [[3, 3, 0]], "auto", SWAParams()), "SegmentationParams"),
    (lambda v: segment_video(v, [[3, 3, 0]], "auto", {"scale": 1.0}), "SegmentationParams"),
    (lambda v: SegmentationParams(swa={"alpha": 5.0}), "SWAParams"),
])
def test_parameters_of_the_wrong_class_are_named(call, match):
    """Defect: the segmentation's two parameter classes swapped (``build_pyramid(v,
    SegmentationParams())``, ``segment_video(…, SWAParams())``) or given as a dict raised
    "AttributeError: 'SegmentationParams' object has no attribute 'alpha'"."""
    with pytest.raises(InputError, match=match):
        call(_volume())


@pytest.mark.parametrize("clicks", [None, "3,3,0", [["x", 3, 0]]])
def test_clicks_that_are_not_numbers_are_named(clicks):
    """Defect: ``clicks=None`` raised "IndexError: tuple index out of range" and a string
    numpy's "could not convert string to float"."""
    pyr = build_pyramid(_volume())
    with pytest.raises(InputError, match="clicks"):
        silhouettes(pyr, 1, clicks)


def test_a_window_of_one_frame_says_so():
    """Defect: ``window = 1`` was refused only as "overlap must be in [1, window = 1)", a
    range no overlap fits, without saying that the window is what is wrong."""
    with pytest.raises(InputError, match="window must be 0 .* or at least 2"):
        SegmentationParams(window=1, overlap=1)


def test_min_shrink_1_stops_when_the_graph_stops_shrinking():
    """Defect: with ``min_shrink = 1`` a level whose every node is a seed (no shrink: here
    isolated voxels of a checkerboard) did not stop the pyramid: it repeated the same level
    up to ``max_levels`` (30 copies, each costing a whole coarsening)."""
    checker = (np.indices((2, 8, 8)).sum(0) % 2).astype(float)  # every coupling ≈ 0
    params = SWAParams(alpha=1000.0, min_shrink=1.0)
    assert build_pyramid(checker, params).n_levels == 0
    checker[:, :, :4] = 0.5  # half flat: it coarsens, to one aggregate beside 64 voxels
    counts = [lv.n for lv in build_pyramid(checker, params).levels]
    assert 0 < len(counts) < 30 and all(np.diff(counts) < 0)


@pytest.mark.parametrize("share", [50, 0, -0.5, float("nan")])
def test_auto_level_checks_max_share(share):
    """Defect: ``auto_level(…, max_share=50)`` (a percentage) let the clicked segments
    take the whole volume — the background — and ``max_share = 0`` silently returned
    level 1 (every level's score +inf), with no error."""
    from octojax.segment import auto_level

    with pytest.raises(InputError, match="max_share"):
        auto_level(build_pyramid(_volume()), [[5, 4, 0]], max_share=share)


def test_frames_of_different_sizes_are_named():
    """A list of frames of different sizes raised numpy's raw "inhomogeneous shape" error."""
    from octojax.segment.pyramid import check_intensities

    with pytest.raises(InputError, match="frames of different sizes"):
        check_intensities([np.zeros((4, 5)), np.zeros((4, 6))], "video")
