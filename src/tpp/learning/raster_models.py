"""Raster scene encoders on the shared heads of `tpp.learning.model.StageModel`.

Both read the lane map as an image (`tpp.learning.raster.map_raster`, once per scene) and the
agents' and the ego's history as boxes painted on it (`scene_raster`); both end in the same
ego conditioning, discrete joint-mode head (a discrete latent: its learned prior predicts; the
shipped checkpoints are trained as a discrete CVAE with a recognition head that reads the true
future, `ModelConfig.latent_posterior`), control decoder and unicycle as `BehaviorModel`, and
predict stage by stage with `StageModel.advance`, so stage `k` sees the ego only up to stage `k`
(its segment enters `decode`; the image holds its past only).

- `RasterModel` (the paper appendix's rasterized model): at the first stage a patch per agent
  and for the ego, rotated to its heading (`crop_patches`), goes through a small ResNet; the
  patch feature is joined with the token's state and history, and a transformer passes messages
  among the agents and the ego (`social_attention`). Later stages roll the patch features forward
  (`StageOutput.features` -> `ContextBatch.features`) with the pose where the patch was taken,
  and re-encode only the moved states: the new pose in the patch's frame and the new history.
- `PredictionNetModel` (PredictionNet-style): the whole scene on one ego-centred image, a UNet,
  each token's feature read at its position (bilinear `sample_at`) and joined with its state;
  every stage re-rasterizes the image from the history that `advance` moved forward with the
  previous stage's prediction.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from tpp.learning.config import ModelConfig
from tpp.learning.model import (
    STATIC_FEATURES,
    BehaviorModel,
    ContextBatch,
    MapBatch,
    RelativeAttention,
    StageModel,
    mlp,
    relative_pose,
    social_attention,
    token_inputs,
)
from tpp.learning.raster import (
    CHANNELS,
    RasterSpec,
    crop_patches,
    map_raster,
    sample_at,
    scene_raster,
)

RASTER_SCENE = RasterSpec(size=128, resolution=1.0, x_min=-48.0, y_min=-64.0)
RASTER_PATCH = RasterSpec(size=32, resolution=1.0, x_min=-8.0, y_min=-16.0)  # agent frame
PREDICTIONNET_SCENE = RasterSpec(size=64, resolution=1.0, x_min=-16.0, y_min=-32.0)
UNET_FEATURES = 32  # channels of the UNet's output


class ResBlock(nn.Module):
    """Two 3x3 convolutions with a skip connection: `(N, c, h, w)` -> same."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


def _down(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.ReLU())


class PatchResNet(nn.Module):
    """Patches `(N, channels, P, P)` -> `(N, d)`: three stride-2 stages (16, 32, 64 channels, a
    residual block on the second), flattened so the feature keeps where things are."""

    def __init__(self, channels: int, patch: int, hidden: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_down(channels, 16), _down(16, 32), ResBlock(32), _down(32, 64))
        self.out = nn.Linear(64 * (patch // 8) ** 2, hidden)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.body(x).flatten(1))


class UNet(nn.Module):
    """Images `(N, channels, S, S)` -> features `(N, out, S / 2, S / 2)`: encoder at 1/2, 1/4,
    1/8 resolution, decoder back to 1/2 with skip connections."""

    def __init__(self, channels: int, out: int) -> None:
        super().__init__()
        self.enc1 = nn.Sequential(_down(channels, 16), ResBlock(16))  # 1/2
        self.enc2 = nn.Sequential(_down(16, 32), ResBlock(32))  # 1/4
        self.enc3 = nn.Sequential(_down(32, 64), ResBlock(64))  # 1/8
        self.dec2 = nn.Sequential(nn.Conv2d(64 + 32, 32, 3, padding=1), nn.ReLU())
        self.dec1 = nn.Conv2d(32 + 16, out, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([F.interpolate(e3, scale_factor=2.0), e2], 1))
        return self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0), e1], 1))


def _config(config: ModelConfig | None, architecture: str) -> ModelConfig:
    config = ModelConfig(architecture=architecture) if config is None else config
    if config.architecture != architecture:
        raise ValueError(
            f"a {architecture} model needs ModelConfig.architecture={architecture!r}, "
            f"got {config.architecture!r}"
        )
    return config


def _raster(ctx: ContextBatch, map_images: Tensor, spec: RasterSpec) -> Tensor:
    """`(C, len(CHANNELS), S, S)` each context's scene image (the map of its scene)."""
    return scene_raster(
        map_images[ctx.scene],
        ctx.hist,
        ctx.hist_valid,
        ctx.extent,
        ctx.ego_hist,
        ctx.ego_hist_valid,
        ctx.ego_extent,
        spec,
    )


class RasterModel(StageModel):
    """Agent-centric patches, ResNet, transformer among agents (see the module docstring)."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__(_config(config, "raster"))
        config, d = self.config, self.config.hidden
        self.patch_encoder = PatchResNet(len(CHANNELS), RASTER_PATCH.size, d)
        self.state_encoder = mlp([STATIC_FEATURES + 5 + 6 * config.num_hist, d, d])
        self.fuse = mlp([2 * d, d, d])
        self.fuse_norm = nn.LayerNorm(d)
        self.stage_embedding = nn.Embedding(8, d)
        self.social = nn.ModuleList(
            RelativeAttention(d, 6, config.num_heads, config.dropout)
            for _ in range(config.num_social_layers)
        )
        self.build_heads()

    def encode_map(self, maps: MapBatch) -> Tensor:
        """`(W, 4, S, S)` map images in the scene frame."""
        return map_raster(maps.points, maps.valid, RASTER_SCENE)

    def encode(
        self, ctx: ContextBatch, maps: MapBatch, map_tokens: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Tokens `(C, A + 1, d)` and the rolled-forward features `(C, A + 1, d + 4)`: the
        patch feature and the pose `[x, y, v, yaw]` where the patch was taken."""
        tokens = token_inputs(ctx)
        if ctx.features is None:
            image = _raster(ctx, map_tokens, RASTER_SCENE)
            patches = crop_patches(image, tokens.current, RASTER_SCENE, RASTER_PATCH)
            c, n = patches.shape[:2]
            is_valid = tokens.valid.reshape(-1)  # only present tokens' patches are encoded
            patch_feature = patches.new_zeros(c * n, self.config.hidden)
            patch_feature[is_valid] = self.patch_encoder(patches.flatten(0, 1)[is_valid])
            features = torch.cat([patch_feature.view(c, n, -1), tokens.current], -1)
        else:
            features = ctx.features
        d = self.config.hidden
        patch_feature, anchor = features[..., :d], features[..., d:]
        moved = relative_pose(tokens.current, anchor)  # (C, A+1, 5) since the patch was taken
        state = self.state_encoder(torch.cat([tokens.static, moved, tokens.steps.flatten(-2)], -1))
        token = self.fuse_norm(patch_feature + self.fuse(torch.cat([patch_feature, state], -1)))
        token = token + self.stage_embedding.weight[ctx.stage]
        return social_attention(self.social, token, tokens.current, tokens.valid), features


class PredictionNetModel(StageModel):
    """One scene image, a UNet, features read at the agents (see the module docstring)."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__(_config(config, "predictionnet"))
        config, d = self.config, self.config.hidden
        self.unet = UNet(len(CHANNELS), UNET_FEATURES)
        self.state_encoder = mlp([STATIC_FEATURES + 6 * config.num_hist, d, d])
        self.fuse = mlp([UNET_FEATURES + d, d, d])
        self.fuse_norm = nn.LayerNorm(d)
        self.stage_embedding = nn.Embedding(8, d)
        self.build_heads()

    def encode_map(self, maps: MapBatch) -> Tensor:
        """`(W, 4, S, S)` map images in the scene frame."""
        return map_raster(maps.points, maps.valid, PREDICTIONNET_SCENE)

    def encode_context(self, ctx: ContextBatch, maps: MapBatch, map_tokens: Tensor) -> Tensor:
        """`(C, A + 1, d)`: the agents' tokens, then the ego's."""
        tokens = token_inputs(ctx)
        image = _raster(ctx, map_tokens, PREDICTIONNET_SCENE)
        feature_map = self.unet(image)  # (C, UNET_FEATURES, S/2, S/2), the same area
        pixel_feature = sample_at(feature_map, tokens.current[..., :2], PREDICTIONNET_SCENE)
        state = self.state_encoder(torch.cat([tokens.static, tokens.steps.flatten(-2)], -1))
        token = self.fuse_norm(state + self.fuse(torch.cat([pixel_feature, state], -1)))
        token = token + self.stage_embedding.weight[ctx.stage]
        return token * tokens.valid.unsqueeze(-1).to(token.dtype)


def make_model(config: ModelConfig | None = None) -> StageModel:
    """A fresh model of `config.architecture`: "behavior" (`BehaviorModel`, vector encoder),
    "raster" (`RasterModel`) or "predictionnet"
    (`PredictionNetModel`)."""
    config = ModelConfig() if config is None else config
    if config.architecture == "behavior":
        return BehaviorModel(config)
    return {"raster": RasterModel, "predictionnet": PredictionNetModel}[config.architecture](config)
