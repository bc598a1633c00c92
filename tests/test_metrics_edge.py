"""Edge cases of the accuracy figures (`octojax.metrics.evaluate`, `octojax evaluate`): inputs
a researcher could give that would otherwise yield a wrong figure or a raw numpy error."""

import json

import numpy as np
import pytest

from octojax.cli import main
from octojax.io import write_npz
from octojax.metrics import accuracy_tables, evaluate

T, N, M, V, H, W = 4, 20, 50, 2, 8, 10


def _pair():
    """A result (N points, 1 mm beside a straight 100 mm truth of M points) and its truth."""
    s, u = np.linspace(0.0, 1.0, M), np.linspace(0.0, 1.0, N)
    t3 = np.stack([np.stack([100 * s, np.full(M, f), 0 * s], -1) for f in range(T)])
    p3 = np.stack([np.stack([100 * u, np.full(N, f + 1.0), 0 * u], -1) for f in range(T)])
    masks = np.zeros((V, T, H, W), bool)
    masks[..., 2:5, 2:8] = True
    result = dict(frame=np.arange(T), time=np.arange(T) / 10, points3d=p3,
                  valid3d=np.ones((T, N), bool), points2d=np.stack([p3[..., :2]] * V),
                  valid2d=np.ones((V, T, N), bool), masks=masks.copy())
    truth = dict(backbone3d=t3, backbone2d=np.stack([t3[..., :2]] * V), masks=masks.copy())
    return result, truth


def test_the_helpers_pair_is_evaluated():
    """The pair the other tests spoil: 1 mm (1 %) everywhere, IoU 1."""
    report = evaluate(*_pair())
    assert report["backbone3d"]["median"] == pytest.approx(1.0)
    assert report["tip"]["median_percent"] == pytest.approx(1.0)
    assert report["iou"] == [1.0, 1.0]


def test_negative_result_frames_are_refused():
    """Defect: a result frame below 0 was not refused, and numpy's negative indexing matched it
    with the truth's last frames, giving a figure against the wrong frames."""
    result, truth = _pair()
    result["frame"] = np.arange(T) - 1
    with pytest.raises(ValueError, match="frame -1"):
        evaluate(result, truth)


def test_a_result_without_frames_is_named():
    """Defect: a result of 0 frames raised numpy's 'zero-size array to reduction operation
    maximum', which the CLI printed as the truth's fault."""
    result, truth = _pair()
    result = {k: a[:0] if k in ("frame", "time", "points3d", "valid3d") else a[:, :0]
              for k, a in result.items()}
    with pytest.raises(ValueError, match="the result has no frames"):
        evaluate(result, truth)


@pytest.mark.parametrize("cut", [np.s_[..., :2], np.s_[0], np.s_[:, :1]],
                         ids=["2D points", "one frame", "one point"])
def test_a_truth_backbone3d_of_the_wrong_shape_is_refused(cut):
    """Defect: a truth backbone3d that is not (T', m >= 2, 3) (2D points, a single curve,
    one point per curve) gave numpy's broadcast or 'argmin of an empty sequence' error."""
    result, truth = _pair()
    truth["backbone3d"] = truth["backbone3d"][cut]
    with pytest.raises(ValueError, match=r"the truth's backbone3d has shape .*\(T', m, 3\)"):
        evaluate(result, truth)


@pytest.mark.parametrize("where", [np.s_[1], np.s_[1, 10]], ids=["frame", "point"])
def test_a_truth_backbone3d_with_nan_is_refused(where):
    """Defect: NaN in the truth at a result frame (a frame not annotated) silently dropped
    that frame from the backbone figures (reported over fewer frames than stated) and made the
    tip / length medians NaN for the whole recording."""
    result, truth = _pair()
    truth["backbone3d"] = truth["backbone3d"].copy()
    truth["backbone3d"][where] = np.nan
    with pytest.raises(ValueError, match=r"backbone3d holds NaN or inf at frame\(s\) 1"):
        evaluate(result, truth)


def test_a_truth_of_zero_length_is_refused():
    """Defect: a truth curve whose points all coincide (length 0) gave inf / NaN percentages
    (null in evaluation.json) with a numpy divide warning instead of naming the frame."""
    result, truth = _pair()
    truth["backbone3d"] = truth["backbone3d"].copy()
    truth["backbone3d"][2] = truth["backbone3d"][2, :1]
    with pytest.raises(ValueError, match=r"backbone3d has length 0 at frame\(s\) 2"):
        evaluate(result, truth)


@pytest.mark.parametrize("cut", [np.s_[..., :1], np.s_[:, :, :1]], ids=["1 coord", "1 point"])
def test_a_truth_backbone2d_of_the_wrong_shape_is_refused(cut):
    """Defect: a truth backbone2d with one coordinate per point was broadcast against the
    result's (x, y) and gave a wrong 2D figure silently; one point per curve gave numpy's
    'argmin of an empty sequence'."""
    result, truth = _pair()
    truth["backbone2d"] = truth["backbone2d"][cut]
    with pytest.raises(ValueError, match=r"the truth's backbone2d has shape .*\(V, T', m, 2\)"):
        evaluate(result, truth)


def test_a_truth_backbone2d_with_nan_is_refused():
    """Defect: NaN in the 2D truth at a result frame silently dropped that frame from the 2D
    figures."""
    result, truth = _pair()
    truth["backbone2d"] = truth["backbone2d"].copy()
    truth["backbone2d"][1, 3] = np.nan
    with pytest.raises(ValueError, match=r"backbone2d holds NaN or inf in view 1 at frame"):
        evaluate(result, truth)


def test_result_masks_of_other_frames_are_named():
    """Defect: result silhouettes of fewer frames than its backbones (a silhouettes.npz from
    another run) gave numpy's 'operands could not be broadcast'."""
    result, truth = _pair()
    result["masks"] = result["masks"][:, :2]
    with pytest.raises(ValueError, match=r"the result's masks have shape \(2, 2, 8, 10\)"):
        evaluate(result, truth)


def test_iou_leaves_out_frames_where_both_silhouettes_are_empty():
    """Defect: frames where the arm is out of a view (truth and result silhouettes both
    empty) counted as IoU 1, raising the mean IoU above that of the frames with an arm."""
    result, truth = _pair()
    result["masks"][0, :, 2:5, 2:5] = False  # view 0: half of the silhouette, IoU 0.5
    result["masks"][:, 2:] = truth["masks"][:, 2:] = False  # out of both views
    report = evaluate(result, truth)
    assert report["iou"] == [pytest.approx(0.5), 1.0]
    result["masks"][:] = truth["masks"][:] = False  # never in view: no figure, not 1
    assert np.isnan(evaluate(result, truth)["iou"]).all()


def test_accuracy_tables_show_iou_without_a_2d_truth():
    """Defect: a truth with silhouettes but no 2D backbones (hand-drawn masks) gave IoU
    figures in evaluation.json that the printed table left out (its rows followed the 2D
    backbone figures only)."""
    result, truth = _pair()
    del truth["backbone2d"]
    report = evaluate(result, truth)
    assert "backbone2d" not in report
    _, rows2d = accuracy_tables(report, ["a", "b"])
    assert rows2d == [("a", "-", "-", "1.000"), ("b", "-", "-", "1.000")]


def test_cli_evaluate_refuses_a_truth_with_nan(tmp_path, capsys):
    """`octojax evaluate` on a truth with an unannotated (NaN) frame: exit 2 with a message
    naming the truth file, and no evaluation.json (no figure over fewer frames than said)."""
    result, truth = _pair()
    folder = tmp_path / "result"
    write_npz(folder / "backbone3d.npz", points=result["points3d"], valid=result["valid3d"],
              time=result["time"], frame=result["frame"])
    write_npz(folder / "backbone2d.npz", points=result["points2d"], valid=result["valid2d"])
    write_npz(folder / "silhouettes.npz", masks=result["masks"])
    assert main(["evaluate", str(folder), "--truth", str(write_npz(tmp_path / "t.npz",
                                                                    **truth))]) == 0
    assert json.loads((folder / "evaluation.json").read_text())["frames"] == T
    (folder / "evaluation.json").unlink()
    truth["backbone3d"] = truth["backbone3d"].copy()
    truth["backbone3d"][3, 0] = np.nan
    bad = write_npz(tmp_path / "bad.npz", **truth)
    assert main(["evaluate", str(folder), "--truth", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.npz: the truth's backbone3d holds NaN or inf at frame(s) 3" in err
    assert not (folder / "evaluation.json").exists()
    # a problem of the result's names the result folder, not the truth
    write_npz(folder / "silhouettes.npz", masks=result["masks"][:, :2])
    assert main(["evaluate", str(folder), "--truth", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err
    assert f"{folder}: the result's masks have shape" in err and "t.npz" not in err, err
