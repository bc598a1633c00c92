"""Edge cases of calibration refinement (octojax.refine, octojax.geometry.refine)."""

import numpy as np
import pytest
from test_refine_rig import PARAMS, _scene

from octojax.errors import InputError
from octojax.refine import refine_rig


@pytest.fixture(scope="module")
def scene():
    return _scene(views=2, frames=3)


@pytest.mark.parametrize("options", [
    {"loss_scale": 0.0}, {"loss_scale": -2.0}, {"loss_scale": float("nan")},
    {"end_weight": float("nan")}, {"end_weight": -1.0},
    {"intrinsics_prior": (0.0, 2.0)}, {"intrinsics_prior": (0.02, float("nan"))},
    {"max_steps": 0}])
def test_refine_rig_refuses_parameters_that_cannot_refine(scene, options):
    """A loss scale of 0 or NaN, a NaN end weight or a zero prior std made every residual NaN:
    the solver stopped at once ("linear solver received non-finite input") and the unchanged
    rig came back as the refinement (throw=False); max_steps=0 did no step at all."""
    _, rig, x, valid = scene
    with pytest.raises(InputError, match=next(iter(options))):
        refine_rig(rig, x, valid, params=PARAMS, **options)


def test_markers_seen_by_no_camera_are_refused(scene):
    """Calibration points none of which is seen (every pixel NaN) fixed nothing: the gauge was
    free (camera 0 moved 10 mm, the 0–1 baseline changed by 2 %) and every camera reported a
    marker error of 0 px."""
    _, rig, x, valid = scene
    world = np.random.default_rng(0).uniform(-50, 50, size=(6, 3))
    with pytest.raises(InputError, match="seen"):
        refine_rig(rig, x, valid, params=PARAMS, points_world=world,
                   points_image=np.full((2, 6, 2), np.nan))


def test_known_length_in_another_unit_is_refused(scene):
    """A rig in mm and the arm's length in metres: the refined rig was scaled by 1/1000 and
    still said mm (its tracks, NWB and movement exports then 1000× off)."""
    m, rig, x, valid = scene
    mm = rig.replace(units="mm")
    length = float(np.median(m.length))
    with pytest.raises(InputError, match="mm"):
        refine_rig(mm, x, valid, params=PARAMS, known_length=length / 1000)


def test_a_camera_without_markers_has_no_marker_error_and_the_rig_keeps_its_fields(scene):
    """Markers seen by camera 0 only: camera 1's marker error was reported as 0 px (as if it
    fitted them perfectly); it is NaN, as `refine_calibration`'s RMS of a camera without
    observations. The refined rig keeps the names, image sizes and units of the input."""
    m, rig, x, valid = scene
    rig = rig.replace(names=("left", "right"), image_sizes=((640, 480), (800, 600)),
                      units="mm")
    pts = m.backbone.reshape(-1, 3)
    world = pts.min(0) + np.random.default_rng(5).uniform(size=(8, 3)) * np.ptp(pts, 0)
    image = np.array(np.moveaxis(np.asarray(rig.project(world)), 1, 0))
    image[1] = np.nan
    fit = refine_rig(rig, x, valid, points_world=world, points_image=image, params=PARAMS,
                     method="curves", max_steps=3, calibration_weight=1.0)
    rms = np.asarray(fit.calibration_rms)
    assert rms[0] < 0.5 and np.isnan(rms[1]), rms
    assert (fit.rig.names, fit.rig.image_sizes, fit.rig.units) == (
        rig.names, rig.image_sizes, rig.units)
    assert np.all(np.isfinite(np.asarray(fit.rig.P)))


def test_known_length_with_no_frame_after_the_fit_says_so(scene, monkeypatch):
    """When the refined cameras reconstruct no frame, ``known_length`` cannot set the scale:
    it was silently left at 1, as if the length had been applied. Now the scale is NaN (the
    rig as fitted, its baseline held) and curves3d stays finite."""
    import equinox as eqx

    import octojax.refine as refine

    m, rig, x, valid = scene
    real = refine.reconstruct

    def no_lengths_but_the_initial(r, *args, **kwargs):  # as if the fit had lost every frame
        out = real(r, *args, **kwargs)
        return out if r is rig else eqx.tree_at(lambda b: b.length, out, out.length * np.nan)

    monkeypatch.setattr(refine, "reconstruct", no_lengths_but_the_initial)
    fit = refine_rig(rig, x, valid, params=PARAMS, method="curves", max_steps=2,
                     known_length=float(np.median(m.length)))
    assert np.isnan(fit.scale)
    c0, c1 = np.asarray(rig.cameras.center), np.asarray(fit.rig.cameras.center)
    assert np.isclose(np.linalg.norm(c1[1] - c1[0]), np.linalg.norm(c0[1] - c0[0]), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(fit.curves3d)))


def test_a_view_piled_onto_one_point_adds_no_residuals(scene):
    """A view whose 2D backbone is one point repeated (a tracker that lost the arm) is no view
    for reconstruct; refine still counted it: its curve distances and its one point, taken
    as that view's base and tip, entered the residuals and pulled the cameras."""
    from octojax.refine import backbone_residuals

    _, rig, x, valid = scene
    x = x.copy()
    x[1, 1] = x[1, 1, 50]  # view 1, frame 1
    r = backbone_residuals(rig, x, valid, PARAMS)
    assert np.all(np.asarray(r.curve)[1, 1] == 0) and np.all(np.asarray(r.ends)[1, 1] == 0)
