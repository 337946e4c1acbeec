"""The learned behaviour model as a scenario-tree `Predictor` ("learned", or a checkpoint path).

`predict` featurises the scene once (`tpp.learning.frames.featurize`: the scene frame at the
ego's pose now), encodes the lane map once, and then runs one batched model call per stage for all
(ego node, parent scenario node) pairs of that stage, encoding each distinct history context once
(stage 1: the scene; stage `k`: one per stage-`k-1` (ego node, scenario node)). Stage `k` reads
the ego tree's segments up to stage `k` only, so two ego paths that agree up to stage `k` get the
same scenario nodes up to stage `k`. In eval mode it is deterministic; the Gaussian-latent variant
(`latent="gaussian"`) draws new latent samples at every call from a generator seeded with
`PredictorConfig.seed`, shared by all ego nodes of a stage. With
`PredictorConfig.is_ego_conditioned=False` the ego's future is masked and every stage is
predicted once (`num_ego` = 1, broadcast).

The model predicts the stage layout it was trained for (`LearnedPredictor.stage_steps`: two
stages of 1 s) and refuses any other ego tree with a ValueError that names the predictors that
take any stages.

The model reads the `MAX_AGENTS` agents nearest to the ego, as it was trained. The agents beyond
them are predicted by the same model in tiles (`far_tiles`), each in the frame of a nearer agent,
unconditioned, and their joint modes keep the index (and take the probabilities) of the ego's.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from tpp.config import PredictorConfig
from tpp.io import atomic_path
from tpp.learning.config import MODEL_VERSION, ModelConfig
from tpp.learning.device import resolve_device
from tpp.learning.frames import NUM_HIST, NUM_STAGES, featurize, from_frame, to_frame
from tpp.learning.model import ContextBatch, MapBatch, PairBatch, StageModel
from tpp.learning.raster_models import make_model
from tpp.learning.windows import MAX_AGENTS
from tpp.prediction.base import make_tree, present_agents, select_agents
from tpp.types import Agents, EgoState, EgoTree, ScenarioStage, ScenarioTree, Scene

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
DEFAULT_CHECKPOINT = MODELS_DIR / "learned.pt"
SHIPPED = {  # predictor name -> (checkpoint, architecture)
    "learned": (DEFAULT_CHECKPOINT, "behavior"),
    "raster": (MODELS_DIR / "raster.pt", "raster"),
    "predictionnet": (MODELS_DIR / "predictionnet.pt", "predictionnet"),
}
CHECKPOINT_FORMAT = "tpp-learned-behavior"
LATENTS = ("discrete", "gaussian")
LEGACY_OPTIONS = {  # what older checkpoints, which store no such field, were trained with
    "architecture": "behavior",
    "base_head": False,
    "leader_features": False,
    "turn_prior": False,
    "dropout": 0.0,
}
REMOVED_OPTIONS = {"lane_features": False}  # removed ModelConfig field -> the default it had


class LearnedPredictor:
    """Scenario trees from a `StageModel` (`BehaviorModel`, `RasterModel`, `PredictionNetModel`;
    see the module docstring).

    `latent`: "discrete" (the trained joint modes and their probabilities) or "gaussian" (`B`
    Gaussian samples per stage, equal probabilities). `num_threads`: torch threads used inside
    `predict` (restored afterwards); None keeps the caller's setting. The model is moved once to
    `config.device` (`tpp.learning.device.resolve_device`), and runs there; the trees it returns
    hold numpy arrays.
    """

    name = "learned"

    def __init__(
        self,
        model: StageModel,
        config: PredictorConfig | None = None,
        latent: str = "discrete",
        num_threads: int | None = 1,
    ) -> None:
        if latent not in LATENTS:
            raise ValueError(f"latent must be one of {LATENTS}, got {latent!r}")
        self.config = PredictorConfig() if config is None else config
        self.device = resolve_device(self.config.device)
        self.model = model.to(self.device).eval()
        architecture = model.config.architecture
        self.name = "learned" if architecture == "behavior" else architecture
        self.latent = latent
        self.num_threads = num_threads
        self.generator = torch.Generator(self.device).manual_seed(int(self.config.seed))

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree:
        previous = torch.get_num_threads()
        if self.num_threads is not None and self.num_threads != previous:
            torch.set_num_threads(self.num_threads)
        try:
            with torch.inference_mode():
                return self._predict_nearest(scene, ego_tree, relevant)
        finally:
            if torch.get_num_threads() != previous:
                torch.set_num_threads(previous)

    def _predict_nearest(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None
    ) -> ScenarioTree:
        """The tree of the `relevant` agents (None: all present ones): the model for the
        `MAX_AGENTS` agents nearest to the ego (as it was trained), ego conditioned; the agents
        beyond them in `far_tiles`, each around its own centre. Only the tiles that adopt a
        relevant agent are run, and only the relevant agents' states are gathered."""
        agents = present_agents(scene)
        keep = np.arange(agents.num_agents) if relevant is None else np.flatnonzero(relevant)
        if agents.num_agents <= MAX_AGENTS:
            tree = self._predict(scene, ego_tree)
            return tree if relevant is None else select_agents(tree, keep)
        distance = np.linalg.norm(agents.current[:, :2] - scene.ego.array[:2], axis=1)
        is_near = np.zeros(agents.num_agents, dtype=bool)
        is_near[np.argsort(distance, kind="stable")[:MAX_AGENTS]] = True
        near = self._predict(dataclasses.replace(scene, agents=agents.select(is_near)), ego_tree)
        # column of every present agent in the output (-1: not kept) and in the near tree
        column = np.full(agents.num_agents, -1)
        column[keep] = np.arange(len(keep))
        near_rows = np.flatnonzero(is_near)
        near_kept = column[near_rows] >= 0
        stages = [
            np.empty((*stage.states.shape[:2], len(keep), *stage.states.shape[3:]))
            for stage in near.stages
        ]
        for stage, near_stage in zip(stages, near.stages):
            stage[:, :, column[near_rows[near_kept]]] = near_stage.states[:, :, near_kept]
        for tile_scene, members, adopt in far_tiles(scene, agents, ~is_near, distance):
            adopted = np.flatnonzero(adopt)  # in the tile's agents
            taken = column[np.flatnonzero(members)[adopted]]  # their output columns, -1: dropped
            if not (taken >= 0).any():
                continue
            tile = self._predict(tile_scene, ego_tree, is_conditioned=False)
            for stage, tile_stage in zip(stages, tile.stages):
                stage[:, :, taken[taken >= 0]] = tile_stage.states[:, :, adopted[taken >= 0]]
        return dataclasses.replace(
            near,
            stages=tuple(
                dataclasses.replace(near_stage, states=states)
                for near_stage, states in zip(near.stages, stages)
            ),
            agent_extent=agents.extent[keep],
            agent_kind=agents.kind[keep],
            agent_ids=tuple(agents.ids[i] for i in keep),
        )

    def _predict(
        self, scene: Scene, ego_tree: EgoTree, is_conditioned: bool | None = None
    ) -> ScenarioTree:
        """The model's tree for all of `scene`'s present agents, conditioned on `ego_tree` where
        `is_conditioned` (None: as the predictor's configuration says)."""
        model, config = self.model, self.model.config
        self._check_tree(ego_tree)
        agents = present_agents(scene)
        num_agents = agents.num_agents
        features = featurize(scene, agents, max(num_agents, 1))  # one padded agent at least
        origin = features.origin
        if is_conditioned is None:
            is_conditioned = self.config.is_ego_conditioned
        device = self.device
        tensor = functools.partial(torch.as_tensor, dtype=torch.float32, device=device)
        flags = functools.partial(torch.as_tensor, device=device)
        maps = MapBatch(
            points=tensor(features.map_points)[None],
            valid=flags(features.map_valid)[None],
        )
        map_tokens = model.encode_map(maps)
        ego_hist = np.zeros((1, NUM_HIST, 4))
        ego_hist[0, -1] = features.ego_current
        ego_hist_valid = np.zeros((1, NUM_HIST), dtype=bool)
        ego_hist_valid[0, -1] = True
        ctx = ContextBatch(
            hist=tensor(features.agent_hist)[None],
            hist_valid=flags(features.agent_hist_valid)[None],
            agent_valid=flags(features.agent_valid)[None],
            extent=tensor(features.agent_extent)[None],
            kind=flags(features.agent_kind, dtype=torch.long)[None],
            ego_hist=tensor(ego_hist),
            ego_hist_valid=flags(ego_hist_valid),
            ego_extent=tensor(features.ego_extent)[None],
            scene=torch.zeros(1, dtype=torch.long, device=device),
            stage=0,
        )
        num_modes = config.num_modes
        stages = []
        pairs = output = None
        num_prev = 1  # M_{k-1}
        for k, stage in enumerate(ego_tree.stages):
            if k:
                ctx = model.advance(ctx, pairs, output.states, output.features)
            num_ego = stage.num_nodes if is_conditioned else 1
            if is_conditioned:
                parent = stage.parent if k else np.zeros(num_ego, dtype=int)
                segment = to_frame(stage.states, origin)  # (n_k, T+1, 4)
            else:
                parent = np.zeros(1, dtype=int)
                segment = np.zeros((1, stage.num_steps + 1, 4))
            # pair (r, m) reads context parent(r) * M_{k-1} + m, row r * M_{k-1} + m
            context = (parent[:, None] * num_prev + np.arange(num_prev)[None]).reshape(-1)
            pairs = PairBatch(
                context=flags(context, dtype=torch.long),
                ego_segment=tensor(np.repeat(segment, num_prev, axis=0)),
                is_conditioned=torch.full((len(context),), float(is_conditioned), device=device),
            )
            latent = model.latent(self.latent, 1, self.generator)
            output = model.stage(ctx, pairs, maps, map_tokens, latent)
            states = output.states[:, :, :num_agents].double().cpu().numpy()  # (n*M, B, A, T, 4)
            shape = (num_ego, num_prev * num_modes, num_agents, stage.num_steps, 4)
            states = from_frame(states.reshape(shape), origin)
            if self.latent == "discrete":
                prob = torch.softmax(output.logits.double(), -1).cpu().numpy()
            else:
                prob = np.full((len(context), num_modes), 1.0 / num_modes)
            prob = prob.reshape(num_ego, num_prev * num_modes)
            stages.append(ScenarioStage(branching=num_modes, states=states, prob=prob))
            num_prev *= num_modes
        return make_tree(stages, agents, is_ego_conditioned=is_conditioned)

    @property
    def stage_steps(self) -> tuple[int, ...]:
        """Steps of `dt` per stage of the layout the model was trained for (every window holds
        `NUM_STAGES` stages of `ModelConfig.stage_steps`)."""
        return (self.model.config.stage_steps,) * NUM_STAGES

    def _check_tree(self, ego_tree: EgoTree) -> None:
        config = self.model.config
        if abs(ego_tree.dt - config.dt) > 1e-9:
            raise ValueError(
                f"the learned model predicts at dt={config.dt} s; the ego tree has dt={ego_tree.dt}"
            )
        asked = tuple(stage.num_steps for stage in ego_tree.stages)
        if asked != self.stage_steps:
            trained = self.stage_steps
            raise ValueError(
                f"the learned model {self.name!r} was trained for {len(trained)} stages of "
                f"{config.stage_steps} steps of {config.dt} s (steps per stage {trained}); the ego "
                f"tree has {len(asked)} stages of {asked} steps. The predictors 'kinematic' and "
                "'reactive' take any stages (or set sampler.stage_durations to "
                f"{tuple(round(steps * config.dt, 6) for steps in trained)})"
            )


def far_tiles(
    scene: Scene, agents: Agents, is_far: np.ndarray, distance: np.ndarray
) -> Iterator[tuple[Scene, np.ndarray, np.ndarray]]:
    """Tiles that cover the `is_far` agents (`(A,)` over `agents`, the scene's present ones, some
    not far; `distance` `(A,)` [m] to the ego), nearest to the ego first. A tile is centred on
    the nearest far agent not yet covered; its frame is the covered agent nearest to that centre,
    which stands in for the ego (unconditioned), and its agents are the `MAX_AGENTS` others
    nearest to the centre, covered or not (the context). Yields `(tile scene, members (A,)
    mask, adopt)`: `adopt` marks the members whose prediction is taken from this tile (those not
    covered before; the centre at least)."""
    remaining = is_far.copy()
    current = agents.current
    while remaining.any():
        centre = int(np.flatnonzero(remaining)[np.argmin(distance[remaining])])
        gap = np.linalg.norm(current[:, :2] - current[centre, :2], axis=1)
        frame = int(np.flatnonzero(~remaining)[np.argmin(gap[~remaining])])
        gap[frame] = np.inf
        members = np.zeros(len(gap), dtype=bool)
        members[np.argsort(gap, kind="stable")[: min(MAX_AGENTS, len(gap) - 1)]] = True
        adopt = remaining[members]
        x, y, speed, yaw = current[frame]
        length, width = agents.extent[frame]
        ego = EgoState(x, y, max(float(speed), 0.0), yaw, float(length), float(width))
        yield dataclasses.replace(scene, ego=ego, agents=agents.select(members)), members, adopt
        remaining &= ~members


def save_checkpoint(path: str | Path, model: StageModel, metadata: dict | None = None) -> None:
    """Write the model atomically (`tpp.io.atomic_path`)."""

    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": MODEL_VERSION,
        "model_config": model.config.to_dict(),
        "state_dict": {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()},
        "metadata": dict(metadata or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_model(path: str | Path, **expected) -> StageModel:
    """The model of a checkpoint, of the architecture it names. `expected`: `ModelConfig` fields
    (e.g. `hidden=64`, `num_modes=4`, `architecture="raster"`) it must have. A removed option
    (`REMOVED_OPTIONS`) is dropped where it holds its old default. Raises ValueError naming any
    mismatch (format, version, configuration, a removed option in use, weights)."""
    path = Path(path)
    payload = _read_checkpoint(str(path), path.stat().st_mtime_ns if path.is_file() else 0)
    known = {f.name for f in fields(ModelConfig)}
    unknown = sorted(set(expected) - known)
    if unknown:
        raise ValueError(f"unknown model option(s) {unknown}; known: {sorted(known)}")
    stored = {**LEGACY_OPTIONS, **payload["model_config"]}
    removed = {name: stored.pop(name) for name in REMOVED_OPTIONS if name in stored}
    needs_removed = [
        f"{name}={value!r}" for name, value in removed.items() if value != REMOVED_OPTIONS[name]
    ]
    if needs_removed:
        raise ValueError(
            f"checkpoint {path} needs model option(s) this code removed: {', '.join(needs_removed)}"
        )
    if payload.get("version") != MODEL_VERSION or stored.get("version") != MODEL_VERSION:
        raise ValueError(
            f"checkpoint {path} has model version {payload.get('version')!r}; "
            f"this code reads version {MODEL_VERSION}"
        )
    mismatch = [
        f"{name}={stored.get(name)!r} (configuration asks for {value!r})"
        for name, value in expected.items()
        if stored.get(name) != value
    ]
    if mismatch:
        raise ValueError(
            f"checkpoint {path} does not fit the configuration: " + ", ".join(mismatch)
        )
    try:
        config = ModelConfig(**{k: v for k, v in stored.items() if k in known})
    except (TypeError, ValueError) as error:
        raise ValueError(f"checkpoint {path} has an invalid model configuration: {error}") from None
    model = make_model(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"checkpoint {path} does not fit model {config}: {error}") from None
    return model.eval()


@functools.lru_cache(maxsize=8)
def _read_checkpoint(path: str, mtime_ns: int) -> dict:
    if not Path(path).is_file():
        raise ValueError(f"no checkpoint at {path}; train one with `tpp train --out {path}`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a file that is not a checkpoint
        raise ValueError(f"{path} is not a learned-model checkpoint: {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a learned-model checkpoint (format {CHECKPOINT_FORMAT})")
    for key in ("version", "model_config", "state_dict"):
        if key not in payload:
            raise ValueError(f"checkpoint {path} lacks {key!r}")
    return payload


def from_checkpoint(
    path: str | Path, config: PredictorConfig | None = None, **options
) -> LearnedPredictor:
    """A `LearnedPredictor` from a checkpoint. `options`: `latent`, `num_threads`, and
    `ModelConfig` fields the checkpoint must match (e.g. `num_modes=4`)."""
    predictor_options = {k: options.pop(k) for k in ("latent", "num_threads") if k in options}
    model = load_model(path, **options)
    return LearnedPredictor(model, config, **predictor_options)


def default_predictor(config: PredictorConfig | None = None, **options) -> LearnedPredictor:
    """The shipped model (`DEFAULT_CHECKPOINT`)."""
    return from_checkpoint(DEFAULT_CHECKPOINT, config, **options)


def shipped_predictor(
    name: str, config: PredictorConfig | None = None, **options
) -> LearnedPredictor:
    """The shipped model of predictor `name` (a key of `SHIPPED`), checked to be of its
    architecture."""
    path, architecture = SHIPPED[name]
    return from_checkpoint(path, config, architecture=architecture, **options)


def gaussian_predictor(config: PredictorConfig | None = None, **options) -> LearnedPredictor:
    """The shipped model with its Gaussian latent (new samples at every call): the paper's
    temporal-consistency ablation, as a predictor name for `plan`, `sim` and `eval`."""
    return default_predictor(config, **{**options, "latent": "gaussian"})


LEARNED_PREDICTORS: dict[str, Callable[..., LearnedPredictor]] = {
    **{name: functools.partial(shipped_predictor, name) for name in SHIPPED},
    "learned-gaussian": gaussian_predictor,
}
"""The learned predictors' factories by name, as `tpp.prediction.PREDICTORS` for the numpy ones."""
