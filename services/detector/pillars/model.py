"""The pillar network: point features -> pillars (scatter max) -> BEV backbone -> centre heatmap and box regression.

Everything is plain PyTorch (no compiled extensions) and runs on whatever device the module and inputs are on.

Layout of the output maps (stride 2 over the pillar grid, ``cell = 2 * pillar_size_m``):

* ``heatmap`` ``(B, 1, H', W')`` logits of "a person's BEV centre is in this cell";
* ``regression`` ``(B, 8, H', W')``: centre offset in the cell ``(dx, dy)`` in cells in [0, 1), box-centre height
  above the floor (m), ``log`` of ``(l, w, h)`` (m), ``sin 2 yaw`` and ``cos 2 yaw``. People look alike from the
  front and the back, so the heading is learned modulo pi (decoded yaw lies in (-pi/2, pi/2]);
* ``features`` ``(B, F, H', W')``: the BEV map the head reads;
* ``embedding`` ``(B, E, H', W')``: the map the ROI embedding reads (``features`` itself unless the config adds a
  separate embedding head of ``embedding_channels``).

Grid coordinates: row ``i`` covers ``y`` in ``[o_y + i * cell, o_y + (i + 1) * cell)``, column ``j`` likewise in
``x``, where the origin ``o = sensor_xy + grid_min_m``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from services.detector.pillars.config import PillarsConfig

N_POINT_FEATURES = 8
N_REGRESSION = 8
_LOG_SIZE_MIN, _LOG_SIZE_MAX = -3.0, 1.5


@dataclass(frozen=True)
class Batch:
    """Points of a batch of frames, already in the site frame with the floor at z = 0.

    Attributes:
        points: ``(N, 4)`` float ``x, y, z, intensity`` of all frames concatenated.
        batch_index: ``(N,)`` int64 frame of each point.
        origins_xy: ``(B, 2)`` float site position the grid of each frame is centred on (the sensor's at inference).
        sensors_xy: ``(B, 2)`` float site position of each frame's sensor (for the range feature).
    """

    points: Tensor
    batch_index: Tensor
    origins_xy: Tensor
    sensors_xy: Tensor

    @property
    def size(self) -> int:
        """Number of frames."""
        return int(self.origins_xy.shape[0])

    @staticmethod
    def from_frames(
        points: Sequence[Tensor],
        origins_xy: Sequence[Sequence[float]],
        device: torch.device,
        sensors_xy: Sequence[Sequence[float]] | None = None,
    ) -> Batch:
        """Build a batch from per-frame ``(N_b, 4)`` point tensors, grid centres and sensor positions.

        ``sensors_xy`` defaults to ``origins_xy`` (the grid centred on the sensor, as at inference).
        """
        if len(points) != len(origins_xy) or not points:
            raise ValueError("points and origins_xy must be non-empty and of the same length")
        idx = torch.cat([torch.full((len(p),), b, dtype=torch.int64) for b, p in enumerate(points)])
        pts = torch.cat([p[:, :4].float() for p in points])
        org = torch.tensor([[float(o[0]), float(o[1])] for o in origins_xy], dtype=torch.float32)
        sen = org if sensors_xy is None else torch.tensor([[float(o[0]), float(o[1])] for o in sensors_xy])
        return Batch(pts.to(device), idx.to(device), org.to(device), sen.float().to(device))


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out, eps=1e-3, momentum=0.01),
        nn.ReLU(inplace=True),
    )


class PillarNet(nn.Module):
    """The detector network. Build it from a :class:`PillarsConfig`; ``forward`` takes a :class:`Batch`."""

    feature_mean: Tensor

    def __init__(self, config: PillarsConfig) -> None:
        super().__init__()
        self.config = config
        c = config.pillar_channels
        c1, c2 = config.backbone_channels
        f = config.feature_channels
        self.point_net = nn.Sequential(
            nn.Linear(N_POINT_FEATURES, c, bias=False), nn.BatchNorm1d(c, eps=1e-3, momentum=0.01), nn.ReLU()
        )
        self.stage1 = nn.Sequential(_conv(c, c1, 2), _conv(c1, c1))
        self.stage2 = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))
        self.up2 = nn.Sequential(
            nn.ConvTranspose2d(c2, c1, 2, stride=2, bias=False),
            nn.BatchNorm2d(c1, eps=1e-3, momentum=0.01),
            nn.ReLU(inplace=True),
        )
        self.neck = _conv(2 * c1, f)
        self.head = nn.Sequential(_conv(f, f), nn.Conv2d(f, 1 + N_REGRESSION, 1))
        e = config.embedding_channels
        self.embed = nn.Sequential(_conv(f, f), nn.Conv2d(f, e, 1)) if e > 0 else None
        out_conv = self.head[1]
        assert isinstance(out_conv, nn.Conv2d) and out_conv.bias is not None
        with torch.no_grad():
            bias = out_conv.bias
            bias.zero_()
            bias[0] = -2.19  # prior probability 0.1 of a centre cell (focal-loss initialisation)
        # Mean ROI embedding of a person (set after training), subtracted before L2-normalising so that the cosine
        # between two embeddings measures how the two people differ from the average person.
        self.register_buffer("feature_mean", torch.zeros(e if e > 0 else f))

    # ----------------------------------------------------------------------------------------------------------- #
    def pillar_canvas(self, batch: Batch, config: PillarsConfig | None = None) -> Tensor:
        """Encode the points and scatter them to a ``(B, C, H, W)`` BEV canvas (max over the points of a pillar).

        ``config`` overrides the grid (training on crops); the layers are the same for any grid.
        """
        cfg = config or self.config
        rows, cols = cfg.grid_shape
        vs = cfg.pillar_size_m
        pts = batch.points
        dev = pts.device
        origin = batch.origins_xy[batch.batch_index] + torch.tensor(cfg.grid_min_m, device=dev)
        rel = pts[:, :2] - origin
        ij = torch.floor(rel / vs).long()
        z = pts[:, 2]
        keep = (
            (ij[:, 0] >= 0)
            & (ij[:, 0] < cols)
            & (ij[:, 1] >= 0)
            & (ij[:, 1] < rows)
            & (z >= cfg.z_min_m)
            & (z < cfg.z_max_m)
        )
        pts, rel, ij, bidx = pts[keep], rel[keep], ij[keep], batch.batch_index[keep]
        n_cells = batch.size * rows * cols
        lin = bidx * (rows * cols) + ij[:, 1] * cols + ij[:, 0]
        ones = torch.ones(len(lin), device=dev, dtype=pts.dtype)
        count = torch.zeros(n_cells, device=dev, dtype=pts.dtype).index_add_(0, lin, ones)
        xyz = torch.cat([rel, pts[:, 2:3]], dim=1)
        mean = torch.zeros(n_cells, 3, device=dev, dtype=pts.dtype).index_add_(0, lin, xyz)
        mean = mean / count.clamp(min=1.0)[:, None]
        centre = (ij.to(pts.dtype) + 0.5) * vs
        dev_mean = xyz - mean[lin]
        sensor_rel = pts[:, :2] - batch.sensors_xy[bidx]
        intensity = pts[:, 3:4] / cfg.intensity_scale if cfg.use_intensity else torch.zeros_like(pts[:, 3:4])
        feats = torch.cat(
            [
                (rel - centre) / vs,
                dev_mean[:, :2] / vs,
                dev_mean[:, 2:3],
                xyz[:, 2:3],
                intensity,
                torch.linalg.vector_norm(sensor_rel, dim=1, keepdim=True) / cfg.range_scale_m,
            ],
            dim=1,
        )
        enc = feats.new_zeros((0, cfg.pillar_channels)) if len(feats) == 0 else self.point_net(feats)
        canvas = torch.zeros(n_cells, enc.shape[1], device=dev, dtype=enc.dtype)
        canvas = canvas.scatter_reduce(0, lin[:, None].expand(-1, enc.shape[1]), enc, reduce="amax", include_self=True)
        return canvas.view(batch.size, rows, cols, -1).permute(0, 3, 1, 2).contiguous()

    def forward(self, batch: Batch, config: PillarsConfig | None = None, embedding: bool = True) -> dict[str, Tensor]:
        """The output maps of a batch (see the module notes); ``config`` overrides the grid.

        With ``embedding`` False a separate embedding head is not run over the whole map (``embedding`` is then
        absent from the result; :func:`roi_embeddings_local` runs it around the boxes only).
        """
        x = self.pillar_canvas(batch, config)
        s1 = self.stage1(x)
        s2 = self.stage2(s1)
        up = self.up2(s2)
        feat = self.neck(torch.cat([s1, up], dim=1))
        out = self.head(feat)
        result = {"heatmap": out[:, :1], "regression": out[:, 1:], "features": feat}
        if self.embed is None:
            result["embedding"] = feat
        elif embedding:
            result["embedding"] = self.embed(feat)
        return result


# --------------------------------------------------------------------------------------------------------------- #
# Targets and losses


def build_targets(
    config: PillarsConfig, boxes: Sequence[Tensor], origins_xy: Tensor, max_boxes: int = 64
) -> dict[str, Tensor]:
    """Training targets for a batch.

    Args:
        config: network options.
        boxes: per frame ``(M_b, 7)`` ground-truth boxes in the site frame (floor at z = 0).
        origins_xy: ``(B, 2)`` sensor positions.
        max_boxes: boxes per frame beyond this are ignored.

    Returns:
        ``heatmap (B, 1, H', W')``, ``index (B, K)`` flat cell index, ``mask (B, K)`` valid entries and
        ``regression (B, K, 8)`` targets, with ``K = max(M_b)`` (at least 1).
    """
    rows, cols = config.grid_shape
    rows, cols = rows // 2, cols // 2
    cell = config.output_cell_m
    dev = origins_xy.device
    n = len(boxes)
    k = max(1, min(max_boxes, max((len(b) for b in boxes), default=0)))
    heat = torch.zeros(n, 1, rows, cols, device=dev)
    index = torch.zeros(n, k, dtype=torch.int64, device=dev)
    mask = torch.zeros(n, k, dtype=torch.bool, device=dev)
    reg = torch.zeros(n, k, N_REGRESSION, device=dev)
    gy, gx = torch.meshgrid(torch.arange(rows, device=dev), torch.arange(cols, device=dev), indexing="ij")
    two_sigma2 = 2.0 * config.heatmap_sigma_m**2
    origin0 = torch.tensor(config.grid_min_m, device=dev)
    for b, bx in enumerate(boxes):
        if len(bx) == 0:
            continue
        bx = bx[:max_boxes].to(dev).float()
        uv = (bx[:, :2] - origins_xy[b] - origin0) / cell
        cij = torch.floor(uv).long()
        inside = (cij[:, 0] >= 0) & (cij[:, 0] < cols) & (cij[:, 1] >= 0) & (cij[:, 1] < rows)
        bx, uv, cij = bx[inside], uv[inside], cij[inside]
        if len(bx) == 0:
            continue
        d2 = ((gx[None] - cij[:, 0, None, None]) ** 2 + (gy[None] - cij[:, 1, None, None]) ** 2).float() * cell**2
        g = torch.exp(-d2 / two_sigma2).amax(dim=0)
        flat = cij[:, 1] * cols + cij[:, 0]
        g.view(-1)[flat] = 1.0
        heat[b, 0] = g
        m = len(bx)
        index[b, :m] = flat
        mask[b, :m] = True
        reg[b, :m, 0:2] = uv - cij.float()
        reg[b, :m, 2] = bx[:, 2]
        reg[b, :m, 3:6] = torch.log(bx[:, 3:6].clamp(min=0.05))
        reg[b, :m, 6] = torch.sin(2.0 * bx[:, 6])
        reg[b, :m, 7] = torch.cos(2.0 * bx[:, 6])
    return {"heatmap": heat, "index": index, "mask": mask, "regression": reg}


def focal_loss(logits: Tensor, target: Tensor) -> Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), normalised by the number of centres."""
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p = torch.sigmoid(logits)
    pos = target >= 1.0
    pos_loss = (log_p * (1.0 - p) ** 2)[pos].sum()
    neg_loss = (log_1mp * p**2 * (1.0 - target) ** 4)[~pos].sum()
    n_pos = pos.sum().clamp(min=1)
    return -(pos_loss + neg_loss) / n_pos


#: Weights of the regression channels in the loss (offset x, y; z; log l, w, h; sin, cos of 2 yaw).
REGRESSION_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.25, 0.25)


def detection_loss(
    outputs: dict[str, Tensor], targets: dict[str, Tensor], reg_weight: float = 1.0
) -> dict[str, Tensor]:
    """``total``, ``heatmap`` and ``regression`` losses of a batch."""
    hm = focal_loss(outputs["heatmap"], targets["heatmap"])
    reg_map = outputs["regression"]
    b, c, h, w = reg_map.shape
    flat = reg_map.view(b, c, h * w)
    idx = targets["index"][:, None, :].expand(-1, c, -1)
    pred = flat.gather(2, idx).permute(0, 2, 1)  # (B, K, 8)
    mask = targets["mask"]
    weights = torch.tensor(REGRESSION_WEIGHTS, device=reg_map.device)
    if mask.any():
        err = (pred - targets["regression"]).abs() * weights
        reg = err[mask].sum() / mask.sum().clamp(min=1)
    else:
        reg = reg_map.sum() * 0.0
    return {"total": hm + reg_weight * reg, "heatmap": hm, "regression": reg}


# --------------------------------------------------------------------------------------------------------------- #
# Decoding and ROI embeddings


@dataclass(frozen=True)
class Decoded:
    """Boxes of one frame: ``boxes (M, 7)`` site frame (floor at z = 0) and ``scores (M,)`` probabilities."""

    boxes: Tensor
    scores: Tensor


def decode(
    config: PillarsConfig, outputs: dict[str, Tensor], origins_xy: Tensor, max_boxes: int = 64, min_score: float = 0.01
) -> list[Decoded]:
    """Peaks of the heatmap (3x3 local maxima), at most ``max_boxes`` per frame with score >= ``min_score``."""
    heat = torch.sigmoid(outputs["heatmap"])
    peaks = heat == F.max_pool2d(heat, 3, stride=1, padding=1)
    heat = heat * peaks
    b, _, h, w = heat.shape
    k = min(max_boxes, h * w)
    scores, idx = heat.view(b, -1).topk(k, dim=1)
    reg = outputs["regression"].reshape(b, N_REGRESSION, h * w)
    cell = config.output_cell_m
    origin0 = torch.tensor(config.grid_min_m, device=heat.device)
    out: list[Decoded] = []
    for i in range(b):
        keep = scores[i] >= min_score
        s, ix = scores[i][keep], idx[i][keep]
        r = reg[i][:, ix].T  # (M, 8)
        col = (ix % w).float()
        row = torch.div(ix, w, rounding_mode="floor").float()
        x = origins_xy[i, 0] + origin0[0] + (col + r[:, 0].clamp(0.0, 1.0)) * cell
        y = origins_xy[i, 1] + origin0[1] + (row + r[:, 1].clamp(0.0, 1.0)) * cell
        size = torch.exp(r[:, 3:6].clamp(_LOG_SIZE_MIN, _LOG_SIZE_MAX))
        yaw = 0.5 * torch.atan2(r[:, 6], r[:, 7])
        yaw = torch.where(yaw <= -torch.pi / 2, yaw + torch.pi, yaw)
        boxes = torch.stack([x, y, r[:, 2], size[:, 0], size[:, 1], size[:, 2], yaw], dim=1)
        out.append(Decoded(boxes, s))
    return out


def roi_features(
    config: PillarsConfig,
    feature_map: Tensor,
    boxes: Tensor,
    origin_xy: Tensor,
    feature_mean: Tensor | None = None,
    grid: int = 3,
    scale: float = 1.0,
    normalise: bool = True,
) -> Tensor:
    """BEV ROI embedding of each box: bilinear samples on a ``grid x grid`` lattice inside the box footprint.

    Args:
        config: network options (grid geometry).
        feature_map: ``(F, H', W')`` features of one frame.
        boxes: ``(M, 7)`` boxes in the site frame.
        origin_xy: ``(2,)`` the frame's sensor position.
        feature_mean: ``(F,)`` subtracted from the averaged samples before normalising, or None.
        grid: lattice points per side.
        scale: footprint scale (above 1 adds context around the box).
        normalise: subtract ``feature_mean`` and L2-normalise (False gives the raw averages).

    Returns:
        ``(M, F)`` embeddings, L2-normalised unless ``normalise`` is False.
    """
    f, h, w = feature_map.shape
    m = boxes.shape[0]
    if m == 0:
        return feature_map.new_zeros((0, f))
    dev = feature_map.device
    t = (torch.arange(grid, device=dev, dtype=feature_map.dtype) + 0.5) / grid - 0.5
    u, v = torch.meshgrid(t, t, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)  # (G,) fractions of length / width
    length = boxes[:, 3:4] * scale
    width = boxes[:, 4:5] * scale
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    lu, wv = u[None] * length, v[None] * width  # (M, G)
    x = boxes[:, 0:1] + lu * cos - wv * sin
    y = boxes[:, 1:2] + lu * sin + wv * cos
    cell = config.output_cell_m
    ox = origin_xy[0] + config.grid_min_m[0]
    oy = origin_xy[1] + config.grid_min_m[1]
    gx = (x - ox) / (w * cell) * 2.0 - 1.0
    gy = (y - oy) / (h * cell) * 2.0 - 1.0
    sample_grid = torch.stack([gx, gy], dim=-1)[None]  # (1, M, G, 2)
    sampled = F.grid_sample(feature_map[None], sample_grid, mode="bilinear", align_corners=False)  # (1, F, M, G)
    emb = sampled[0].mean(dim=2).T  # (M, F)
    if not normalise:
        return emb
    if feature_mean is not None:
        emb = emb - feature_mean[None]
    return F.normalize(emb, dim=1, eps=1e-9)


def _roi_points(
    config: PillarsConfig, boxes: Tensor, origin_xy: Tensor, grid: int, scale: float
) -> tuple[Tensor, Tensor]:
    """Lattice points inside each box footprint in output-map pixel units (pixel ``i`` centred at ``i``)."""
    t = (torch.arange(grid, device=boxes.device, dtype=boxes.dtype) + 0.5) / grid - 0.5
    u, v = torch.meshgrid(t, t, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    lu, wv = u[None] * boxes[:, 3:4] * scale, v[None] * boxes[:, 4:5] * scale
    x = boxes[:, 0:1] + lu * cos - wv * sin
    y = boxes[:, 1:2] + lu * sin + wv * cos
    cell = config.output_cell_m
    px = (x - origin_xy[0] - config.grid_min_m[0]) / cell - 0.5
    py = (y - origin_xy[1] - config.grid_min_m[1]) / cell - 0.5
    return px, py


def roi_embeddings_local(
    config: PillarsConfig,
    feature_map: Tensor,
    head: nn.Module,
    boxes: Tensor,
    origin_xy: Tensor,
    feature_mean: Tensor | None = None,
    grid: int = 3,
    scale: float = 1.0,
) -> Tensor:
    """The same as ``roi_features(config, head(feature_map), ...)``, running ``head`` only on patches around boxes.

    ``head`` must be a per-pixel network with at most a 3x3 receptive field (one 3x3 convolution, then 1x1 layers,
    batch norms folded or in eval mode). Each patch is cut with a margin of two pixels around the box's lattice and
    the head's output outside the map is zeroed, so the result matches the full-map computation.
    """
    _, h, w = feature_map.shape
    m = boxes.shape[0]
    if m == 0:
        out_ch = int(head(feature_map[None, :, :1, :1]).shape[1])
        return feature_map.new_zeros((0, out_ch))
    px, py = _roi_points(config, boxes, origin_xy, grid, scale)
    cx = torch.round(px.mean(dim=1)).long()
    cy = torch.round(py.mean(dim=1)).long()
    reach = torch.maximum((px - cx[:, None]).abs().amax(), (py - cy[:, None]).abs().amax())
    r = int(torch.ceil(reach).item()) + 2
    size = 2 * r + 1
    padded = F.pad(feature_map, (r, r, r, r))
    valid = F.pad(torch.ones(1, h, w, device=feature_map.device, dtype=feature_map.dtype), (r, r, r, r))
    # The patch of box k covers map rows cy-r .. cy+r, i.e. padded rows cy .. cy+2r (centres clamped to the map).
    cyc = cy.clamp(0, h - 1)
    cxc = cx.clamp(0, w - 1)
    offs = torch.arange(size, device=feature_map.device)
    rows = cyc[:, None] + offs[None]  # (M, size) padded row indices
    cols = cxc[:, None] + offs[None]
    patches = padded[:, rows[:, :, None], cols[:, None, :]].permute(1, 0, 2, 3)  # (M, F, size, size)
    mask = valid[:, rows[:, :, None], cols[:, None, :]].permute(1, 0, 2, 3)  # (M, 1, size, size)
    emb_map = head(patches) * mask
    # Lattice points in patch pixel units: patch pixel j is map pixel (c - r + j).
    gx = (px - (cxc[:, None] - r).to(px.dtype) + 0.5) / size * 2.0 - 1.0
    gy = (py - (cyc[:, None] - r).to(py.dtype) + 0.5) / size * 2.0 - 1.0
    sample_grid = torch.stack([gx, gy], dim=-1)[:, None]  # (M, 1, G, 2)
    sampled = F.grid_sample(emb_map, sample_grid, mode="bilinear", align_corners=False)  # (M, E, 1, G)
    emb = sampled[:, :, 0].mean(dim=2)
    if feature_mean is not None:
        emb = emb - feature_mean[None]
    return F.normalize(emb, dim=1, eps=1e-9)
