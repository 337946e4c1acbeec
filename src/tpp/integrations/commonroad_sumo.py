"""TPP as a CommonRoad motion planner in `commonroad-sumo`'s interactive simulation.

The recorded vehicles of a CommonRoad scenario are re-simulated as SUMO vehicles (they follow
their recorded routes with SUMO's car-following and lane-change models, and so react to the ego);
the ego is the planning problem's vehicle, driven by a `TrajectoryPlannerInterface` that wraps one
of our planners. Every `replan_interval` the planner sees the CommonRoad scenario as SUMO left it
(the ego state and each vehicle's last `num_hist` states), plans, and the ego follows the plan
through the unicycle for the next interval (the same following as the built-in simulator; past the
first stage it keeps to the most likely branch). The episode becomes a `tpp.types.Rollout`, so the
built-in simulator's metrics apply unchanged, and the drivability checker judges it as well.

SUMO runs as a separate process (TraCI), one per episode: a SUMO process that dies ends its episode
with a `SumoDiedError`, and the next episode starts a fresh one. The binaries come from the
`eclipse-sumo` package; they are found without `SUMO_HOME` or `PATH` being set.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tpp.config import PlannerConfig
from tpp.data.commonroad import planning_problem, read_scenario
from tpp.data.sources import load_episode_log, load_log, split_file_source
from tpp.dynamics import controls_from_states
from tpp.dynamics import step as unicycle_step
from tpp.geometry import wrap_angle
from tpp.metrics.crosscheck import crosscheck
from tpp.metrics.rollout import episode_metrics
from tpp.metrics.score import episode_score
from tpp.planner.tpp import Planner
from tpp.sim.closed_loop import SimConfig, Simulation
from tpp.sim.protocol import Episode
from tpp.types import Agents, EgoState, Rollout, Scene, SceneLog, State

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the SUMO simulator needs commonroad-sumo and eclipse-sumo: pip install 'tpp[commonroad]'"
)
_LABELS = itertools.count()  # one TraCI connection label per episode


class SumoDiedError(RuntimeError):
    """The SUMO process of an episode exited before the episode ended."""


@dataclass(frozen=True)
class SumoEpisodeConfig:
    """One SUMO episode. Times in seconds; the scenario's step (0.1 s for NGSIM) is SUMO's."""

    duration: float = 8.0  # [s] simulated after the start
    replan_interval: float = 0.2  # [s] a whole number of scenario steps
    num_hist: int = 10  # steps of agent history the planner sees
    seed: int = 0  # SUMO's random seed

    def __post_init__(self) -> None:
        if not (self.duration > 0 and self.replan_interval > 0):
            raise ValueError("SumoEpisodeConfig.duration and replan_interval must be > 0")
        if self.num_hist < 1:
            raise ValueError(f"SumoEpisodeConfig.num_hist must be >= 1, got {self.num_hist}")


@dataclass(frozen=True)
class SumoEpisode:
    """A finished SUMO episode: the rollout, and how many recorded vehicles SUMO took in."""

    rollout: Rollout
    recorded_agents: int  # dynamic obstacles in the scenario
    simulated_agents: int  # of them, those SUMO ever held (the others failed to route)
    has_traffic_lights: bool = True  # False: converted without the scenario's traffic lights


def find_sumo() -> Path:
    """The `sumo` binary: on PATH, else in this environment's bin, else in the `sumo` package of
    `eclipse-sumo`. Sets `SUMO_HOME` and puts the binaries on `PATH` when they are not, so
    `commonroad-sumo` finds `sumo` and `netconvert`."""
    found = shutil.which("sumo")
    candidates = [Path(found)] if found else []
    candidates.append(Path(sys.prefix) / "bin" / "sumo")
    sumo_home = os.environ.get("SUMO_HOME")
    with contextlib.suppress(ImportError):
        import sumo

        sumo_home = sumo_home or str(sumo.SUMO_HOME)
        candidates.insert(0, Path(sumo.SUMO_HOME) / "bin" / "sumo")  # the binary, no wrapper
    for candidate in candidates:
        if candidate.is_file() and os.access(candidate, os.X_OK):
            if sumo_home:
                os.environ.setdefault("SUMO_HOME", sumo_home)
            bin_dir = str(candidate.parent)
            if bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
            return candidate
    raise ImportError(f"no `sumo` binary found; {INSTALL_HINT}")


def run_sumo_episode(
    path: str | Path, planner: Planner, config: SumoEpisodeConfig | None = None
) -> SumoEpisode:
    """Drive the planning problem's ego of the CommonRoad scenario at `path` with `planner`
    (`plan(Scene) -> Plan`) among SUMO vehicles for `config.duration`. `path` is a scene source
    as the built-in simulator takes it: the file, or `FILE.xml?problem=ID` for one of its
    planning problems (`tpp.data.sources.split_file_source`; default the lowest id). SUMO gets
    that problem alone, so its ego is the one the built-in simulator drives.

    Raises ValueError when the scenario cannot be read, has no planning problem or not the one
    named (or the replan interval is not a whole number of its steps), `SumoDiedError` when
    SUMO exits early.
    """
    config = config or SumoEpisodeConfig()
    source = str(path)
    path, query = split_file_source(source)
    scene_log = load_log(source)  # ValueError for an unreadable scenario, before SUMO starts
    scenario, problems = read_scenario(path)
    if not getattr(problems, "planning_problem_dict", None):
        raise ValueError(f"{path}: no planning problem, so no ego to drive in SUMO")
    chosen = planning_problem(problems, query.get("problem"), path)
    if abs(scenario.dt - scene_log.dt) > 1e-9:  # the log is resampled, SUMO runs the file's step
        raise ValueError(
            f"{path}: SUMO runs scenarios at {scene_log.dt} s steps, not {scenario.dt} s"
        )
    replan_steps = round(config.replan_interval / scenario.dt)
    if replan_steps < 1 or abs(replan_steps * scenario.dt - config.replan_interval) > 1e-6:
        raise ValueError(
            f"replan interval {config.replan_interval} s is not a whole number of the "
            f"scenario's {scenario.dt} s steps"
        )
    num_steps = round(config.duration / scenario.dt)
    modules = _sumo_modules()
    problems = modules["PlanningProblemSet"]([chosen])
    adapter = _make_adapter(modules, planner, scene_log, config.num_hist, replan_steps)
    sumo_api = _QuietTraci(modules["traci"], f"tpp-{os.getpid()}-{next(_LABELS)}")
    backend = sumo_api.backend(modules, scenario.dt, config.seed)
    with _quiet_output():
        simulation, has_lights = _make_simulation(modules, scenario, problems, scene_log, backend)
    try:
        with _quiet_output():
            result = simulation.run(
                adapter, reevaluation_interval=replan_steps, max_simulation_steps=num_steps + 1
            )
    except Exception as error:
        sumo_api.close_quietly()
        code = sumo_api.exit_code()
        if code is not None:
            raise SumoDiedError(
                f"{path.name}: the SUMO process exited with code {code} during the episode "
                f"({type(error).__name__}: {error})"
            ) from error
        cause = error.__cause__
        raise RuntimeError(
            f"{path.name}: the SUMO simulation failed: {error}" + (f" ({cause})" if cause else "")
        ) from error
    episode = _episode(result, scene_log, num_steps, adapter.plan_ms, getattr(planner, "name", ""))
    return replace(episode, has_traffic_lights=has_lights)


def scene_from_scenario(
    scenario: object,
    time_step: int,
    ego: np.ndarray,
    scene_log: SceneLog,
    route: np.ndarray | None,
    num_hist: int,
) -> Scene:
    """Our planning `Scene` at `time_step` of a CommonRoad scenario that SUMO is filling in.

    `ego`: `(4,)` the ego's state now; agents are the dynamic obstacles with a SUMO state now and
    their `num_hist` latest states (SUMO's, not the recording's). Map, goal and speed limit are
    those of `scene_log`, the same scenario read by `tpp.data.commonroad`.
    """
    obstacles = [o for o in scenario.dynamic_obstacles if _simulated_state(o, time_step)]
    window = range(time_step - num_hist + 1, time_step + 1)
    states = np.zeros((len(obstacles), num_hist, 4))
    valid = np.zeros((len(obstacles), num_hist), bool)
    for i, obstacle in enumerate(obstacles):
        for j, step in enumerate(window):
            state = _simulated_state(obstacle, step)
            if state is not None:
                states[i, j], valid[i, j] = _pack(state), True
    length, width = scene_log.extent[scene_log.ego_index]
    agents = Agents(
        states=states,
        valid=valid,
        extent=np.array([_obstacle_extent(o) for o in obstacles]).reshape(-1, 2),
        kind=np.zeros(len(obstacles), int),
        ids=tuple(str(o.obstacle_id) for o in obstacles),
    )
    return Scene(
        ego=EgoState(*[float(v) for v in ego], length=float(length), width=float(width)),
        agents=agents,
        lane_map=scene_log.lane_map,
        route=route,
        goal=scene_log.goal,
        dt=scene_log.dt,
        name=scene_log.name,
        speed_limit=scene_log.speed_limit,
    )


def follow_plan(ego: np.ndarray, reference: np.ndarray, num_steps: int, dt: float) -> np.ndarray:
    """`(num_steps, 4)` the ego's next states following `reference` (`(R, 4)`, root first, the
    plan's states) through the unicycle with the reference's own acceleration and yaw rate, as the
    built-in simulator does; past its end the last control is held at zero (constant speed)."""
    controls = controls_from_states(reference, dt)[:num_steps]  # (<= num_steps, 2)
    controls = np.vstack([controls, np.zeros((num_steps - len(controls), 2))])
    out = np.empty((num_steps, 4))
    state = np.asarray(ego, dtype=float)
    for k in range(num_steps):  # a handful of steps per replan
        state = unicycle_step(state, controls[k], dt)
        state[State.V] = max(state[State.V], 0.0)
        out[k] = state
    return out


def _make_adapter(
    modules: dict, planner: Planner, scene_log: SceneLog, num_hist: int, replan_steps: int
) -> object:
    """A `TrajectoryPlannerInterface` that plans with `planner` (built here, as the interface
    class is only importable with commonroad-sumo's commonroad-io)."""
    interface = modules["TrajectoryPlannerInterface"]
    make_state = modules["CustomState"]
    trajectory_type = modules["Trajectory"]
    # the built-in simulator's route to the goal, so both simulators plan towards the same place
    route = Simulation.create(scene_log, SimConfig(spawn=0)).route

    class TppTrajectoryPlanner(interface):
        """Plans with a TPP / NCE / NCR / NCG planner; returns the next `replan_steps` states."""

        def __init__(self) -> None:
            self.plan_ms: list[float] = []

        def plan(self, sc: object, pp: object, ref_path: object = None) -> object:
            initial = pp.initial_state
            time_step = int(initial.time_step)
            ego = _pack(initial)
            ego[State.V] = max(ego[State.V], 0.0)
            scene = scene_from_scenario(sc, time_step, ego, scene_log, route, num_hist)
            plan = planner.plan(scene)
            self.plan_ms.append(float(plan.timing_ms["total"]))
            states = follow_plan(ego, plan.trajectory, replan_steps, scene_log.dt)
            controls = controls_from_states(np.vstack([ego, states]), scene_log.dt)
            state_list = [
                make_state(
                    time_step=time_step + k + 1,
                    position=states[k, :2].copy(),
                    velocity=float(states[k, State.V]),
                    orientation=float(states[k, State.YAW]),
                    acceleration=float(controls[k, 0]),
                    yaw_rate=float(controls[k, 1]),
                )
                for k in range(replan_steps)
            ]
            return trajectory_type(time_step + 1, state_list)

    return TppTrajectoryPlanner()


def _make_simulation(
    modules: dict, scenario: object, problems: object, scene_log: SceneLog, backend: object
) -> tuple[object, bool]:
    """commonroad-sumo's interactive simulation, run for its full length (it would stop when the
    ego reaches its goal; the built-in simulator does not), with our ego's footprint; and whether
    it keeps the scenario's traffic lights."""
    base = modules["InteractiveSumoSimulationWithMotionPlanner"]

    class FixedDurationSimulation(base):
        def _reached_simulation_end_condition(self, time_step: int) -> bool:
            return time_step >= self._max_simulation_steps

    length, width = scene_log.extent[scene_log.ego_index]
    simulation_config = modules["InteractiveSumoSimulationWithMotionPlannerConfig"](
        ego_veh_length=float(length), ego_veh_width=float(width)
    )

    def convert() -> object:
        return FixedDurationSimulation.from_scenario(
            scenario, problems, simulation_config=simulation_config, simulation_backend=backend
        )

    try:
        return convert(), True
    except Exception as error:
        network = scenario.lanelet_network
        if not network.traffic_lights:
            raise RuntimeError(
                f"{scene_log.name}: commonroad-sumo could not convert the scenario for SUMO "
                f"({type(error).__name__}: {error})"
            ) from error
        # commonroad-sumo 2025.1 fails on traffic lights at lanelets that fork outside an
        # intersection (every Lankershim scene): simulate those scenes without signals, as the
        # built-in simulator does
        log.info("%s: converting without traffic lights (%r)", scene_log.name, error)
    for light in list(network.traffic_lights):
        network.remove_traffic_light(light.traffic_light_id)
    try:
        return convert(), False
    except Exception as error:
        raise RuntimeError(
            f"{scene_log.name}: commonroad-sumo could not convert the scenario for SUMO, with "
            f"or without its traffic lights ({type(error).__name__}: {error})"
        ) from error


def _episode(
    result: object, scene_log: SceneLog, num_steps: int, plan_ms: list[float], planner: str
) -> SumoEpisode:
    """The `Rollout` over steps 0..num_steps of an interactive simulation's result."""
    (ego_obstacle,) = result.ego_vehicles.values()
    ego = np.empty((num_steps + 1, 4))
    ego[0] = scene_log.states[scene_log.ego_index, 0]
    for step in range(1, num_steps + 1):
        state = ego_obstacle.state_at_time(step)
        if state is None:
            raise RuntimeError(f"{scene_log.name}: the ego has no state at step {step}")
        ego[step] = _pack(state)
    obstacles = list(result.scenario.dynamic_obstacles)
    agents = np.zeros((len(obstacles), num_steps + 1, 4))
    valid = np.zeros((len(obstacles), num_steps + 1), bool)
    for a, obstacle in enumerate(obstacles):
        for state in _simulated_states(obstacle):
            if 0 <= state.time_step <= num_steps:
                agents[a, state.time_step] = _pack(state)
                valid[a, state.time_step] = True
    dt = scene_log.dt
    rollout = Rollout(
        ego=ego,
        ego_extent=scene_log.extent[scene_log.ego_index].astype(float),
        ego_accel=np.diff(ego[:, State.V]) / dt,
        ego_yaw_rate=wrap_angle(np.diff(ego[:, State.YAW])) / dt,
        agents=agents,
        agent_valid=valid,
        agent_extent=np.array([_obstacle_extent(o) for o in obstacles]).reshape(-1, 2),
        agent_kind=np.zeros(len(obstacles), int),
        dt=dt,
        lane_map=scene_log.lane_map,
        route=scene_log.route,
        plan_ms=np.array(plan_ms),
        name=scene_log.name,
        planner=planner,
    )
    return SumoEpisode(rollout, len(obstacles), int(valid.any(axis=0).sum()))


def _simulated_states(obstacle: object) -> list:
    """The states SUMO gave a dynamic obstacle (its trajectory prediction; none when SUMO never
    held it). The recorded initial state does not count: it is not in SUMO's world."""
    prediction = getattr(obstacle, "prediction", None)
    trajectory = getattr(prediction, "trajectory", None)
    return list(trajectory.state_list) if trajectory is not None else []


def _simulated_state(obstacle: object, time_step: int) -> object | None:
    prediction = getattr(obstacle, "prediction", None)
    trajectory = getattr(prediction, "trajectory", None)
    if trajectory is None:
        return None
    index = time_step - int(trajectory.initial_time_step)
    if not 0 <= index < len(trajectory.state_list):
        return None
    state = trajectory.state_list[index]
    return state if int(state.time_step) == time_step else None


def _pack(state: object) -> np.ndarray:
    """`(4,)` `[x, y, v, yaw]` of a CommonRoad state."""
    x, y = np.asarray(state.position, dtype=float).reshape(2)
    return np.array([x, y, abs(float(state.velocity)), float(state.orientation)])


def _obstacle_extent(obstacle: object) -> tuple[float, float]:
    shape = obstacle.obstacle_shape
    return float(getattr(shape, "length", 4.5)), float(getattr(shape, "width", 2.0))


class _QuietTraci:
    """TraCI with SUMO's console output silenced and its process kept, to tell a dead SUMO from a
    failed command. Stands in for the `traci` module in commonroad-sumo's backend."""

    def __init__(self, traci: object, label: str) -> None:
        self._traci = traci
        self._label = label
        self._process: subprocess.Popen | None = None

    def backend(self, modules: dict, dt: float, seed: int) -> object:
        """commonroad-sumo's simulation backend on this connection."""
        backend_config = modules["SumoSimulationBackendConfiguration"](dt=dt, random_seed=seed)
        return modules["SumoSimulationBackend"](
            backend_config, sumo_api=self, sumo_binary_path=find_sumo()
        )

    def __getattr__(self, name: str) -> object:
        return getattr(self._traci, name)

    def start(self, cmd: list[str]) -> None:
        # SUMO answers failed TraCI commands on its stderr (commonroad-sumo's calibration of
        # vehicles it could not route): the child gets /dev/null as its stderr
        saved_stderr = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
            self._traci.start(
                [*cmd, "--no-step-log", "true", "--no-warnings", "true"],
                label=self._label,
                stdout=subprocess.DEVNULL,
            )
        finally:
            os.dup2(saved_stderr, 2)
            os.close(saved_stderr)
            os.close(devnull)
        self._process = self._traci.getConnection(self._label)._process

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def exit_code(self) -> int | None:
        """SUMO's exit code once it has exited (None while it runs or before it started)."""
        return None if self._process is None else self._process.poll()

    def close(self) -> None:
        self.close_quietly()

    def close_quietly(self) -> None:
        """Close the connection (and so SUMO); a dead SUMO's connection is dropped."""
        from traci import connection as connections

        connection = connections._connections.get(self._label)
        if connection is not None:
            try:
                connection.close()
            except Exception as error:  # SUMO already gone: forget its connection
                log.debug("closing a dead SUMO connection: %s", error)
                for key in [k for k, c in connections._connections.items() if c is connection]:
                    del connections._connections[key]
        if self._process is not None and self._process.poll() is None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._process.wait(timeout=10)


@contextlib.contextmanager
def _quiet_output() -> Iterator[None]:
    """commonroad-sumo and its map converter print to stdout and log a warning per traffic sign
    they drop (some on the root logger); keep ours clean (their errors still show)."""
    import io

    loggers = [logging.getLogger("commonroad_sumo"), logging.getLogger()]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def _sumo_modules() -> dict:
    """The commonroad-sumo and TraCI names used here (imported on first use)."""
    find_sumo()
    try:
        import traci
        from commonroad.planning.planner_interface import TrajectoryPlannerInterface
        from commonroad.planning.planning_problem import PlanningProblemSet
        from commonroad.scenario.state import CustomState
        from commonroad.scenario.trajectory import Trajectory
        from commonroad_sumo import InteractiveSumoSimulationWithMotionPlanner
        from commonroad_sumo.backend.sumo_simulation_backend import (
            SumoSimulationBackend,
            SumoSimulationBackendConfiguration,
        )
        from commonroad_sumo.simulation.interactive_simulation import (
            InteractiveSumoSimulationWithMotionPlannerConfig,
        )
    except ImportError as error:
        raise ImportError(f"{INSTALL_HINT} ({error})") from error
    return {
        "traci": traci,
        "TrajectoryPlannerInterface": TrajectoryPlannerInterface,
        "PlanningProblemSet": PlanningProblemSet,
        "CustomState": CustomState,
        "Trajectory": Trajectory,
        "InteractiveSumoSimulationWithMotionPlanner": InteractiveSumoSimulationWithMotionPlanner,
        "InteractiveSumoSimulationWithMotionPlannerConfig": (
            InteractiveSumoSimulationWithMotionPlannerConfig
        ),
        "SumoSimulationBackend": SumoSimulationBackend,
        "SumoSimulationBackendConfiguration": SumoSimulationBackendConfiguration,
    }


def drivability_judgement(rollout: Rollout, scenario_path: str | Path) -> dict[str, float]:
    """The drivability checker's collision and off-road rates [% of steps] on a rollout, and how
    often it agrees with ours (`tpp.metrics.crosscheck`)."""
    result = crosscheck(rollout, scenario_path)
    steps = result["steps"]
    collision, offroad = result["collision"], result["offroad"]
    return {
        "dc_collision_rate": 100.0 * (collision["both"] + collision["theirs_only"]) / steps,
        "dc_offroad_rate": 100.0 * (offroad["both"] + offroad["theirs_only"]) / steps,
        "dc_collision_agreement": 100.0 * collision["agreement"],
        "dc_offroad_agreement": 100.0 * offroad["agreement"],
    }


def episode_config(sim_config: SimConfig) -> SumoEpisodeConfig:
    """The SUMO episode settings of a built-in `SimConfig` (duration, replanning, history, seed);
    its agent model and spawning have no SUMO counterpart and must be left at reactive / 0."""
    if sim_config.agents != "reactive":
        raise ValueError("--sim sumo re-simulates the recorded vehicles in SUMO: no --agents log")
    if sim_config.spawn:
        raise ValueError("--sim sumo spawns no extra agents: use --spawn 0")
    if sim_config.brake_rate:
        raise ValueError("--sim sumo drives the recorded vehicles by SUMO: no --brake-rate")
    if sim_config.inattentive:
        raise ValueError("--sim sumo drives the recorded vehicles by SUMO: no --inattentive")
    return replace(
        SumoEpisodeConfig(),
        duration=sim_config.duration,
        replan_interval=sim_config.replan_interval,
        num_hist=sim_config.num_hist,
        seed=sim_config.seed,
    )


@dataclass(frozen=True)
class SumoSimulator:
    """The `tpp.sim.protocol.Simulator` of commonroad-sumo: each episode's source is a CommonRoad
    scenario (`FILE.xml?problem=ID` names one of its planning problems) whose planning problem's
    ego is driven (no other ego); its record has the built-in
    simulator's metrics, the drivability checker's judgement and how many recorded vehicles SUMO
    took in."""

    sim: SimConfig = field(default_factory=lambda: SimConfig(spawn=0))  # SUMO spawns no one
    planner_config: PlannerConfig = field(default_factory=PlannerConfig)

    def run(self, episode: Episode, planner: Planner | None) -> dict:
        if episode.ego:
            raise ValueError("--sim sumo drives the planning problem's ego only (no --ego)")
        sumo_config = episode_config(replace(self.sim, seed=episode.seed))
        result = run_sumo_episode(episode.source, planner, sumo_config)
        return {
            **episode_metrics(result.rollout),
            **episode_score(result.rollout, load_episode_log(episode.source), 0),
            **drivability_judgement(result.rollout, split_file_source(episode.source)[0]),
            "recorded_agents": result.recorded_agents,
            "simulated_agents": result.simulated_agents,
            "has_traffic_lights": result.has_traffic_lights,
            "plan_ms": np.round(result.rollout.plan_ms, 3).tolist(),
        }

    def close(self) -> None:
        """Nothing held: every episode starts and ends its own SUMO process."""
