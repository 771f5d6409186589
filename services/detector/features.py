"""Point-based re-identification descriptor per cluster (all clusters at once).

Blocks (each weighted, then the whole vector is L2-normalised):

* height profile: share of the cluster's points in each of ``n_bands`` height bands from the floor to
  ``profile_top_m`` (square-rooted, so dense bands do not dominate);
* width per band: the BEV spread (twice the square root of the largest covariance eigenvalue) of each band, metres;
* intensity histogram: share of points in ``n_intensity_bins`` bins over ``[0, intensity_max]``, square-rooted;
* dimensions: height, major and minor extent, metres.

Each block is centred on a generic person (``centre_*`` options) before normalising, so that the cosine between
two descriptors measures how a person differs from the average person, rather than how any two people agree.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


class FeatureConfig(BaseModel):
    """Options of the re-ID descriptor."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="Compute descriptors (DetectionFrame.features); off leaves them None.")
    n_bands: int = Field(8, ge=2, le=32, description="Height bands of the profile and width blocks.")
    profile_top_m: float = Field(2.0, gt=0.5, le=4.0, description="Top of the highest band above the floor, m.")
    n_intensity_bins: int = Field(8, ge=2, le=64, description="Bins of the intensity histogram.")
    intensity_max: float = Field(
        255.0, gt=0.0, description="Intensity at the top of the histogram (255 for Hesai, 1 for KITTI)."
    )
    weight_profile: float = Field(1.0, ge=0.0, description="Weight of the height profile block.")
    weight_width: float = Field(1.0, ge=0.0, description="Weight of the width-per-band block (per metre).")
    weight_intensity: float = Field(1.0, ge=0.0, description="Weight of the intensity histogram block.")
    weight_dims: float = Field(1.0, ge=0.0, description="Weight of the dimensions block (per metre).")
    centre_width_m: float = Field(0.4, ge=0.0, le=2.0, description="Width of a generic person per band, metres.")
    centre_height_m: float = Field(1.7, ge=0.0, le=3.0, description="Height of a generic person, metres.")
    centre_major_m: float = Field(0.55, ge=0.0, le=3.0, description="Major extent of a generic person, metres.")
    centre_minor_m: float = Field(0.3, ge=0.0, le=3.0, description="Minor extent of a generic person, metres.")

    @property
    def dim(self) -> int:
        """Length of a descriptor."""
        return 2 * self.n_bands + self.n_intensity_bins + 3


def describe(
    xy: F32,
    height_m: F32,
    intensity: F32,
    labels: I64,
    k: int,
    dims_m: F32,
    config: FeatureConfig,
) -> F32:
    """``(k, config.dim)`` L2-normalised descriptors.

    Args:
        xy: ``(n, 2)`` site positions of the clustered points.
        height_m: ``(n,)`` heights above the floor.
        intensity: ``(n,)`` intensities.
        labels: ``(n,)`` cluster ids (0 .. k-1).
        k: number of clusters.
        dims_m: ``(k, 3)`` height, major and minor extent per cluster, metres.
        config: descriptor options.
    """
    nb = config.n_bands
    band = np.clip((height_m / (config.profile_top_m / nb)).astype(np.int64), 0, nb - 1)
    key = labels * nb + band
    kb = k * nb
    cnt = np.bincount(key, minlength=kb).astype(np.float64)
    total = np.maximum(np.bincount(labels, minlength=k).astype(np.float64), 1.0)
    profile = np.sqrt(cnt.reshape(k, nb) / total[:, None])
    profile -= 1.0 / np.sqrt(nb)

    x = xy[:, 0].astype(np.float64)
    y = xy[:, 1].astype(np.float64)
    safe = np.maximum(cnt, 1.0)
    mx = np.bincount(key, x, kb) / safe
    my = np.bincount(key, y, kb) / safe
    dx = x - mx[key]
    dy = y - my[key]
    sxx = np.bincount(key, dx * dx, kb) / safe
    syy = np.bincount(key, dy * dy, kb) / safe
    sxy = np.bincount(key, dx * dy, kb) / safe
    tr = 0.5 * (sxx + syy)
    lam = tr + np.sqrt(np.maximum(tr * tr - (sxx * syy - sxy * sxy), 0.0))
    width = (2.0 * np.sqrt(np.maximum(lam, 0.0))).reshape(k, nb)
    width = np.where(cnt.reshape(k, nb) > 0, width - config.centre_width_m, 0.0)

    ni = config.n_intensity_bins
    ibin = np.clip((intensity.astype(np.float64) / config.intensity_max * ni).astype(np.int64), 0, ni - 1)
    hist = np.bincount(labels * ni + ibin, minlength=k * ni).astype(np.float64).reshape(k, ni)
    hist = np.sqrt(hist / total[:, None]) - 1.0 / np.sqrt(ni)

    centre = np.array([config.centre_height_m, config.centre_major_m, config.centre_minor_m])
    dims = dims_m.astype(np.float64) - centre

    feat = np.concatenate(
        [
            config.weight_profile * profile,
            config.weight_width * width,
            config.weight_intensity * hist,
            config.weight_dims * dims,
        ],
        axis=1,
    )
    norm = np.linalg.norm(feat, axis=1, keepdims=True)
    out: F32 = (feat / np.maximum(norm, 1e-9)).astype(np.float32)
    return out
