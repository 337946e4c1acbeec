"""The learned model's settings, torch-free so the command line can read and show them.

`TrainSettings` is the root that `tpp train` reads: `--set train.learning_rate=1e-3`,
`--set model.hidden=32`, `--set windows.stride=4`, or a TOML file with `[train]`, `[model]` and
`[windows]` tables (`tpp.settings`); `ARCHITECTURE_SETTINGS` are the defaults that differ per
scene encoder. `PredictEvalSettings` is the root that `tpp predict-eval` reads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from tpp.config import PredictorConfig, check_device_name

MODEL_VERSION = 1
EGO_SAMPLES = (0, 2, 4, 6, 8, 10)  # rows of the ego's stage segment the conditioning reads
ARCHITECTURES = (
    "behavior",
    "raster",
    "predictionnet",
)  # see `tpp.learning.raster_models.make_model`


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the model; a checkpoint only loads into the same configuration."""

    hidden: int = 64
    num_modes: int = 4  # B, joint modes per stage
    num_heads: int = 4
    num_social_layers: int = 1
    num_hist: int = 10  # steps of history, the last one now
    stage_steps: int = 10  # steps per stage
    dt: float = 0.1  # [s]
    gaussian_dim: int = 8  # the Gaussian-latent variant's latent size
    architecture: str = "behavior"  # one of ARCHITECTURES: the scene encoder
    latent_posterior: bool = False  # a recognition head q(mode | context, future): a CVAE
    base_head: bool = True  # a per-agent base motion that every mode offsets (`decode`)
    leader_features: bool = True  # each token reads the gap and speed of the road user ahead
    turn_prior: bool = True  # yaw rates hold a learnt share of the agent's own now (`turn_shift`)
    dropout: float = 0.2  # on the attention layers' residual branches and the agent tokens
    version: int = MODEL_VERSION

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ValueError(
                f"ModelConfig.architecture must be one of {ARCHITECTURES}, "
                f"got {self.architecture!r}"
            )
        if self.hidden % self.num_heads:
            raise ValueError(
                f"ModelConfig.hidden={self.hidden} must be a multiple of num_heads={self.num_heads}"
            )
        if self.num_modes < 1:
            raise ValueError(f"ModelConfig.num_modes must be >= 1, got {self.num_modes}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.stage_steps < max(EGO_SAMPLES):
            raise ValueError(f"ModelConfig.stage_steps must be >= {max(EGO_SAMPLES)}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings. `minutes` bounds the wall time of the loop (data building aside);
    `max_steps` stops earlier when given. `device`: where the model trains ("cpu", "cuda" or
    "cuda:N"); the checkpoint holds CPU tensors either way."""

    minutes: float = 18.0
    max_steps: int | None = None
    batch_size: int = 32
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.03
    seed: int = 0
    uncond_fraction: float = 0.15  # windows trained without the ego conditioning
    mirror_fraction: float = 0.5
    gaussian_fraction: float = 0.2  # batches that train the Gaussian latent
    other_leaves_weight: float = 0.02
    base_weight: float = 1.0  # every agent's own regression of the base motion (base head)
    classification_weight: float = 0.5
    wta_weight: float = 1.0  # the winner-takes-all regression of a posterior (CVAE) model
    kl_weight: float = 1.0  # the ELBO's KL terms (posterior models)
    posterior_winner_weight: float = 0.5  # cross-entropy of the posterior toward the winner
    ego_collision_weight: float = 1.0
    agent_collision_weight: float = 0.5
    affected_weight: float = 1.0  # regression weight of a counterfactual window's agents that
    # the ego's perturbation moved (`Windows.agent_affected`) against every other agent's 1
    ema_decay: float = 0.0  # the model returned is an exponential moving average of the
    # weights with this decay per step (0: the last weights)
    val_every: int = 250  # steps between validation losses
    val_windows: int = 256
    num_threads: int | None = None  # torch threads (None: torch's default)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
        if not self.affected_weight > 0.0:
            raise ValueError(f"TrainConfig.affected_weight must be > 0, got {self.affected_weight}")
        check_device_name(self.device, "TrainConfig.device")


@dataclass(frozen=True)
class WindowConfig:
    """How windows are built from a set of logs."""

    stride: int = 2  # [steps] between log windows
    egos_per_step: int = 2  # conditioning egos per window step
    counterfactual_per_log: int = 40  # counterfactual windows per log
    seed: int = 0


@dataclass(frozen=True)
class TrainSettings:
    """Everything `tpp train` is configured by: optimisation, model sizes, window building."""

    train: TrainConfig = field(default_factory=TrainConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)


# the settings of the raster encoders, which train as they were shipped: a CVAE without the base
# head, the leader features, the turn prior or dropout (a file, flags and --set still win)
RASTER_SETTINGS = {
    "model.latent_posterior": True,
    "model.base_head": False,
    "model.leader_features": False,
    "model.turn_prior": False,
    "model.dropout": 0.0,
}
ARCHITECTURE_SETTINGS = {"raster": RASTER_SETTINGS, "predictionnet": RASTER_SETTINGS}


@dataclass(frozen=True)
class PredictEvalSettings:
    """What `tpp predict-eval` is configured by: the predictor's settings."""

    predictor: PredictorConfig = field(default_factory=PredictorConfig)
