"""Training pieces of the cluster classifier: labels by distance to people, the fusion fit, a short training run."""

from __future__ import annotations

import io

import numpy as np
import pytest

pytest.importorskip("torch")

from services.detector.pointnet.features import InputSpec
from services.detector.pointnet.train import (
    CandidateSet,
    TrainSpec,
    augmented_sets,
    build_candidates,
    fit_fusion,
    frames_ap,
    label_boxes,
    train,
)


def test_boxes_are_labelled_by_their_distance_to_well_seen_people() -> None:
    gt = np.array([[0.0, 0.0, 0.9, 0.5, 0.5, 1.7, 0.0], [5.0, 0.0, 0.9, 0.5, 0.5, 1.7, 0.0]])
    hits = np.array([50, 3])
    boxes = np.array([[0.3, 0.0, 0, 0, 0, 0, 0], [5.2, 0.1, 0, 0, 0, 0, 0], [2.5, 0.0, 0, 0, 0, 0, 0]], dtype=float)
    np.testing.assert_array_equal(label_boxes(boxes, gt, hits, 10, 0.5), [1, -1, 0])
    np.testing.assert_array_equal(label_boxes(boxes, gt[:0], hits[:0], 10, 0.5), [0, 0, 0])


def test_the_fusion_fit_recovers_a_known_rule() -> None:
    rng = np.random.default_rng(0)
    net = rng.normal(0, 2, 4000)
    geo_logit = rng.normal(0, 2, 4000)
    p = 1 / (1 + np.exp(-(1.5 * net + 0.5 * geo_logit - 0.3)))
    label = (rng.random(4000) < p).astype(np.int64)
    fusion = fit_fusion(net, (1 / (1 + np.exp(-geo_logit))).astype(np.float32), label)
    assert fusion.network_weight == pytest.approx(1.5, abs=0.2)
    assert fusion.geometric_weight == pytest.approx(0.5, abs=0.15)
    assert fusion.bias == pytest.approx(-0.3, abs=0.2)


@pytest.fixture(scope="module")
def street_set() -> CandidateSet:
    spec = TrainSpec(street_frames=2)
    return build_candidates("street", [424242], spec, InputSpec(), None)


def test_candidates_are_the_geometric_boxes_above_the_floor(street_set: CandidateSet) -> None:
    assert street_set.hoods.count == len(street_set.label) == len(street_set.geometric) > 10
    assert np.all(street_set.geometric >= InputSpec().min_geometric_score)
    assert (street_set.label == 1).sum() >= 2 and (street_set.label == 0).sum() >= 2
    assert len(street_set.frames) == 2
    ap = frames_ap(street_set, street_set.geometric.astype(np.float64))
    assert 0.0 < ap <= 1.0
    pts = augmented_sets(street_set.hoods, 64, np.random.default_rng(1))
    assert pts.shape == (street_set.hoods.count, 64, 4) and np.isfinite(pts).all()


def test_a_short_training_run_learns_its_own_boxes(street_set: CandidateSet) -> None:
    spec = TrainSpec(epochs=12, batch_size=32, learning_rate=5e-3)
    _net, fusion, meta = train(street_set, street_set, spec, InputSpec(), io.StringIO())
    assert len(meta["history"]) == 12 and 1 <= meta["best_epoch"] <= 12
    assert meta["history"][-1]["train_loss"] < meta["history"][0]["train_loss"]
    # Scored on the boxes it was trained on, the fused ranking is no worse than the geometric one it starts from.
    assert meta["val_ap_fused"] >= meta["val_ap_geometric"] - 0.02
    assert np.isfinite([fusion.network_weight, fusion.geometric_weight, fusion.bias]).all()
