"""Training the behaviour model on windows (`tpp.learning.windows`): losses, loop, curves.

Each window is predicted as the full two-stage scenario tree under the window's ego future
(stage 2 from every stage-1 mode), `B^2` joint leaves of the whole horizon. Losses:

- winner-takes-all joint displacement: the leaf with the smallest mean displacement over all
  target agents and steps gets the regression loss (mean displacement [m]); likewise the best
  stage-1 mode over the first stage; a small weight on the other leaves keeps them from drifting
  away;
- base regression (a model with `ModelConfig.base_head`): every agent's base motion, the one the
  modes offset (stage 2's from where the winning leaf's first mode ended), fitted to its own
  truth, so each agent gets a displacement loss whichever leaf wins the window;
- mode classification: cross-entropy of stage 1 toward the winning leaf's first mode and of
  stage 2 (under that mode) toward its second;
- or, for a model with a recognition head (`ModelConfig.latent_posterior`, a discrete CVAE),
  instead of the classification: the negative ELBO, enumerated exactly over the `B^2` leaves:
  the mean displacement expected under the posterior q(leaf) = q1[b1] q2[b2 | b1] plus
  KL(q1 || p1) + sum_b1 q1[b1] KL(q2[. | b1] || p2[. | b1]) (`kl_weight`), beside the
  winner-takes-all terms: the regression (`wta_weight`), which keeps the modes apart, and the
  posterior's cross-entropy toward the winning leaf (`posterior_winner_weight`), without which
  the posterior ignores the future (the gain in expected displacement is a few centimetres,
  less than the KL costs; `benchmarks/cvae_probe.py`); the prior learns through the KL only;
- collision with the conditioned ego's future and among predicted agents: soft penalties on the
  overlap [m] of inscribed circles (three along each vehicle), averaged over all leaves.

The ego conditioning is dropped for a fraction of windows (so the same model serves the
unconditioned ablation), windows are mirrored at random (y -> -y), and a fraction of batches
trains the Gaussian latent instead (best-of-`B`-samples regression). The learning rate follows a
cosine over the time budget; the checkpoint is written atomically with train/validation curves as
a PNG beside it.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from tpp.io import atomic_path
from tpp.learning.config import ModelConfig, TrainConfig
from tpp.learning.device import resolve_device
from tpp.learning.frames import NUM_HIST, STAGE_STEPS
from tpp.learning.learned import save_checkpoint
from tpp.learning.model import ContextBatch, MapBatch, PairBatch, StageModel
from tpp.learning.raster_models import make_model
from tpp.learning.windows import Windows
from tpp.viz.plot import pyplot

log = logging.getLogger(__name__)

COLLISION_KINDS = (0, 2)  # vehicles and cyclists


@dataclass
class WindowBatch:
    """Windows as tensors (float32), the `Windows` fields with a leading `(N, ...)` axis."""

    agent_hist: torch.Tensor
    agent_hist_valid: torch.Tensor
    agent_valid: torch.Tensor
    agent_extent: torch.Tensor
    agent_kind: torch.Tensor
    ego_current: torch.Tensor
    ego_extent: torch.Tensor
    map_points: torch.Tensor
    map_valid: torch.Tensor
    agent_future: torch.Tensor
    future_valid: torch.Tensor
    ego_future: torch.Tensor
    is_conditioned: torch.Tensor  # (N,) float
    agent_affected: torch.Tensor  # (N, A) bool

    def to(self, device: torch.device | str) -> WindowBatch:
        """The same windows on `device`."""
        return WindowBatch(
            **{field.name: getattr(self, field.name).to(device) for field in fields(self)}
        )

    @staticmethod
    def from_windows(
        windows: Windows, is_conditioned: np.ndarray | None = None, mirror: np.ndarray | None = None
    ) -> WindowBatch:
        n = len(windows)
        hist, future, ego_future = windows.agent_hist, windows.agent_future, windows.ego_future
        map_points = windows.map_points
        if mirror is not None and mirror.any():
            flip = np.array([1.0, -1.0, 1.0, -1.0])
            m = mirror.astype(bool)
            hist, future, ego_future = hist.copy(), future.copy(), ego_future.copy()
            map_points = map_points.copy()
            hist[m] *= flip
            future[m] *= flip
            ego_future[m] *= flip
            map_points[m] *= np.array([1.0, -1.0])
        cond = np.ones(n) if is_conditioned is None else is_conditioned

        def f32(a):
            return torch.as_tensor(np.asarray(a), dtype=torch.float32)

        return WindowBatch(
            agent_hist=f32(hist),
            agent_hist_valid=torch.as_tensor(windows.agent_hist_valid),
            agent_valid=torch.as_tensor(windows.agent_valid),
            agent_extent=f32(windows.agent_extent),
            agent_kind=torch.as_tensor(windows.agent_kind, dtype=torch.long),
            ego_current=f32(windows.ego_current),
            ego_extent=f32(windows.ego_extent),
            map_points=f32(map_points),
            map_valid=torch.as_tensor(windows.map_valid),
            agent_future=f32(future),
            future_valid=torch.as_tensor(windows.future_valid),
            ego_future=f32(ego_future),
            is_conditioned=f32(cond),
            agent_affected=torch.as_tensor(windows.agent_affected),
        )


@dataclass
class TreeOutput:
    """`states`: `(N, B^2, A, 2T, 4)` the leaves over the horizon; `log_prob1`: `(N, B)` the
    prior; `log_prob2`: `(N, B, B)` stage 2's given stage 1's mode; `log_post1`, `log_post2`:
    the posterior's likewise, given the true future (None: the model has none, or the latent
    is Gaussian)."""

    states: torch.Tensor
    log_prob1: torch.Tensor
    log_prob2: torch.Tensor
    log_post1: torch.Tensor | None = None
    log_post2: torch.Tensor | None = None
    base: torch.Tensor | None = None  # (N, B, A, 2T, 4): stage 1's base, then stage 2's
    # under each stage-1 mode (None: the model has no base head)


def forward_tree(
    model: StageModel,
    batch: WindowBatch,
    latent: str = "discrete",
    generator: torch.Generator | None = None,
) -> TreeOutput:
    """Both stages of every window's scenario tree under its ego future."""
    n = batch.agent_hist.shape[0]
    device = batch.agent_hist.device
    steps = model.config.stage_steps
    num_modes = model.config.num_modes
    maps = MapBatch(batch.map_points, batch.map_valid)
    map_tokens = model.encode_map(maps)
    ego_hist = batch.ego_current.new_zeros(n, NUM_HIST, 4)
    ego_hist[:, -1] = batch.ego_current
    ego_hist_valid = torch.zeros(n, NUM_HIST, dtype=torch.bool, device=device)
    ego_hist_valid[:, -1] = True
    ctx = ContextBatch(
        hist=batch.agent_hist,
        hist_valid=batch.agent_hist_valid,
        agent_valid=batch.agent_valid,
        extent=batch.agent_extent,
        kind=batch.agent_kind,
        ego_hist=ego_hist,
        ego_hist_valid=ego_hist_valid,
        ego_extent=batch.ego_extent,
        scene=torch.arange(n, device=device),
        stage=0,
    )
    cond = batch.is_conditioned
    segment1 = torch.cat([batch.ego_current[:, None], batch.ego_future[:, :steps]], 1)
    segment2 = batch.ego_future[:, steps - 1 : 2 * steps]
    mask = cond.view(-1, 1, 1)
    pairs1 = PairBatch(torch.arange(n, device=device), segment1 * mask, cond)
    out1 = model.stage(
        ctx, pairs1, maps, map_tokens, model.latent(latent, n, generator)
    )  # (N, B, A, T, 4)
    ctx2 = model.advance(ctx, pairs1, out1.states, out1.features)
    pairs2 = PairBatch(
        torch.arange(n * num_modes, device=device),
        (segment2 * mask).repeat_interleave(num_modes, 0),
        cond.repeat_interleave(num_modes),
    )
    out2 = model.stage(
        ctx2, pairs2, maps, map_tokens, model.latent(latent, n * num_modes, generator)
    )
    num_agents = batch.agent_hist.shape[1]
    first = out1.states.unsqueeze(2).expand(-1, -1, num_modes, -1, -1, -1)
    second = out2.states.view(n, num_modes, num_modes, num_agents, steps, 4)
    states = torch.cat([first, second], -2).reshape(n, num_modes**2, num_agents, 2 * steps, 4)
    base = None
    if out1.base is not None:
        base2 = out2.base.view(n, num_modes, num_agents, steps, 4)
        base1 = out1.base.unsqueeze(1).expand(-1, num_modes, -1, -1, -1)
        base = torch.cat([base1, base2], -2)
    log_post1 = log_post2 = None
    if model.config.latent_posterior and latent == "discrete":
        # q(b1 | context, stage-1 truth) and q(b2 | b1, stage-2 truth from where b1 ended)
        is_target = batch.agent_valid & (batch.agent_kind == 0)
        future, future_valid = batch.agent_future, batch.future_valid
        post1 = model.posterior(
            out1.context,
            ctx.hist[:, :, -1],
            future[:, :, :steps],
            future_valid[:, :, :steps],
            is_target,
        )
        post2 = model.posterior(
            out2.context,
            ctx2.hist[:, :, -1].detach(),  # (N*B, A, 4) stage 1's end under each mode
            future[:, :, steps : 2 * steps].repeat_interleave(num_modes, 0),
            future_valid[:, :, steps : 2 * steps].repeat_interleave(num_modes, 0),
            is_target.repeat_interleave(num_modes, 0),
        )
        log_post1 = F.log_softmax(post1, -1)
        log_post2 = F.log_softmax(post2, -1).view(n, num_modes, num_modes)
    return TreeOutput(
        states=states,
        log_prob1=F.log_softmax(out1.logits, -1),
        log_prob2=F.log_softmax(out2.logits, -1).view(n, num_modes, num_modes),
        log_post1=log_post1,
        log_post2=log_post2,
        base=base,
    )


def discrete_kl(log_q: torch.Tensor, log_p: torch.Tensor) -> torch.Tensor:
    """KL(q || p) over the last axis of two log-probability tensors `(..., B)` -> `(...)`."""
    return (log_q.exp() * (log_q - log_p)).sum(-1)


def elbo_terms(output: TreeOutput, per_leaf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The discrete CVAE's negative ELBO per window, enumerated over the leaves: the displacement
    `per_leaf` `(N, B^2)` expected under q(leaf) = q1[b1] q2[b2 | b1], and the KL of that
    posterior to the prior, KL(q1 || p1) + sum_b1 q1[b1] KL(q2[. | b1] || p2[. | b1]); both
    `(N,)`."""
    log_q1, log_q2 = output.log_post1, output.log_post2  # (N, B), (N, B, B)
    q_leaf = (log_q1.unsqueeze(-1) + log_q2).exp().flatten(1)  # (N, B^2), leaf b1 * B + b2
    expected = (q_leaf * per_leaf).sum(1)
    kl = discrete_kl(log_q1, output.log_prob1)
    kl = kl + (log_q1.exp() * discrete_kl(log_q2, output.log_prob2)).sum(-1)
    return expected, kl


def _circles(states: torch.Tensor, extent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Three inscribed circles along each box: centres `(..., 3, 2)` and radius `(...)`, from
    states `(..., 4)` and extents broadcast to `(..., 2)`."""
    length, width = extent[..., 0], extent[..., 1]
    offset = (length / 2 - width / 2).clamp(min=0.0)
    heading = torch.stack([torch.cos(states[..., 3]), torch.sin(states[..., 3])], -1)
    steps = states.new_tensor([-1.0, 0.0, 1.0])
    centres = (
        states[..., None, :2] + (offset[..., None, None] * steps[:, None]) * heading[..., None, :]
    )
    return centres, width / 2


def _overlap(a: tuple, b: tuple) -> torch.Tensor:
    """Summed overlap [m] of every circle pair of two broadcast circle sets."""
    centres_a, radius_a = a
    centres_b, radius_b = b
    distance = (centres_a[..., :, None, :] - centres_b[..., None, :, :]).norm(dim=-1)
    return F.relu(radius_a[..., None, None] + radius_b[..., None, None] - distance).sum((-1, -2))


def tree_losses(
    output: TreeOutput, batch: WindowBatch, config: TrainConfig, latent: str = "discrete"
) -> dict[str, torch.Tensor]:
    """The loss terms by name and their weighted `total`."""
    states = output.states  # (N, L, A, T, 4)
    n, num_leaves, num_agents, num_steps, _ = states.shape
    num_modes = output.log_prob1.shape[1]
    target = batch.agent_valid & (batch.agent_kind == 0)
    mask = (target.unsqueeze(-1) & batch.future_valid).float()  # (N, A, T)
    if config.affected_weight != 1.0:  # an unconditioned window cannot know what moved them
        affected = batch.agent_affected & (batch.is_conditioned > 0).unsqueeze(-1)
        mask = mask * (1.0 + (config.affected_weight - 1.0) * affected.float()).unsqueeze(-1)
    truth = batch.agent_future[..., :2]
    disp = (states[..., :2] - truth.unsqueeze(1)).norm(dim=-1)  # (N, L, A, T)
    count = mask.sum((1, 2))  # (N,)
    has = count > 0
    per_leaf = (disp * mask.unsqueeze(1)).sum((2, 3)) / count.clamp(min=1.0).unsqueeze(1)
    winner = per_leaf.detach().argmin(1)  # (N,)
    rows = torch.arange(n, device=states.device)
    best = per_leaf[rows, winner]
    weight = has.float() / has.float().sum().clamp(min=1.0)
    regression = (best * weight).sum()
    others = (per_leaf.mean(1) * weight).sum()
    terms = {"regression": regression, "other_leaves": others}
    if output.base is not None:  # every agent's base motion (under the winner's first mode)
        base = output.base[rows, winner // num_modes, :, :, :2]  # (N, A, 2T, 2)
        base_disp = (base - truth).norm(dim=-1)
        per_window = (base_disp * mask).sum((1, 2)) / count.clamp(min=1.0)
        terms["base_regression"] = (per_window * weight).sum()
    else:
        terms["base_regression"] = states.new_zeros(())
    if latent == "discrete":
        first, second = winner // num_modes, winner % num_modes
        ce1 = -output.log_prob1[rows, first]
        ce2 = -output.log_prob2[rows, first, second]
        terms["classification"] = ((ce1 + ce2) * weight).sum()
    else:
        terms["classification"] = states.new_zeros(())
    is_cvae = output.log_post1 is not None
    if is_cvae:
        expected, kl = elbo_terms(output, per_leaf)
        terms["expected_regression"] = (expected * weight).sum()
        terms["kl"] = (kl * weight).sum()
        first, second = winner // num_modes, winner % num_modes
        ce = -output.log_post1[rows, first] - output.log_post2[rows, first, second]
        terms["posterior_classification"] = (ce * weight).sum()
    # collisions: inscribed circles of predicted road users against the ego and each other,
    # computed only where the centres are close enough for the circles to touch
    is_road_user = batch.agent_valid & (
        (batch.agent_kind == COLLISION_KINDS[0]) | (batch.agent_kind == COLLISION_KINDS[1])
    )
    reach = batch.agent_extent.max(-1).values / 2  # (N, A) half the longer side
    ego_reach = batch.ego_extent.max(-1).values / 2  # (N,)
    ego_xy = batch.ego_future[:, None, None, :, :2]  # (N, 1, 1, T, 2)
    with torch.no_grad():
        centre_gap = (states[..., :2] - ego_xy).norm(dim=-1)  # (N, L, A, T)
        near = centre_gap < (reach[:, None, :, None] + ego_reach.view(-1, 1, 1, 1))
        near &= is_road_user[:, None, :, None] & (batch.is_conditioned > 0).view(-1, 1, 1, 1)
    w, leaf, agent, step = near.nonzero(as_tuple=True)
    ego_penalty = _overlap(
        _circles(states[w, leaf, agent, step], batch.agent_extent[w, agent]),
        _circles(batch.ego_future[w, step], batch.ego_extent[w]),
    )
    ego_count = (
        (is_road_user.float() * batch.is_conditioned[:, None]).sum() * num_leaves * num_steps
    )
    terms["ego_collision"] = ego_penalty.sum() / ego_count.clamp(min=1.0)
    every = slice(1, None, 3)  # a third of the steps is enough for a soft penalty
    sub = states[:, :, :, every]  # (N, L, A, T', 4)
    with torch.no_grad():
        xy = sub[..., :2].transpose(2, 3)  # (N, L, T', A, 2)
        centre_gap = torch.cdist(xy.flatten(0, 2), xy.flatten(0, 2)).view(*xy.shape[:-1], -1)
        pair_ok = is_road_user[:, :, None] & is_road_user[:, None, :]
        pair_ok &= torch.triu(
            torch.ones(num_agents, num_agents, dtype=torch.bool, device=states.device), 1
        )
        near = centre_gap < (reach[:, :, None] + reach[:, None, :])[:, None, None]
        near &= pair_ok[:, None, None]
    w, leaf, step, i, j = near.nonzero(as_tuple=True)
    pair_penalty = _overlap(
        _circles(sub[w, leaf, i, step], batch.agent_extent[w, i]),
        _circles(sub[w, leaf, j, step], batch.agent_extent[w, j]),
    )
    pair_count = pair_ok.float().sum() * num_leaves * sub.shape[3]
    terms["agent_collision"] = pair_penalty.sum() / pair_count.clamp(min=1.0)
    if is_cvae:  # the ELBO in place of the prior's classification toward the winner
        fit = (
            config.wta_weight * terms["regression"]
            + terms["expected_regression"]
            + config.kl_weight * terms["kl"]
            + config.posterior_winner_weight * terms["posterior_classification"]
        )
    else:
        fit = terms["regression"] + config.classification_weight * terms["classification"]
    terms["total"] = (
        fit
        + config.other_leaves_weight * terms["other_leaves"]
        + config.base_weight * terms["base_regression"]
        + config.ego_collision_weight * terms["ego_collision"]
        + config.agent_collision_weight * terms["agent_collision"]
    )
    return terms


def _learning_rate(config: TrainConfig, progress: float) -> float:
    if progress < config.warmup_fraction:
        return config.learning_rate * max(progress / config.warmup_fraction, 0.02)
    rest = (progress - config.warmup_fraction) / max(1.0 - config.warmup_fraction, 1e-9)
    return config.learning_rate * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(rest, 1.0))))


@dataclass
class TrainResult:
    model: StageModel
    steps: int
    seconds: float
    train_curve: list[tuple[int, float]]
    val_curve: list[tuple[int, float]]


def evaluate_loss(model: StageModel, windows: Windows, config: TrainConfig) -> float:
    """The mean total loss over `windows` (eval mode, discrete latent, conditioned), on the
    model's device."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    totals, weights = [], []
    with torch.no_grad():
        for first in range(0, len(windows), 64):
            part = windows.take(np.arange(first, min(first + 64, len(windows))))
            batch = WindowBatch.from_windows(part).to(device)
            totals.append(float(tree_losses(forward_tree(model, batch), batch, config)["total"]))
            weights.append(len(part))
    model.train(was_training)
    return float(np.average(totals, weights=weights)) if totals else float("nan")


class WeightAverage:
    """An exponential moving average of a model's weights (`decay` per step, less in the
    first steps: `min(decay, (1 + step) / (10 + step))`); `model` holds the average."""

    def __init__(self, model: StageModel, decay: float) -> None:
        self.model = copy.deepcopy(model).eval()
        self.decay = decay
        self.updates = 0
        for param in self.model.parameters():
            param.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: StageModel) -> None:
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        averaged = list(self.model.parameters())
        torch._foreach_lerp_(averaged, [p.detach() for p in model.parameters()], 1.0 - decay)
        for mine, theirs in zip(self.model.buffers(), model.buffers()):
            mine.copy_(theirs)


def training_step(
    model: StageModel,
    optimizer: torch.optim.Optimizer,
    batch: WindowBatch,
    config: TrainConfig,
    latent: str = "discrete",
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """One optimisation step on `batch`: both stages' tree, the losses (`tree_losses`, returned),
    backward, gradients clipped to norm 5, the optimiser's step."""
    terms = tree_losses(forward_tree(model, batch, latent, generator), batch, config, latent)
    optimizer.zero_grad(set_to_none=True)
    terms["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    optimizer.step()
    return terms


Snapshot = Callable[[int, StageModel], None]


def train(
    train_windows: Windows,
    val_windows: Windows | None,
    model_config: ModelConfig | None = None,
    config: TrainConfig | None = None,
    progress: bool = False,
    on_validation: Snapshot | None = None,
) -> TrainResult:
    """Train a fresh model for `config.minutes` (or `config.max_steps`). `on_validation(step,
    model)` is called at every validation point with the model as it would be returned then
    (the weight average where `config.ema_decay` is set; eval mode, not to be changed). The model
    trains on `config.device` (`tpp.learning.device.resolve_device`) and is returned on the CPU."""
    config = TrainConfig() if config is None else config
    previous = torch.get_num_threads()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    try:
        return _train(train_windows, val_windows, model_config, config, progress, on_validation)
    finally:
        torch.set_num_threads(previous)


def _train(
    train_windows: Windows,
    val_windows: Windows | None,
    model_config: ModelConfig | None,
    config: TrainConfig,
    progress: bool,
    on_validation: Snapshot | None = None,
) -> TrainResult:
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator(device).manual_seed(config.seed)
    model = make_model(model_config).to(device)
    model.train()
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    average = WeightAverage(model, config.ema_decay) if config.ema_decay > 0 else None

    def current() -> StageModel:
        return model if average is None else average.model

    def validate() -> None:
        if val_windows is not None and len(val_windows):
            val_curve.append((step, evaluate_loss(current(), val_windows, config)))
        if on_validation is not None:
            model.eval()
            on_validation(step, current())
            model.train()

    if val_windows is not None and len(val_windows) > config.val_windows:
        pick = np.sort(
            np.random.default_rng(config.seed + 1).choice(
                len(val_windows), config.val_windows, replace=False
            )
        )
        val_windows = val_windows.take(pick)
    budget = config.minutes * 60.0
    bar = None
    if progress and config.max_steps is not None:
        bar = tqdm(total=config.max_steps, desc="train", unit="step")
    elif progress:  # a time budget: the bar counts seconds, so it shows the time left
        bar = tqdm(
            total=budget, desc="train", bar_format="{l_bar}{bar}| {elapsed}<{remaining}{postfix}"
        )
    start = time.perf_counter()
    train_curve: list[tuple[int, float]] = []
    val_curve: list[tuple[int, float]] = []
    running = None
    step = 0
    order = rng.permutation(len(train_windows))
    cursor = 0
    while True:
        elapsed = time.perf_counter() - start
        if config.max_steps is not None and step >= config.max_steps:
            break
        if config.max_steps is None and elapsed >= budget:
            break
        if step % config.val_every == 0:
            validate()
        progress_fraction = (
            step / config.max_steps if config.max_steps is not None else elapsed / budget
        )
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(config, progress_fraction)
        if cursor + config.batch_size > len(order):
            order, cursor = rng.permutation(len(train_windows)), 0
        index = np.sort(order[cursor : cursor + config.batch_size])
        cursor += config.batch_size
        part = train_windows.take(index)
        size = len(part)
        is_conditioned = (rng.random(size) >= config.uncond_fraction).astype(float)
        mirror = rng.random(size) < config.mirror_fraction
        batch = WindowBatch.from_windows(part, is_conditioned, mirror).to(device)
        latent = "gaussian" if rng.random() < config.gaussian_fraction else "discrete"
        terms = training_step(model, optimizer, batch, config, latent, generator)
        if average is not None:
            average.update(model)
        value = float(terms["total"].detach())
        running = value if running is None else 0.98 * running + 0.02 * value
        step += 1
        if step % 10 == 0:
            train_curve.append((step, running))
        if bar is not None:
            spent = min(time.perf_counter() - start, budget)
            bar.update(1 if config.max_steps is not None else spent - bar.n)
            bar.set_postfix(
                step=step,
                loss=f"{running:.3f}",
                ade=f"{float(terms['regression'].detach()):.2f}",
                val=f"{val_curve[-1][1]:.3f}" if val_curve else "-",
            )
    validate()
    if bar is not None:
        bar.close()
    model.eval()
    trained = current().eval().cpu()
    return TrainResult(trained, step, time.perf_counter() - start, train_curve, val_curve)


LOSS_LABEL = "total loss (displacement [m] + weighted terms)"


def curves_figure(
    result: TrainResult,
    config: TrainConfig,
    model_config: ModelConfig | None = None,
    data: str = "",
):
    """The training curve as a matplotlib figure: the train loss (running mean, every 10 steps)
    and the validation loss against the optimisation step, titled with the model and the
    settings (`data` says what it trained on). The y axis is logarithmic where every loss is
    positive and they span more than a factor of 10."""
    plt = pyplot()
    model_config = ModelConfig() if model_config is None else model_config
    figure, axis = plt.subplots(figsize=(7, 4.4), dpi=100)
    values: list[float] = []
    if result.train_curve:
        steps, losses = zip(*result.train_curve)
        axis.plot(steps, losses, label="train (running mean)")
        values += losses
    if result.val_curve:
        steps, losses = zip(*result.val_curve)
        axis.plot(steps, losses, "o-", label="validation")
        values += losses
    finite = np.asarray([v for v in values if np.isfinite(v)], dtype=float)
    if len(finite) and finite.min() > 0 and finite.max() > 10 * finite.min():
        axis.set_yscale("log")
    axis.set_xlabel("optimisation step")
    axis.set_ylabel(LOSS_LABEL)
    axis.set_xlim(left=0)
    axis.grid(True, alpha=0.3)
    if values:
        axis.legend()
    kind = "CVAE" if model_config.latent_posterior else "mixture"
    axis.set_title(
        f"tpp train: {model_config.architecture} model ({kind}, hidden {model_config.hidden}, "
        f"{model_config.num_modes} modes per stage)",
        fontsize=10,
    )
    budget = (
        f"{config.max_steps} steps at most"
        if config.max_steps is not None
        else f"{config.minutes:g} min budget"
    )
    settings = (
        f"{result.steps} steps in {result.seconds / 60:.1f} min ({budget}), batch "
        f"{config.batch_size}, learning rate {config.learning_rate:g} (cosine), weight decay "
        f"{config.weight_decay:g}, seed {config.seed}, device {config.device}"
    )
    figure.text(
        0.5,
        0.01,
        settings + (f"\ndata: {data}" if data else ""),
        ha="center",
        va="bottom",
        fontsize=7.5,
        wrap=True,
    )
    figure.tight_layout(rect=(0, 0.07 if data else 0.05, 1, 1))
    return figure


def save_curves(
    result: TrainResult,
    path: str | Path,
    config: TrainConfig | None = None,
    model_config: ModelConfig | None = None,
    data: str = "",
) -> None:
    """`curves_figure` as a PNG (written atomically)."""
    figure = curves_figure(result, TrainConfig() if config is None else config, model_config, data)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    pyplot().close(figure)


def data_description(train_windows: Windows, val_windows: Windows | None) -> str:
    """What a model trained on, for the chart: window counts, logs and their folders."""
    sources = set(train_windows.sources) | set(() if val_windows is None else val_windows.sources)
    folders = sorted({Path(source).parent.name or source for source in sources})
    shown = ", ".join(folders[:4]) + (f" and {len(folders) - 4} more" if len(folders) > 4 else "")
    val = 0 if val_windows is None else len(val_windows)
    return f"{len(train_windows)} training / {val} validation windows from {len(sources)} logs" + (
        f" in {shown}" if shown else ""
    )


def train_and_save(
    out: str | Path,
    train_windows: Windows,
    val_windows: Windows | None,
    model_config: ModelConfig | None = None,
    config: TrainConfig | None = None,
    progress: bool = False,
    metadata: dict | None = None,
) -> TrainResult:
    """`train`, then the checkpoint at `out` and the curves at `out` with suffix `.png`."""

    config = TrainConfig() if config is None else config
    result = train(train_windows, val_windows, model_config, config, progress)
    info = {
        "train_config": asdict(config),
        "steps": result.steps,
        "seconds": round(result.seconds, 1),
        "train_windows": len(train_windows),
        "val_windows": 0 if val_windows is None else len(val_windows),
        "final_train_loss": result.train_curve[-1][1] if result.train_curve else None,
        "final_val_loss": result.val_curve[-1][1] if result.val_curve else None,
        "stage_steps": STAGE_STEPS,
    }
    info.update(metadata or {})
    save_checkpoint(out, result.model, info)
    save_curves(
        result,
        Path(out).with_suffix(".png"),
        config,
        model_config,
        data_description(train_windows, val_windows),
    )
    return result
