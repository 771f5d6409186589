"""Training: a tiny run reduces the loss, checkpoints resume, weights round-trip, augmentation keeps labels right."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from services.detector.pillars.config import PillarsConfig  # noqa: E402
from services.detector.pillars.data import (  # noqa: E402
    AugmentConfig,
    FrameSample,
    augment,
    person_bank,
    synthetic_frame,
)
from services.detector.pillars.infer import Predictor, load_weights, save_weights  # noqa: E402
from services.detector.pillars.model import PillarNet, build_targets, detection_loss  # noqa: E402
from services.detector.pillars.train import TrainConfig, crop_config, make_batch, train  # noqa: E402

torch.set_num_threads(1)

NET = {"grid_min_m": (-6.4, -6.4), "grid_max_m": (6.4, 6.4), "pillar_channels": 8, "backbone_channels": (8, 16),
       "feature_channels": 8}  # fmt: skip


def _frames(seed: int, n: int) -> list[FrameSample]:
    rng = np.random.default_rng(seed)
    return [synthetic_frame(rng, 4, room_m=10.0) for _ in range(n)]


def test_a_tiny_training_run_reduces_the_loss() -> None:
    cfg = TrainConfig(batch_size=4, crop_m=8.0, learning_rate=3e-3, network=NET)
    torch.manual_seed(0)
    net = PillarNet(cfg.network)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    frames = _frames(0, 4)
    ccfg = crop_config(cfg)
    rng = np.random.default_rng(0)
    fixed = make_batch(frames, rng, cfg.model_copy(update={"augment": AugmentConfig(rotate=False, flip_probability=0,
                       scale_range=(1, 1), dropout_range=(0, 0), paste_max=0)}), [], torch.device("cpu"))  # fmt: skip
    batch, boxes, _ = fixed
    losses = []
    for _ in range(25):
        net.train()
        out = net(batch, ccfg)
        loss = detection_loss(out, build_targets(ccfg, boxes, batch.origins_xy))["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])


def test_training_checkpoints_and_resumes(tmp_path: Path) -> None:
    frames, val = _frames(1, 8), _frames(2, 2)
    cfg = TrainConfig(epochs=1, batch_size=4, crop_m=8.0, network=NET)
    r1 = train(cfg, frames, val, tmp_path, progress=None, log=lambda _m: None)
    assert len(r1["history"]) == 1 and (tmp_path / "last.pt").is_file() and (tmp_path / "best.pt").is_file()
    messages: list[str] = []
    r2 = train(cfg.model_copy(update={"epochs": 2}), frames, val, tmp_path, progress=None, log=messages.append)
    assert any("resumed" in m for m in messages)
    assert [h["epoch"] for h in r2["history"]] == [1, 2]
    assert 0.0 <= r2["best_ap"] <= 1.0


def test_weights_round_trip_and_bad_files_are_refused(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = PillarNet(PillarsConfig.model_validate(NET)).eval()
    net.feature_mean.fill_(0.25)
    path = tmp_path / "w.pt"
    save_weights(path, net, {"note": "test"})
    loaded, meta = load_weights(path)
    assert meta == {"note": "test"} and loaded.config == net.config
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    # A bare state dict loads with the config given separately.
    bare = tmp_path / "bare.pt"
    torch.save(net.state_dict(), bare)
    again, _ = load_weights(bare, net.config)
    frame = _frames(3, 1)[0]
    a = Predictor(net)(frame.points, (5.0, 5.0))
    b = Predictor(again)(frame.points, (5.0, 5.0))
    assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.scores, b.scores)
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError):
        load_weights(tmp_path / "junk.pt")
    with pytest.raises(ValueError):
        load_weights(bare)  # the default (full-size) network does not fit these tensors


def test_augmentation_moves_points_and_boxes_together() -> None:
    frame = _frames(4, 1)[0]
    rng = np.random.default_rng(0)
    cfg = AugmentConfig(dropout_range=(0.0, 0.0), paste_max=3)
    bank = person_bank(_frames(5, 2), min_hits=1)
    for _ in range(5):
        aug = augment(frame, rng, cfg, bank)
        assert len(aug.boxes) >= len(frame.boxes)
        for box in aug.boxes:
            c, s = np.cos(box[6]), np.sin(box[6])
            d = aug.points[:, :2] - box[:2]
            u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
            inside = (np.abs(u) < box[3] / 2 + 0.05) & (np.abs(v) < box[4] / 2 + 0.05) & (aug.points[:, 2] > 0.3)
            assert inside.sum() >= 10  # every box still holds its person's points


def test_the_train_detector_command_renders_trains_resumes_and_exports(tmp_path: Path) -> None:
    """``spbtrack train-detector`` end to end on a tiny simulated data set with a small network."""
    import argparse

    import yaml

    from services.detector.pillars.cli import register

    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"crop_m": 6.4, "batch_size": 2, "network": {**NET, "grid_min_m": [-9.6, -9.6],
                                      "grid_max_m": [9.6, 9.6]}}))  # fmt: skip
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    common = ["train-detector", "--out", str(tmp_path / "run"), "--config", str(config), "--cache-dir",
              str(tmp_path / "cache"), "--scenes", "corridor", "--train-seeds", "1", "--val-seeds", "1",
              "--frames-per-source", "2", "--val-frames-per-source", "1", "--threads", "1"]  # fmt: skip
    args = parser.parse_args([*common, "--epochs", "1"])
    assert args.func(args) == 0
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2
    export = tmp_path / "exported.pt"
    args = parser.parse_args([*common, "--epochs", "2", "--export", str(export)])
    assert args.func(args) == 0
    history = (tmp_path / "run" / "history.json").read_text()
    assert '"epoch": 2' in history
    net, meta = load_weights(export)
    assert net.config.grid_min_m == (-9.6, -9.6) and "val_ap" in meta


def test_the_reid_loss_rewards_telling_people_apart() -> None:
    from services.detector.pillars.train import reid_loss

    cfg = PillarsConfig.model_validate(NET)
    boxes = [torch.tensor([[-2.0, 0.0, 0.9, 0.6, 0.4, 1.8, 0.0], [2.0, 0.0, 0.9, 0.6, 0.4, 1.8, 0.0]])] * 2
    labels = [torch.tensor([7, 9]), torch.tensor([7, 9])]
    origins = torch.zeros(2, 2)
    rows, cols = cfg.grid_shape
    left = torch.zeros(2, 4, rows // 2, cols // 2)
    left[:, 0, :, : cols // 4] = 1.0  # person 7 (x < 0) reads channel 0, person 9 channel 1
    left[:, 1, :, cols // 4 :] = 1.0
    same = torch.ones(2, 4, rows // 2, cols // 2)  # everyone looks alike
    good = reid_loss(cfg, left, boxes, labels, origins, 0.1)
    bad = reid_loss(cfg, same, boxes, labels, origins, 0.1)
    assert float(good) < 0.01 < float(bad)
    none = reid_loss(cfg, same, boxes, [torch.tensor([-1, -1])] * 2, origins, 0.1)
    assert float(none) == 0.0
