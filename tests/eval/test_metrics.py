import numpy as np
import pytest

from nacnet.eval.metrics import classification_scores, mean_classification_scores, pose_auc, pose_error, pose_map


def test_map_hand_computed():
    m = pose_map([1, 6, 11, 180])
    assert m == pytest.approx({"mAP@5": 0.25, "mAP@10": 0.375, "mAP@20": 0.5625})


def test_map_thresholds_are_strict_and_nan_fails():
    m = pose_map([5.0, 4.999, np.nan, 0.0])
    assert m["mAP@5"] == pytest.approx(0.5)
    assert pose_map([])["mAP@5"] == 0.0


def test_pose_error_is_max_and_failures():
    np.testing.assert_allclose(pose_error([1, 7, np.nan], [3, 2, 1]), [3, 7, 180])


def test_auc_hand_computed():
    # errors 1 and 3: curve through (0, 0), (1, 0.5), (3, 1), trapezoids; up to T the curve is
    # held at the recall of the last error below T (SuperGlue's definition)
    # AUC@5: 0.25 + 1.5 + 2 = 3.75 -> 0.75; AUC@2: 0.25 + 0.5 = 0.75 -> 0.375
    a = pose_auc([3.0, 1.0], thresholds=(5, 2))
    assert a["AUC@5"] == pytest.approx(0.75)
    assert a["AUC@2"] == pytest.approx(0.375)
    assert pose_auc([30.0, 40.0])["AUC@5"] == 0.0


def test_classification_scores():
    p = np.array([1, 1, 1, 1, 0, 0], bool)
    y = np.array([1, 1, 0, 0, 1, 0], bool)
    s = classification_scores(p, y)
    assert s["precision"] == pytest.approx(0.5) and s["recall"] == pytest.approx(2 / 3)
    assert s["f1"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert classification_scores(np.array([1, 1, 1, 0], bool), np.ones(4, bool)) == {
        "precision": 0.0,
        "recall": 0.0,
        "f1": 0.0,
    }
    m = mean_classification_scores([p, p], [y, y])
    assert m["f1"] == pytest.approx(s["f1"])
    with pytest.raises(ValueError):
        classification_scores(p, y[:3])
