"""train.loss_schedule / model_loss_start (the loss config in force at each step) and the
validation diagnostic ``outlier_confidence``."""

from __future__ import annotations

import pytest
import torch

from nacnet.config import resolve_config
from nacnet.data.sample import collate
from nacnet.data.synthetic import SyntheticConfig, SyntheticPairs
from nacnet.training.trainer import loss_conf_at
from nacnet.training.validation import predict_batches, summarize


def _conf(schedule, start=0):
    return resolve_config(
        {"loss": {"beta_in": 10.0, "beta_out": 10.0}, "train": {"loss_schedule": schedule, "model_loss_start": start}}
    )


def test_loss_conf_follows_the_schedule():
    conf = _conf([{"step": 300, "beta_in": 2}, {"step": 100, "beta_in": 5.0, "weight_model": 3.0}], start=50)
    at = lambda s: loss_conf_at(conf, s)  # noqa: E731
    assert at(0)["beta_in"] == 10.0 and at(0)["weight_model"] == 0.0 and at(0)["weight_noise"] == 0.0
    assert at(50)["weight_model"] == 1.0 and at(50)["beta_in"] == 10.0
    assert at(99)["beta_in"] == 10.0
    assert at(100)["beta_in"] == 5.0 and at(100)["weight_model"] == 3.0
    assert at(299)["beta_in"] == 5.0
    assert at(300)["beta_in"] == 2.0 and isinstance(at(300)["beta_in"], float)  # coerced to the key's type
    assert at(10**6)["weight_model"] == 3.0 and at(10**6)["beta_out"] == 10.0
    assert conf["loss"]["beta_in"] == 10.0  # the resolved loss section itself is not changed


@pytest.mark.parametrize(
    "schedule, match",
    [
        ([{"beta_in": 1.0}], "'step' must be a non-negative integer"),
        ([{"step": -1, "beta_in": 1.0}], "'step' must be a non-negative integer"),
        ([{"step": 5, "beta_inn": 1.0}], "did you mean 'beta_in'"),
        ([{"step": 5, "beta_in": "a lot"}], "expected a number"),
        ([3], "expected a mapping"),
    ],
)
def test_bad_loss_schedules_are_rejected(schedule, match):
    with pytest.raises(ValueError, match=match):
        _conf(schedule)


class _UniformModel(torch.nn.Module):
    """Every match an inlier with the same confidence; E the ground truth."""

    def __init__(self, E):
        super().__init__()
        self.E = E

    def forward(self, data):
        mask = data["mask"]
        conf = mask.double() / mask.sum(-1, keepdim=True)
        return {"prob_outlier": torch.zeros(mask.shape), "confidence": conf, "E": self.E}


def test_outlier_confidence_is_the_confidence_share_of_gt_outliers():
    ds = SyntheticPairs(
        SyntheticConfig.from_dict({"num_matches": [30, 60], "inlier_ratio": [0.2, 0.7]}), num_pairs=3, seed=4
    )
    samples = [dict(ds[i], source="syn") for i in range(3)]
    batch = collate(samples)
    rows = predict_batches(_UniformModel(batch["E"]), [batch], torch.device("cpu"))
    # uniform confidence: the outliers' share is the outlier ratio of the pair
    expected = [1.0 - float(s["labels"].double().mean()) for s in samples]
    assert [r["outlier_confidence"] for r in rows] == pytest.approx(expected, abs=1e-12)
    m = summarize(rows)
    assert m["outlier_confidence"] == pytest.approx(sum(expected) / 3)
    assert m["syn/outlier_confidence"] == pytest.approx(sum(expected) / 3)
    assert m["mAP@5"] == 1.0  # the ground-truth E gives exact poses
    # uniform confidence over n matches: 1 / sum (1/n)^2 = n
    assert [r["effective_matches"] for r in rows] == pytest.approx([float(len(s["labels"])) for s in samples])
