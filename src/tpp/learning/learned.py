"""The learned behaviour model as a scenario-tree `Predictor` ("learned", or a checkpoint path).

`predict` featurises the scene once (`tpp.learning.frames.featurize`: the scene frame at the
ego's pose now), encodes the lane map once, and then runs one batched model call per stage for all
(ego node, parent scenario node) pairs of that stage, encoding each distinct history context once
(stage 1: the scene; stage `k`: one per stage-`k-1` (ego node, scenario node)). Stage `k` reads
the ego tree's segments up to stage `k` only, so two ego paths that agree up to stage `k` get the
same scenario nodes up to stage `k`. `predict_batch` does the same for several scenes at once
(closed-loop episodes that replan together), their calls in chunks (`batch_chunks`) that each run
the model once per stage. In eval mode it is deterministic; the Gaussian-latent variant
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
from tpp.prediction.base import make_tree, present_agents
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
        return self.predict_batch([scene], [ego_tree], [relevant])[0]

    def predict_batch(
        self,
        scenes: list[Scene],
        ego_trees: list[EgoTree],
        relevant: list[np.ndarray | None] | None = None,
    ) -> list[ScenarioTree]:
        """`predict` of every scene with its ego tree (and `relevant` agents), the model run once
        per stage for each chunk of them (`batch_chunks`): each tree is the one `predict` gives
        alone (the Gaussian latents are drawn in the order the scenes are given)."""
        if relevant is None:
            relevant = [None] * len(scenes)
        if not len(scenes) == len(ego_trees) == len(relevant):
            raise ValueError(
                f"predict_batch: {len(scenes)} scenes, {len(ego_trees)} ego trees and "
                f"{len(relevant)} relevant masks; give one of each per scene"
            )
        previous = torch.get_num_threads()
        if self.num_threads is not None and self.num_threads != previous:
            torch.set_num_threads(self.num_threads)
        try:
            with torch.inference_mode():
                splits = [
                    split_nearest(scene, ego_tree, mask)
                    for scene, ego_tree, mask in zip(scenes, ego_trees, relevant)
                ]
                calls = [call for split in splits for call in split.calls]
                chunks = batch_chunks(calls, self.config.is_ego_conditioned)
                trees = iter([tree for chunk in chunks for tree in self._run(chunk)])
                return [split.assemble([next(trees) for _ in split.calls]) for split in splits]
        finally:
            if torch.get_num_threads() != previous:
                torch.set_num_threads(previous)

    def _run(self, calls: list[ModelCall]) -> list[ScenarioTree]:
        """The model's tree for each call (all of its scene's present agents; conditioned on
        its ego tree where `is_conditioned`, None: as the predictor's configuration says), one
        batched model call per stage: every call's scene is one row of the map and context
        batches, its agents padded to the most any call has."""
        model, config = self.model, self.model.config
        for call in calls:
            self._check_tree(call.ego_tree)
        agents = [present_agents(call.scene) for call in calls]
        width = max([1, *(a.num_agents for a in agents)])  # one padded agent at least
        columns = [call.output_columns(a.num_agents) for call, a in zip(calls, agents)]
        features = [featurize(call.scene, a, width) for call, a in zip(calls, agents)]
        conditioned = [
            self.config.is_ego_conditioned if call.is_conditioned is None else call.is_conditioned
            for call in calls
        ]
        device = self.device
        tensor = functools.partial(torch.as_tensor, dtype=torch.float32, device=device)
        flags = functools.partial(torch.as_tensor, device=device)

        def stacked(name: str) -> np.ndarray:
            return np.stack([getattr(f, name) for f in features])

        maps = MapBatch(points=tensor(stacked("map_points")), valid=flags(stacked("map_valid")))
        map_tokens = model.encode_map(maps)
        num_calls = len(calls)
        ego_hist = np.zeros((num_calls, NUM_HIST, 4))
        ego_hist[:, -1] = stacked("ego_current")
        ego_hist_valid = np.zeros((num_calls, NUM_HIST), dtype=bool)
        ego_hist_valid[:, -1] = True
        ctx = ContextBatch(
            hist=tensor(stacked("agent_hist")),
            hist_valid=flags(stacked("agent_hist_valid")),
            agent_valid=flags(stacked("agent_valid")),
            extent=tensor(stacked("agent_extent")),
            kind=flags(stacked("agent_kind"), dtype=torch.long),
            ego_hist=tensor(ego_hist),
            ego_hist_valid=flags(ego_hist_valid),
            ego_extent=tensor(stacked("ego_extent")),
            scene=torch.arange(num_calls, device=device),
            stage=0,
        )
        num_stages = len(calls[0].ego_tree.stages)
        # the Gaussian draws as one call at a time makes them: each call's stages in turn
        latents = [
            [model.latent(self.latent, 1, self.generator) for _ in range(num_stages)] for _ in calls
        ]
        num_modes = config.num_modes
        stages: list[list[ScenarioStage]] = [[] for _ in calls]
        first_context = np.arange(num_calls)  # each call's first row of `ctx`
        num_prev = 1  # M_{k-1}
        pairs = output = None
        for k in range(num_stages):
            if k:
                ctx = model.advance(ctx, pairs, output.states, output.features)
            rows, segments, is_conditioned, num_egos = [], [], [], []
            for call, feature, cond, first in zip(calls, features, conditioned, first_context):
                stage = call.ego_tree.stages[k]
                if cond:
                    parent = stage.parent if k else np.zeros(stage.num_nodes, dtype=int)
                    segment = to_frame(stage.states, feature.origin)  # (n_k, T+1, 4)
                else:
                    parent = np.zeros(1, dtype=int)
                    segment = np.zeros((1, stage.num_steps + 1, 4))
                # pair (r, m) reads context parent(r) * M_{k-1} + m, row r * M_{k-1} + m
                rows.append(first + (parent[:, None] * num_prev + np.arange(num_prev)).ravel())
                segments.append(np.repeat(segment, num_prev, axis=0))
                is_conditioned.append(np.full(len(rows[-1]), float(cond)))
                num_egos.append(len(parent))
            num_pairs = np.array([len(r) for r in rows])
            pairs = PairBatch(
                context=flags(np.concatenate(rows), dtype=torch.long),
                ego_segment=tensor(np.concatenate(segments)),
                is_conditioned=tensor(np.concatenate(is_conditioned)),
            )
            if self.latent == "discrete":
                latent = latents[0][k]  # the mode embeddings, the same for every call
            else:
                latent = torch.cat([z[k].expand(n, -1, -1) for z, n in zip(latents, num_pairs)])
            is_last = k == num_stages - 1
            outputs = None
            if is_last and any(call.outputs is not None for call in calls):
                outputs = flags(output_rows(columns, num_pairs), dtype=torch.long)
            output = model.stage(ctx, pairs, maps, map_tokens, latent, outputs)
            all_states = output.states.cpu().numpy()  # (Q, B, A, T, 4) float32
            if self.latent == "discrete":
                all_prob = torch.softmax(output.logits.double(), -1).cpu().numpy()
            else:
                all_prob = np.full((len(all_states), num_modes), 1.0 / num_modes)
            first_pair = np.concatenate([[0], np.cumsum(num_pairs)])
            for i, (feature, kept, num_ego) in enumerate(zip(features, columns, num_egos)):
                pair_rows = slice(first_pair[i], first_pair[i + 1])
                shape = (num_ego, num_prev * num_modes, len(kept), all_states.shape[3], 4)
                if outputs is None and calls[i].outputs is not None:  # decoded, not kept
                    states = all_states[pair_rows][:, :, kept].reshape(shape)
                else:
                    states = all_states[pair_rows, :, : len(kept)].reshape(shape)
                prob = all_prob[pair_rows].reshape(num_ego, num_prev * num_modes)
                stages[i].append(
                    ScenarioStage(
                        branching=num_modes, states=from_frame(states, feature.origin), prob=prob
                    )
                )
            first_context = first_pair[:-1] * num_modes  # `advance` makes row q * B + b
            num_prev *= num_modes
        return [
            make_tree(stage_list, kept_agents(a, call), is_ego_conditioned=cond)
            for stage_list, a, call, cond in zip(stages, agents, calls, conditioned)
        ]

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


def output_rows(columns: list[np.ndarray], num_pairs: np.ndarray) -> np.ndarray:
    """`(Q, A')` the agent columns each pair decodes: call `i`'s `columns[i]` on each of its
    `num_pairs[i]` rows, padded with column 0 to the most any call keeps."""
    width = max([1, *(len(kept) for kept in columns)])
    rows = np.zeros((int(num_pairs.sum()), width), dtype=int)
    first = np.concatenate([[0], np.cumsum(num_pairs)])
    for kept, begin, end in zip(columns, first[:-1], first[1:]):
        rows[begin:end, : len(kept)] = kept
    return rows


def kept_agents(agents: Agents, call: ModelCall) -> Agents:
    """The present `agents` of `call`'s scene that its tree holds (`ModelCall.outputs`)."""
    if call.outputs is None:
        return agents
    mask = np.zeros(agents.num_agents, dtype=bool)
    mask[call.outputs] = True
    return agents.select(mask)


BATCH_WORK = 2400  # agents x last-stage ego nodes a batched model call takes at most


def batch_chunks(calls: list[ModelCall], is_ego_conditioned: bool = True) -> list[list[ModelCall]]:
    """`calls` cut, in order, into chunks that each run as one batch: a chunk takes the next call
    while its calls padded to the most agents and ego nodes any of them has stay within
    `BATCH_WORK` (an unconditioned call reads one ego node: `is_ego_conditioned` is the
    predictor's setting, which a call's own `is_conditioned` overrides). A batch shares the
    model's fixed cost per call among small scenes and far tiles; a scene of 24 agents already
    fills its matrices on a CPU, and padding others to it only costs (one core,
    `benchmarks/eval_batch.py`: 1.7x the episodes a minute on one-car contingency scenes, 0.93x
    on NGSIM scenes in batches of eight before this cut)."""
    chunks: list[list[ModelCall]] = []
    width = nodes = 0
    for call in calls:
        agents = max(present_agents(call.scene).num_agents, 1)
        conditioned = is_ego_conditioned if call.is_conditioned is None else call.is_conditioned
        stage_nodes = call.ego_tree.stages[-1].num_nodes if conditioned else 1
        grown = (max(width, agents), max(nodes, stage_nodes))
        if chunks and (len(chunks[-1]) + 1) * grown[0] * grown[1] <= BATCH_WORK:
            chunks[-1].append(call)
            width, nodes = grown
        else:
            chunks.append([call])
            width, nodes = agents, stage_nodes
    return chunks


@dataclasses.dataclass(frozen=True)
class ModelCall:
    """One run of the model: all of `scene`'s present agents, conditioned on `ego_tree` where
    `is_conditioned` (None: as the predictor's configuration says); its tree holds the agents
    `outputs` (sorted indices into the present agents; None: all), whose last stage alone is
    decoded."""

    scene: Scene
    ego_tree: EgoTree
    is_conditioned: bool | None = None
    outputs: np.ndarray | None = dataclasses.field(default=None, compare=False)

    def output_columns(self, num_agents: int) -> np.ndarray:
        return np.arange(num_agents) if self.outputs is None else np.asarray(self.outputs)


@dataclasses.dataclass(frozen=True)
class NearestSplit:
    """How one scene's tree is made (`split_nearest`): the model `calls`, then `assemble` of
    their trees, in order."""

    calls: list[ModelCall]
    assemble: Callable[[list[ScenarioTree]], ScenarioTree]


def split_nearest(scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None) -> NearestSplit:
    """The tree of the `relevant` agents (None: all present ones): the model for the
    `MAX_AGENTS` agents nearest to the ego (as it was trained), ego conditioned; the agents beyond
    them in `far_tiles`, each around its own centre. Only the tiles that adopt a relevant agent
    are run, and only the relevant agents' states are gathered."""
    agents = present_agents(scene)
    keep = np.arange(agents.num_agents) if relevant is None else np.flatnonzero(relevant)
    if agents.num_agents <= MAX_AGENTS:
        outputs = None if relevant is None else keep
        return NearestSplit([ModelCall(scene, ego_tree, outputs=outputs)], lambda trees: trees[0])
    distance = np.linalg.norm(agents.current[:, :2] - scene.ego.array[:2], axis=1)
    is_near = np.zeros(agents.num_agents, dtype=bool)
    is_near[np.argsort(distance, kind="stable")[:MAX_AGENTS]] = True
    # column of every present agent in the output (-1: not kept) and in the near tree
    column = np.full(agents.num_agents, -1)
    column[keep] = np.arange(len(keep))
    near_rows = np.flatnonzero(is_near)
    near_kept = np.flatnonzero(column[near_rows] >= 0)
    near_scene = dataclasses.replace(scene, agents=agents.select(is_near))
    calls = [ModelCall(near_scene, ego_tree, outputs=near_kept)]
    tiles = []  # the output columns of each run tile's decoded agents
    for tile_scene, members, adopt in far_tiles(scene, agents, ~is_near, distance):
        adopted = np.flatnonzero(adopt)
        taken = column[np.flatnonzero(members)[adopted]]
        if (taken >= 0).any():
            outputs = adopted[taken >= 0]
            calls.append(ModelCall(tile_scene, ego_tree, is_conditioned=False, outputs=outputs))
            tiles.append(taken[taken >= 0])

    def assemble(trees: list[ScenarioTree]) -> ScenarioTree:
        near = trees[0]
        stages = [
            np.empty((*stage.states.shape[:2], len(keep), *stage.states.shape[3:]))
            for stage in near.stages
        ]
        for stage, near_stage in zip(stages, near.stages):
            stage[:, :, column[near_rows[near_kept]]] = near_stage.states
        for tile, taken in zip(trees[1:], tiles):
            for stage, tile_stage in zip(stages, tile.stages):
                stage[:, :, taken] = tile_stage.states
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

    return NearestSplit(calls, assemble)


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
