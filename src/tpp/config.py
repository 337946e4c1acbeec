"""Configuration: nested frozen dataclasses, checked on construction. Units are SI."""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass, field


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _whole_steps(duration: float, dt: float, name: str) -> int:
    steps = duration / dt
    _require(
        abs(steps - round(steps)) < 1e-6 and round(steps) >= 1,
        f"{name}={duration} s is not a whole number (>= 1) of dt={dt} s steps",
    )
    return round(steps)


@dataclass(frozen=True)
class DynamicLimits:
    """Limits every sampled ego trajectory must respect."""

    max_speed: float = 30.0  # [m/s]
    max_accel: float = 4.0  # [m/s^2] forward
    max_decel: float = 8.0  # [m/s^2] braking, a positive number
    max_lat_accel: float = 6.0  # [m/s^2]
    max_curvature: float = 0.3  # [1/m]
    max_yaw_rate: float = 1.0  # [rad/s]

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            _require(
                math.isfinite(value) and value > 0, f"DynamicLimits.{name} must be > 0, got {value}"
            )


@dataclass(frozen=True)
class SamplerConfig:
    """The ego trajectory tree (paper §III-A).

    Terminal states of each node's children come from a grid of constant accelerations x yaw rates
    forward-simulated over the stage, plus lane terminals (on the current lane and its neighbours, at
    `lane_offsets` along the lane normal, at the current speed plus `lane_speed_deltas`).

    `stage_durations`: one entry per stage, each a whole number (>= 1) of `dt` steps; stage `k`
    starts at the sum of the earlier durations. `max_children`: the children kept per node among
    the feasible, one entry for every stage or one per stage (e.g. `(10, 4, 2)` keeps a 3-stage
    tree at 80 leaves).
    """

    stage_durations: tuple[float, ...] = (1.0, 1.0)  # [s]
    dt: float = 0.1  # [s]
    accels: tuple[float, ...] = (-6.0, -3.0, -1.0, 0.0, 1.5, 3.0)  # [m/s^2]
    yaw_rates: tuple[float, ...] = (-0.4, -0.15, 0.0, 0.15, 0.4)  # [rad/s]
    lane_offsets: tuple[float, ...] = (-0.8, 0.0, 0.8)  # [m] left positive
    lane_speed_deltas: tuple[float, ...] = (-3.0, 0.0, 2.0)  # [m/s] relative to the current speed
    # [m/s^2] the accelerations the route children drive the route's centreline at
    # (`tpp.sampler.tree.route_children`, within the limits; () for none)
    route_accels: tuple[float, ...] = (-4.0, -2.0, 0.0, 1.5)
    use_neighbour_lanes: bool = True
    max_children: tuple[int, ...] = (10,)
    # "random" (the paper's pick) or "spread" (greedy farthest terminals: the HIGHWAY_PLANNER preset)
    selection: str = "random"
    seed: int = 0
    limits: DynamicLimits = field(default_factory=DynamicLimits)

    def __post_init__(self) -> None:
        _require(self.dt > 0, f"SamplerConfig.dt must be > 0, got {self.dt}")
        _require(
            isinstance(self.stage_durations, tuple | list) and len(self.stage_durations) >= 1,
            "SamplerConfig.stage_durations must be a tuple of one duration [s] per stage, "
            f"got {self.stage_durations!r}",
        )
        for k, duration in enumerate(self.stage_durations):
            _whole_steps(duration, self.dt, f"SamplerConfig.stage_durations[{k}]")
        _require(
            isinstance(self.max_children, tuple | list)
            and len(self.max_children) in (1, self.num_stages),
            "SamplerConfig.max_children must be a tuple of one count for every stage or one per "
            f"stage ({self.num_stages}), got {self.max_children!r}",
        )
        for k, count in enumerate(self.max_children):
            _require(
                isinstance(count, numbers.Integral) and count >= 2,
                f"SamplerConfig.max_children[{k}] must be an integer >= 2, got {count!r}",
            )
        _require(
            self.selection in ("random", "spread"),
            f"SamplerConfig.selection must be 'random' or 'spread', got {self.selection!r}",
        )
        _require(
            len(self.accels) > 0 and len(self.yaw_rates) > 0,
            "SamplerConfig.accels and yaw_rates must not be empty",
        )
        for k, accel in enumerate(self.route_accels):
            _require(
                math.isfinite(accel), f"SamplerConfig.route_accels[{k}] must be finite, got {accel}"
            )

    @property
    def num_stages(self) -> int:
        return len(self.stage_durations)

    @property
    def stage_steps(self) -> tuple[int, ...]:
        """`dt` steps of each stage."""
        return tuple(
            _whole_steps(duration, self.dt, f"SamplerConfig.stage_durations[{k}]")
            for k, duration in enumerate(self.stage_durations)
        )

    @property
    def stage_max_children(self) -> tuple[int, ...]:
        """Children kept per node at each stage (`max_children` spread over the stages)."""
        if len(self.max_children) == 1:
            return tuple(self.max_children) * self.num_stages
        return tuple(self.max_children)

    @property
    def horizon(self) -> float:
        """[s] the sum of the stage durations."""
        return float(sum(self.stage_durations))


@dataclass(frozen=True)
class CostWeights:
    """Weights of the running cost terms; each term is integrated over a stage (sum x dt)."""

    collision: float = 500.0
    headway: float = 100.0  # following closer than `headway_time` (`headway_penalty`)
    offroad: float = 200.0
    lane_distance: float = 1.0
    lane_heading: float = 4.0
    wrong_way: float = 50.0  # per metre driven against the lane one is in (`against_lane_speed`)
    progress: float = 1.0
    speed: float = 0.5
    overspeed: float = 5.0  # on the speed above the limit, beside `speed` (which is symmetric)
    accel: float = 0.05
    jerk: float = 0.01
    lat_accel: float = 0.1
    yaw_rate: float = 0.5
    red_light: float = 500.0  # being past the stop line of a red light (`red_light_penalty`)
    stop_sign: float = 500.0  # past a stop sign's line before stopping (`stop_sign_penalty`)
    crosswalk: float = 500.0  # on a crosswalk a pedestrian is near (`crosswalk_penalty`)
    collision_margin: float = 1.0  # [m] clearance under which the collision penalty rises
    offroad_margin: float = 0.3  # [m] distance inside the drivable edge where the penalty starts
    headway_time: float = 1.0  # [s] the time gap to an agent ahead under which `headway` rises

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            _require(
                math.isfinite(value) and value >= 0, f"CostWeights.{name} must be >= 0, got {value}"
            )


@dataclass(frozen=True)
class PredictorConfig:
    """Settings shared by the scenario-tree predictors. `device`: where the learned predictors
    run their model ("cpu", "cuda" or "cuda:N"; the numpy predictors ignore it)."""

    is_ego_conditioned: bool = True
    brake_decel: float = 3.0  # [m/s^2] the kinematic model's braking mode
    keep_prob: float = 0.6  # kinematic model: probability of the keep-speed mode
    single_brake_agents: int = 3  # "kinematic-single": agents ahead with a braking mode each
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        _require(
            self.brake_decel > 0, f"PredictorConfig.brake_decel must be > 0, got {self.brake_decel}"
        )
        _require(
            0 < self.keep_prob < 1,
            f"PredictorConfig.keep_prob must be in (0, 1), got {self.keep_prob}",
        )
        _require(
            self.single_brake_agents >= 1,
            f"PredictorConfig.single_brake_agents must be >= 1, got {self.single_brake_agents}",
        )
        check_device_name(self.device, "PredictorConfig.device")


DEVICE_NAME = re.compile(r"cpu|cuda(:\d+)?")
"""The torch devices a setting may name: "cpu", "cuda" (the current CUDA device) or "cuda:N"."""


def check_device_name(name: str, setting: str) -> None:
    """Raise ValueError naming `setting` unless `name` is one of `DEVICE_NAME`'s."""
    _require(
        isinstance(name, str) and DEVICE_NAME.fullmatch(name) is not None,
        f"{setting} must be 'cpu', 'cuda' or 'cuda:N', got {name!r}",
    )


@dataclass(frozen=True)
class PeerConfig:
    """The rule-based peers' own settings (`pdm`, `idm`: `tpp.planner.rule_based`): `pdm`'s
    proposals (each speed fraction with each lateral offset; `idm` drives the first of each) and
    the Intelligent Driver Model both follow their leader with."""

    speed_fractions: tuple[float, ...] = (1.0, 0.8, 0.6, 0.4, 0.2)  # of the speed limit
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)  # [m] from the centreline, left positive
    max_accel: float = 1.5  # [m/s^2]
    comfort_decel: float = 3.0  # [m/s^2]
    time_headway: float = 1.5  # [s]
    min_gap: float = 1.0  # [m]

    def __post_init__(self) -> None:
        _require(
            bool(self.speed_fractions) and min(self.speed_fractions) > 0,
            f"PeerConfig.speed_fractions must be > 0, got {self.speed_fractions}",
        )
        _require(
            bool(self.lateral_offsets),
            f"PeerConfig.lateral_offsets must not be empty, got {self.lateral_offsets}",
        )
        for name in ("max_accel", "comfort_decel", "time_headway", "min_gap"):
            value = getattr(self, name)
            _require(value > 0, f"PeerConfig.{name} must be > 0, got {value}")


@dataclass(frozen=True)
class PlannerConfig:
    """Everything one planning call is configured by: the ego tree, the cost, the predictor and
    the rule-based peers' own settings."""

    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    cost: CostWeights = field(default_factory=CostWeights)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    peers: PeerConfig = field(default_factory=PeerConfig)


HIGHWAY_PLANNER = PlannerConfig(
    sampler=SamplerConfig(
        yaw_rates=(-0.8, -0.4, -0.15, 0.0, 0.15, 0.4, 0.8),  # [rad/s] turns of 13 m radius at 8 m/s
        selection="spread",
    ),
)
"""The planner settings for highway-env: intersections and roundabouts need sharper turns than the
default grid holds, and the turning lane terminals must survive the pick of children (a random
pick often dropped every turn)."""
