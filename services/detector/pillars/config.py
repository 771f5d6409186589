"""Options of the pillar network: BEV grid, point features and layer widths (saved with the weights)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class PillarsConfig(BaseModel):
    """The network and its BEV grid. Stored in every checkpoint, so a model is rebuilt exactly as trained.

    The grid is square around the sensor's position in the site frame (points are first mapped to the site frame
    with the sensor pose, so the grid is gravity-aligned and the floor is at ``floor_z_m``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    grid_min_m: tuple[float, float] = Field(
        (-20.0, -20.0), description="Lower (x, y) corner of the BEV grid relative to the sensor's site position, m."
    )
    grid_max_m: tuple[float, float] = Field(
        (20.0, 20.0), description="Upper (x, y) corner of the BEV grid relative to the sensor's site position, m."
    )
    pillar_size_m: float = Field(0.16, gt=0.02, le=1.0, description="Side of one pillar (BEV cell), m.")
    z_min_m: float = Field(-0.3, ge=-5.0, le=5.0, description="Lowest point height above the floor kept, m.")
    z_max_m: float = Field(2.6, ge=0.5, le=10.0, description="Highest point height above the floor kept, m.")
    intensity_scale: float = Field(
        255.0, gt=0.0, description="Intensity is divided by this (255 for Hesai, 1 for KITTI reflectance)."
    )
    use_intensity: bool = Field(True, description="Feed the point intensity to the pillar encoder.")
    range_scale_m: float = Field(20.0, gt=0.0, description="Horizontal range from the sensor is divided by this, m.")
    pillar_channels: int = Field(32, ge=4, le=256, description="Width of the pillar features.")
    backbone_channels: tuple[int, int] = Field(
        (32, 64), description="Widths of the two backbone stages (strides 2 and 4)."
    )
    feature_channels: int = Field(
        32, ge=4, le=256, description="Width of the BEV map shared by the head and ROI features."
    )
    embedding_channels: int = Field(
        0,
        ge=0,
        le=256,
        description="Width of a separate re-ID embedding map (a small head trained for identity); 0 = the ROI "
        "embedding reads the shared BEV map.",
    )
    heatmap_sigma_m: float = Field(0.25, gt=0.02, le=2.0, description="Gaussian radius of the target heatmap, m.")

    @model_validator(mode="after")
    def _check(self) -> PillarsConfig:
        for lo, hi in zip(self.grid_min_m, self.grid_max_m, strict=True):
            if hi - lo < 4 * self.pillar_size_m:
                raise ValueError("grid_max_m - grid_min_m must span at least 4 pillars on each axis")
        if self.z_max_m <= self.z_min_m:
            raise ValueError("z_max_m must be above z_min_m")
        return self

    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(rows along y, columns along x)`` of the pillar grid, rounded up to a multiple of 4."""
        nx = round((self.grid_max_m[0] - self.grid_min_m[0]) / self.pillar_size_m)
        ny = round((self.grid_max_m[1] - self.grid_min_m[1]) / self.pillar_size_m)
        return (-(-ny // 4) * 4, -(-nx // 4) * 4)

    @property
    def output_cell_m(self) -> float:
        """Side of one cell of the output heatmap (stride 2), m."""
        return 2.0 * self.pillar_size_m
