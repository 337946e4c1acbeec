"""The simulators an evaluation runs on, by name, and the settings every episode of one run shares.

`SIMULATORS` maps a name to a function that makes the `tpp.sim.protocol.Simulator` of an
`EvalConfig`: `builtin` (`tpp.sim.closed_loop`), `sumo` (commonroad-sumo, CommonRoad scenes) and
`highway` (highway-env, the scenes are environment ids). The extras are imported only when an
episode runs on them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from tpp.config import PlannerConfig
from tpp.data.sources import load_episode_log
from tpp.integrations.commonroad_sumo import SumoSimulator
from tpp.integrations.highway_env import HighwayConfig, HighwaySimulator
from tpp.metrics.rollout import episode_metrics
from tpp.metrics.score import episode_score
from tpp.planner.tpp import Planner
from tpp.prediction.base import Predictor
from tpp.registry import make_planner, make_predictor
from tpp.sim.closed_loop import SimConfig, Simulation, rollout_batch
from tpp.sim.protocol import Episode, Simulator
from tpp.types import Rollout

OWN_DRIVERS = {"highway": ("idm",)}  # planners a simulator drives itself (no planner object)


@dataclass(frozen=True)
class BuiltinSimulator:
    """The `tpp.sim.protocol.Simulator` of `tpp.sim.closed_loop`: each episode's source is a scene
    source, its ego a track id ("" the logged ego), its seed that of the agents spawned. Its
    record has the nuPlan-style score (`tpp.metrics.score`) against the logged ego where the log
    holds its drive over the episode, else against the reference driver; the log's speed limit
    stands where a lane has none. A contingency scene's record names its family and the
    intention drawn (`family`, `intent`); a CommonRoad scene's the obstacle taken for the ego
    and dropped, if any (`ego_obstacle_dropped`, `tpp.data.commonroad`)."""

    sim: SimConfig = field(default_factory=SimConfig)
    planner_config: PlannerConfig = field(default_factory=PlannerConfig)

    def run(self, episode: Episode, planner: Planner | None) -> dict:
        return self.simulate(episode, planner)[1]

    def run_batch(self, episodes: list[Episode], planners: list[Planner | None]) -> list[dict]:
        """`run` of every episode, side by side (`tpp.sim.closed_loop.rollout_batch`)."""
        return [record for _, record in self.simulate_batch(episodes, planners)]

    def simulate(
        self, episode: Episode, planner: Planner | None, keep_plans: bool = False
    ) -> tuple[Rollout, dict]:
        """`run`'s episode and its metrics; with `keep_plans` the rollout keeps every replan's
        `Plan` (for `tpp view`; the metrics are the same)."""
        return self.simulate_batch([episode], [planner], keep_plans)[0]

    def simulate_batch(
        self, episodes: list[Episode], planners: list[Planner | None], keep_plans: bool = False
    ) -> list[tuple[Rollout, dict]]:
        """`simulate` of every episode, stepped side by side."""
        scene_logs = [load_episode_log(e.source, e.ego) for e in episodes]
        simulations = [
            Simulation.create(
                scene_log,
                replace(self.sim, seed=e.seed, keep_plans=keep_plans or self.sim.keep_plans),
            )
            for e, scene_log in zip(episodes, scene_logs)
        ]
        results = rollout_batch(simulations, planners)
        return [
            (result, self._record(result, simulation, scene_log))
            for result, simulation, scene_log in zip(results, simulations, scene_logs)
        ]

    @staticmethod
    def _record(result: Rollout, simulation: Simulation, scene_log) -> dict:
        return {
            **episode_metrics(result),
            **episode_score(result, simulation.log, simulation.start),
            **drawn_intention(scene_log),
            **{k: v for k, v in scene_log.metadata.items() if k == "ego_obstacle_dropped"},
            "plan_ms": np.round(result.plan_ms, 3).tolist(),
        }

    def close(self) -> None:
        """Nothing held."""


def drawn_intention(scene_log) -> dict:
    """A contingency scene's family and drawn intention (`family`, `intent`), else nothing."""
    metadata = scene_log.metadata
    if metadata.get("source") != "contingency":
        return {}
    return {"family": metadata["family"], "intent": metadata["intent"]}


@dataclass(frozen=True)
class EvalConfig:
    """The settings every episode of one evaluation shares: the simulation, the planners', which
    egos and seeds, and the simulator."""

    sim: SimConfig = field(default_factory=SimConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    all_egos: bool = False  # also run every other long, moving vehicle track as the ego
    seeds: tuple[int, ...] = (0,)  # one episode per seed (each ego, each planner)
    simulator: str = "builtin"  # one of SIMULATORS
    # highway-env's settings, its planner's included (None: its defaults, episodes `sim.duration`
    # long); of `sim` only the duration applies to highway-env, of `planner` nothing
    highway: HighwayConfig | None = None

    def __post_init__(self) -> None:
        if self.simulator not in SIMULATORS:
            raise ValueError(
                f"EvalConfig.simulator must be one of {tuple(SIMULATORS)}, got {self.simulator!r}"
            )
        if self.simulator == "highway" and self.planner != PlannerConfig():
            raise ValueError(
                "highway-env episodes plan with EvalConfig.highway.planner_config "
                "(default tpp.config.HIGHWAY_PLANNER): leave EvalConfig.planner at its defaults"
            )


def highway_settings(config: EvalConfig) -> HighwayConfig:
    """The highway-env settings of `config`: `config.highway`, else the defaults with episodes
    `config.sim.duration` long."""
    return config.highway or HighwayConfig(duration=config.sim.duration)


SIMULATORS: dict[str, Callable[[EvalConfig], Simulator]] = {
    "builtin": lambda config: BuiltinSimulator(config.sim, config.planner),
    "sumo": lambda config: SumoSimulator(config.sim, config.planner),
    "highway": lambda config: HighwaySimulator(highway_settings(config)),
}


def simulator_settings(config: EvalConfig) -> dict:
    """What an episode's result depends on beyond its key (source, ego, planner, predictor, seed,
    simulator): the simulation and planner settings, as JSON values."""
    if config.simulator == "highway":
        highway = asdict(highway_settings(config))
        for name in ("env_id", "planner", "predictor"):  # each episode's
            highway.pop(name)
        return {"highway": highway}
    sim = asdict(config.sim)
    for name in ("seed", "keep_plans"):  # the seed is each episode's; plans are not recorded
        sim.pop(name)
    return {"sim": sim, "planner": asdict(config.planner)}


def make_episode_planner(
    episode: Episode, simulator: Simulator, predictor: Predictor | None = None
) -> Planner | None:
    """The planner `episode` names, with the simulator's planner settings and `predictor` (None:
    the one the episode names, made anew); None for a driver of the simulator's own."""
    if episode.planner in OWN_DRIVERS.get(episode.sim, ()):
        return None
    predictor = episode.predictor if predictor is None else predictor
    return make_planner(episode.planner, predictor, simulator.planner_config)


def make_episode_planners(episodes: list[Episode], simulator: Simulator) -> list[Planner | None]:
    """`make_episode_planner` of every episode, those of one predictor sharing one instance of it
    (so that `tpp.planner.tpp.plan_batch` batches their predictions)."""
    config = simulator.planner_config.predictor
    shared = {
        name: make_predictor(name, config)
        for name in {e.predictor for e in episodes if e.planner not in OWN_DRIVERS.get(e.sim, ())}
    }
    return [make_episode_planner(e, simulator, shared.get(e.predictor)) for e in episodes]


_OPEN: dict[str, tuple[EvalConfig, Simulator]] = {}  # this process's simulators, by name


def open_simulator(config: EvalConfig) -> Simulator:
    """The simulator of `config`, kept open in this process while the settings stay the same."""
    opened = _OPEN.get(config.simulator)
    if opened is not None and opened[0] == config:
        return opened[1]
    if opened is not None:
        opened[1].close()
    simulator = SIMULATORS[config.simulator](config)
    _OPEN[config.simulator] = (config, simulator)
    return simulator


def close_simulators() -> None:
    """Close every simulator this process holds open."""
    while _OPEN:
        _, (_, simulator) = _OPEN.popitem()
        simulator.close()
