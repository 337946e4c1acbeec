"""Bird's-eye rasters of a scene for the raster encoders (torch, vectorised, no pixel loops).

An image is a `RasterSpec`: `size` x `size` pixels of `resolution` metres in some frame (the scene
frame, or an agent's frame for a patch); pixel `[row, col]` has its centre at
`x = x_min + (col + 0.5) * resolution`, `y = y_min + (row + 0.5) * resolution` (columns run
along +x, rows along +y).

Channels (`CHANNELS`):

- `map_raster`, once per scene: lane centrelines (the lane segments of
  `tpp.learning.frames`, densified and scattered onto their pixels), their unit travel
  direction (cos, sin; summed per pixel, then normalised) and the drivable area, taken as the
  pixels within `LANE_HALF_WIDTH` of a centreline (a max-pool of the centreline image: the
  windows keep lanes, not road polygons).
- `paint_boxes`: oriented boxes filled by a points-in-box test on the `K` x `K` pixels around
  each box (`K` from the largest box), scattered into the image: agents at the history steps
  `HIST_STEPS`, and the ego's own history likewise in separate channels.

`crop_patches` resamples a scene image into agent-centric patches rotated to each agent's heading
(`grid_sample`, bilinear); `sample_at` reads a feature map at points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn import functional as F

LANE_HALF_WIDTH = 1.75  # [m]
DENSIFY = 4  # points per lane-segment piece (pieces are 2 m)
HIST_STEPS = (-10, -5, -1)  # history rows painted (0.9 s ago, 0.4 s ago, now)
MAP_CHANNELS = ("drivable", "centreline", "lane_cos", "lane_sin")
CHANNELS = (
    *MAP_CHANNELS,
    *(f"agents_t{t + 1}" for t in HIST_STEPS),
    *(f"ego_t{t + 1}" for t in HIST_STEPS),
)


@dataclass(frozen=True)
class RasterSpec:
    """A square pixel grid: `size` pixels a side, `resolution` [m/px], lower corner `x_min`,
    `y_min` [m] in its frame."""

    size: int
    resolution: float
    x_min: float
    y_min: float

    def __post_init__(self) -> None:
        if self.size < 1 or self.resolution <= 0:
            raise ValueError(f"RasterSpec needs size >= 1 and resolution > 0, got {self}")

    @property
    def extent(self) -> float:
        """[m] the side length."""
        return self.size * self.resolution

    def centres(self, device: torch.device | str = "cpu") -> Tensor:
        """`(size, size, 2)` pixel centres `[x, y]` [m], indexed `[row, col]`, on `device`."""
        axis = (torch.arange(self.size, dtype=torch.float32, device=device) + 0.5) * self.resolution
        y, x = torch.meshgrid(axis + self.y_min, axis + self.x_min, indexing="ij")
        return torch.stack([x, y], -1)

    def normalised(self, xy: Tensor) -> Tensor:
        """Points `(..., 2)` [m] as `grid_sample` coordinates (-1, 1 the outer pixel edges)."""
        lower = xy.new_tensor([self.x_min, self.y_min])
        return (xy - lower) / self.extent * 2.0 - 1.0


def _scatter(num_images: int, spec: RasterSpec, row: Tensor, col: Tensor, image: Tensor):
    """Flat indices into `num_images` images for pixels `row`, `col`, image index `image` (all
    broadcast), and whether each lies inside its image."""
    inside = (row >= 0) & (row < spec.size) & (col >= 0) & (col < spec.size)
    flat = (image * spec.size + row.clamp(0, spec.size - 1)) * spec.size + col.clamp(
        0, spec.size - 1
    )
    return flat, inside


def map_raster(points: Tensor, valid: Tensor, spec: RasterSpec) -> Tensor:
    """Lane segments `points` `(W, L, P, 2)` (scene frame) with `valid` `(W, L)` to map images
    `(W, 4, size, size)`: drivable, centreline, lane direction cos and sin (see the module)."""
    num_scenes = points.shape[0]
    start, end = points[:, :, :-1], points[:, :, 1:]  # (W, L, P-1, 2)
    step = end - start
    direction = step / step.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    fraction = (torch.arange(DENSIFY, dtype=points.dtype, device=points.device) / DENSIFY).view(
        -1, 1
    )
    dense = start.unsqueeze(-2) + fraction * step.unsqueeze(-2)  # (W, L, P-1, DENSIFY, 2)
    col = torch.floor((dense[..., 0] - spec.x_min) / spec.resolution).long()
    row = torch.floor((dense[..., 1] - spec.y_min) / spec.resolution).long()
    image = torch.arange(num_scenes, device=row.device).view(-1, 1, 1, 1).expand_as(row)
    flat, inside = _scatter(num_scenes, spec, row, col, image)
    inside &= valid[:, :, None, None] & (step.norm(dim=-1) > 1e-6).unsqueeze(-1)
    flat = flat[inside]
    pixels = num_scenes * spec.size * spec.size
    centreline = points.new_zeros(pixels)
    centreline[flat] = 1.0
    heading = points.new_zeros(pixels, 2)
    heading.index_put_(
        (flat,), direction.unsqueeze(-2).expand(*inside.shape, 2)[inside], accumulate=True
    )
    heading = heading / heading.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    shape = (num_scenes, 1, spec.size, spec.size)
    centreline = centreline.view(shape)
    radius = max(round(LANE_HALF_WIDTH / spec.resolution), 0)
    drivable = F.max_pool2d(centreline, 2 * radius + 1, stride=1, padding=radius)
    heading = heading.view(num_scenes, spec.size, spec.size, 2).permute(0, 3, 1, 2)
    return torch.cat([drivable, centreline, heading], 1)


def paint_boxes(
    poses: Tensor, extent: Tensor, valid: Tensor, spec: RasterSpec, num_images: int
) -> Tensor:
    """Occupancy images `(num_images, size, size)` (1 inside any box, else 0) of boxes with
    centre and heading `poses` `(num_images, N, 4)` `[x, y, v, yaw]`, `extent` `(num_images, N,
    2)` `[length, width]` [m] (at least one pixel each) and `valid` `(num_images, N)`."""
    out = poses.new_zeros(num_images * spec.size * spec.size)
    if poses.shape[1] == 0 or not bool(valid.any()):
        return out.view(num_images, spec.size, spec.size)
    extent = extent.clamp(min=spec.resolution)
    half_diagonal = float((extent.masked_fill(~valid.unsqueeze(-1), 0.0) / 2).norm(dim=-1).max())
    reach = math.ceil(half_diagonal / spec.resolution) + 1
    offset = torch.arange(-reach, reach + 1, device=poses.device)
    col0 = torch.floor((poses[..., 0] - spec.x_min) / spec.resolution).long()  # (I, N)
    row0 = torch.floor((poses[..., 1] - spec.y_min) / spec.resolution).long()
    row = row0[..., None, None] + offset.view(-1, 1)  # (I, N, K, 1)
    col = col0[..., None, None] + offset.view(1, -1)  # (I, N, 1, K)
    x = spec.x_min + (col + 0.5) * spec.resolution - poses[..., 0, None, None]
    y = spec.y_min + (row + 0.5) * spec.resolution - poses[..., 1, None, None]
    cos = torch.cos(poses[..., 3])[..., None, None]
    sin = torch.sin(poses[..., 3])[..., None, None]
    along = cos * x + sin * y  # (I, N, K, K) the pixel centre in the box frame
    across = -sin * x + cos * y
    is_in = (along.abs() <= extent[..., 0, None, None] / 2) & (
        across.abs() <= extent[..., 1, None, None] / 2
    )
    image = torch.arange(num_images, device=poses.device).view(-1, 1, 1, 1)
    flat, inside = _scatter(num_images, spec, row, col, image)
    is_in &= inside & valid[..., None, None]
    out[flat.expand_as(is_in)[is_in]] = 1.0
    return out.view(num_images, spec.size, spec.size)


def history_channels(hist: Tensor, hist_valid: Tensor, extent: Tensor, spec: RasterSpec) -> Tensor:
    """Box images `(C, len(HIST_STEPS), size, size)` of every track of `hist` `(C, N, H, 4)`
    (`hist_valid` `(C, N, H)`, `extent` `(C, N, 2)`) at the history rows `HIST_STEPS`, all
    steps painted in one batch."""
    c, n = hist.shape[:2]
    steps = list(HIST_STEPS)
    poses = hist[:, :, steps].transpose(1, 2).reshape(c * len(steps), n, 4)
    valid = hist_valid[:, :, steps].transpose(1, 2).reshape(c * len(steps), n)
    extent = extent.unsqueeze(1).expand(c, len(steps), n, 2).reshape(c * len(steps), n, 2)
    boxes = paint_boxes(poses, extent, valid, spec, c * len(steps))
    return boxes.view(c, len(steps), spec.size, spec.size)


def scene_raster(
    map_image: Tensor,
    hist: Tensor,
    hist_valid: Tensor,
    extent: Tensor,
    ego_hist: Tensor,
    ego_hist_valid: Tensor,
    ego_extent: Tensor,
    spec: RasterSpec,
) -> Tensor:
    """`(C, len(CHANNELS), size, size)`: the map images `(C, 4, size, size)` of each context's
    scene, then the agents' boxes (`hist` `(C, A, H, 4)`, `hist_valid`, `extent` `(C, A, 2)`)
    and the ego's (`ego_hist` `(C, H, 4)`, `ego_hist_valid` `(C, H)`, `ego_extent` `(C, 2)`)
    at the history rows `HIST_STEPS`."""
    agents = history_channels(hist, hist_valid, extent, spec)
    ego = history_channels(
        ego_hist.unsqueeze(1), ego_hist_valid.unsqueeze(1), ego_extent.unsqueeze(1), spec
    )
    return torch.cat([map_image, agents, ego], 1)


def crop_patches(image: Tensor, poses: Tensor, spec: RasterSpec, patch: RasterSpec) -> Tensor:
    """Agent-centric patches `(C, N, channels, patch.size, patch.size)` of scene images `image`
    `(C, channels, size, size)` (laid out by `spec`), one per pose `(C, N, 4)`: `patch` is laid
    out in the pose's frame (x along its heading), sampled bilinearly (zero outside)."""
    c, n = poses.shape[:2]
    local = patch.centres(poses.device).view(1, 1, -1, 2)  # (1, 1, P*P, 2) in the agent frame
    cos = torch.cos(poses[..., 3])[..., None]
    sin = torch.sin(poses[..., 3])[..., None]
    x = poses[..., 0, None] + cos * local[..., 0] - sin * local[..., 1]  # (C, N, P*P)
    y = poses[..., 1, None] + sin * local[..., 0] + cos * local[..., 1]
    grid = spec.normalised(torch.stack([x, y], -1))  # (C, N, P*P, 2)
    grid = grid.view(c, n * patch.size, patch.size, 2)  # all patches of a context stacked
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    sampled = sampled.view(c, image.shape[1], n, patch.size, patch.size)
    return sampled.transpose(1, 2)


def sample_at(features: Tensor, xy: Tensor, spec: RasterSpec) -> Tensor:
    """Feature maps `(C, F, h, w)` covering `spec`'s area, read bilinearly at points `xy`
    `(C, N, 2)` [m]: `(C, N, F)` (zero outside)."""
    grid = spec.normalised(xy).unsqueeze(2)  # (C, N, 1, 2)
    sampled = F.grid_sample(
        features, grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return sampled.squeeze(-1).transpose(1, 2)
