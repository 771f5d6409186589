"""The pillar network: output shapes, determinism, the pillar scatter, targets <-> decoding, ROI embeddings."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from services.detector.pillars.config import PillarsConfig  # noqa: E402
from services.detector.pillars.data import synthetic_frame  # noqa: E402
from services.detector.pillars.model import (  # noqa: E402
    N_REGRESSION,
    Batch,
    PillarNet,
    build_targets,
    decode,
    detection_loss,
    roi_features,
)

torch.set_num_threads(1)

SMALL = PillarsConfig(grid_min_m=(-6.4, -6.4), grid_max_m=(6.4, 6.4), pillar_channels=8, backbone_channels=(8, 16),
                      feature_channels=8)  # fmt: skip


def _batch(seed: int, n: int = 2) -> tuple[Batch, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    frames = [synthetic_frame(rng, 3, room_m=10.0) for _ in range(n)]
    pts = [torch.from_numpy(f.points) for f in frames]
    return Batch.from_frames(pts, [f.sensor_xy.tolist() for f in frames], torch.device("cpu")), [
        f.boxes for f in frames
    ]


def test_output_shapes_follow_the_grid() -> None:
    torch.manual_seed(0)
    net = PillarNet(SMALL).eval()
    batch, _ = _batch(0)
    rows, cols = SMALL.grid_shape
    assert (rows, cols) == (80, 80)
    with torch.no_grad():
        out = net(batch)
    assert out["heatmap"].shape == (2, 1, rows // 2, cols // 2)
    assert out["regression"].shape == (2, N_REGRESSION, rows // 2, cols // 2)
    assert out["features"].shape == (2, SMALL.feature_channels, rows // 2, cols // 2)
    dets = decode(SMALL, out, batch.origins_xy, max_boxes=10, min_score=0.0)
    assert len(dets) == 2 and all(d.boxes.shape == (10, 7) and d.scores.shape == (10,) for d in dets)
    assert all(bool(((d.scores >= 0) & (d.scores <= 1)).all()) for d in dets)


def test_grid_rounds_up_to_a_multiple_of_four() -> None:
    cfg = PillarsConfig(grid_min_m=(-1.0, -2.0), grid_max_m=(1.0, 2.0), pillar_size_m=0.1)
    assert cfg.grid_shape == (40, 20)
    with pytest.raises(ValueError):
        PillarsConfig(grid_min_m=(0.0, 0.0), grid_max_m=(0.2, 0.2))


def test_inference_is_deterministic_and_seeded_builds_agree() -> None:
    batch, _ = _batch(1)
    torch.manual_seed(3)
    a = PillarNet(SMALL).eval()
    torch.manual_seed(3)
    b = PillarNet(SMALL).eval()
    with torch.no_grad():
        o1, o2, o3 = a(batch), a(batch), b(batch)
    for key in ("heatmap", "regression", "features"):
        assert torch.equal(o1[key], o2[key])
        assert torch.equal(o1[key], o3[key])


def test_points_land_in_their_pillar_and_empty_pillars_stay_zero() -> None:
    net = PillarNet(SMALL).eval()
    linear = net.point_net[0]
    assert isinstance(linear, torch.nn.Linear)
    with torch.no_grad():  # every channel = the point's height above the floor (feature 5): max over the pillar
        linear.weight.zero_()
        linear.weight[:, 5] = 1.0
    # Two points in pillar (col 45, row 10); everything else is empty.
    x = -6.4 + 45.5 * SMALL.pillar_size_m
    y = -6.4 + 10.5 * SMALL.pillar_size_m
    pts = torch.tensor([[x, y, 1.0, 50.0], [x + 0.01, y, 0.5, 20.0]])
    batch = Batch.from_frames([pts], [(0.0, 0.0)], torch.device("cpu"))
    with torch.no_grad():
        canvas = net.pillar_canvas(batch)
    occupied = canvas.abs().sum(dim=1)[0] > 0
    assert int(occupied.sum()) == 1 and bool(occupied[10, 45])
    assert torch.allclose(canvas[0, :, 10, 45], torch.full((SMALL.pillar_channels,), 1.0), atol=1e-2)


def test_points_outside_the_grid_or_height_band_are_ignored() -> None:
    net = PillarNet(SMALL).eval()
    pts = torch.tensor([[50.0, 0.0, 1.0, 10.0], [0.0, 0.0, 9.0, 10.0], [0.0, 0.0, -2.0, 10.0]])
    batch = Batch.from_frames([pts], [(0.0, 0.0)], torch.device("cpu"))
    with torch.no_grad():
        canvas = net.pillar_canvas(batch)
    assert float(canvas.abs().sum()) == 0.0


def test_decoding_the_targets_gives_back_the_boxes() -> None:
    boxes = torch.tensor(
        [[1.03, -2.21, 0.88, 0.55, 0.42, 1.76, 0.3], [-3.5, 4.1, 0.8, 0.5, 0.4, 1.6, -1.2]], dtype=torch.float32
    )
    origins = torch.tensor([[0.5, 0.5]])
    t = build_targets(SMALL, [boxes + torch.tensor([0.5, 0.5, 0, 0, 0, 0, 0])], origins)
    b, _, h, w = t["heatmap"].shape
    logits = torch.logit(t["heatmap"].clamp(1e-4, 1 - 1e-4))
    reg = torch.zeros(b, N_REGRESSION, h * w)
    for k in range(int(t["mask"].sum())):
        reg[0, :, t["index"][0, k]] = t["regression"][0, k]
    out = {"heatmap": logits, "regression": reg.view(b, N_REGRESSION, h, w)}
    dec = decode(SMALL, out, origins, max_boxes=8, min_score=0.9)[0]
    assert dec.boxes.shape == (2, 7)
    order = torch.argsort(dec.boxes[:, 0], descending=True)
    got = dec.boxes[order]
    want = boxes + torch.tensor([0.5, 0.5, 0, 0, 0, 0, 0])
    assert torch.allclose(got[:, :6], want[:, :6], atol=1e-4)
    # The heading is learned modulo pi.
    dyaw = torch.remainder(got[:, 6] - want[:, 6] + math.pi / 2, math.pi) - math.pi / 2
    assert torch.allclose(dyaw, torch.zeros(2), atol=1e-4)


def test_loss_is_finite_with_and_without_people_and_has_gradients() -> None:
    torch.manual_seed(0)
    net = PillarNet(SMALL).train()
    batch, boxes = _batch(2)
    out = net(batch)
    targets = build_targets(SMALL, [torch.from_numpy(boxes[0]), torch.zeros(0, 7)], batch.origins_xy)
    loss = detection_loss(out, targets)
    assert torch.isfinite(loss["total"])
    loss["total"].backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


def test_roi_features_are_unit_vectors_and_depend_on_the_place() -> None:
    torch.manual_seed(0)
    fmap = torch.randn(8, 40, 40)
    boxes = torch.tensor([[0.0, 0.0, 0.9, 0.6, 0.4, 1.8, 0.0], [3.0, -2.0, 0.9, 0.6, 0.4, 1.8, 1.0]])
    emb = roi_features(SMALL, fmap, boxes, torch.zeros(2))
    assert emb.shape == (2, 8)
    assert torch.allclose(emb.norm(dim=1), torch.ones(2), atol=1e-5)
    assert float(emb[0] @ emb[1]) < 0.99
    assert roi_features(SMALL, fmap, boxes[:0], torch.zeros(2)).shape == (0, 8)
    # A constant map samples the same value everywhere: the raw average is that constant.
    raw = roi_features(SMALL, torch.full((8, 40, 40), 2.0), boxes, torch.zeros(2), normalise=False)
    assert torch.allclose(raw, torch.full((2, 8), 2.0))


def test_folding_batch_norms_keeps_the_outputs() -> None:
    from services.detector.pillars.infer import fused_for_inference

    torch.manual_seed(0)
    net = PillarNet(SMALL).train()
    batch, _ = _batch(5)
    with torch.no_grad():
        for _ in range(3):  # move the running statistics away from their initial values
            net(batch)
    net.eval()
    fused = fused_for_inference(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d | torch.nn.BatchNorm1d) for m in fused.modules())
    with torch.no_grad():
        a, b = net(batch), fused(batch)
    for key in ("heatmap", "regression", "features"):
        assert torch.allclose(a[key], b[key], atol=1e-4, rtol=1e-4)


def test_local_embeddings_match_the_full_map() -> None:
    from services.detector.pillars.model import roi_embeddings_local

    torch.manual_seed(0)
    cfg = SMALL.model_copy(update={"embedding_channels": 6})
    net = PillarNet(cfg).eval()
    assert net.embed is not None
    fmap = torch.randn(cfg.feature_channels, 40, 40)
    boxes = torch.tensor(
        [
            [0.3, -0.2, 0.9, 0.6, 0.4, 1.8, 0.4],
            [-6.2, 6.1, 0.9, 0.7, 0.5, 1.8, -1.0],  # at the map's corner: part of the lattice is outside
            [4.0, -3.0, 0.9, 1.2, 0.8, 1.8, 2.0],
        ]
    )
    mean = torch.randn(6) * 0.1
    with torch.no_grad():
        full = roi_features(cfg, net.embed(fmap[None])[0], boxes, torch.zeros(2), mean, grid=4, scale=1.2)
        local = roi_embeddings_local(cfg, fmap, net.embed, boxes, torch.zeros(2), mean, grid=4, scale=1.2)
        empty = roi_embeddings_local(cfg, fmap, net.embed, boxes[:0], torch.zeros(2))
    assert torch.allclose(full, local, atol=1e-5)
    assert empty.shape == (0, 6)
