"""The learned behaviour model: ego-conditioned, multi-stage, multi-modal and scene-centric.

One call of the model predicts one stage for a batch of *pairs* (an ego tree node and a parent
scenario node) that read a smaller batch of *contexts* (the scene's history as that parent
scenario node left it), so identical work is done once:

1. `encode_map`: one token per lane segment (`SEGMENT_POINTS` points in the scene frame), once
   per scene.
2. `encode_context`: one token per agent and one for the ego. Each agent's history steps are
   tokens pooled by attention across time (query: the agent's current state); then attention to
   the `MAP_NEIGHBOURS` nearest lane segments and across agents, both with relative-pose
   encodings (the other token's pose in the agent's own frame) added to keys and values. With
   `ModelConfig.leader_features` each token also reads, as a car follower would, the gap to the
   nearest road user ahead in a narrow and a wide strip and its speed, and the gap behind
   (`leader_features`).
3. `decode`: per pair, every agent token is fused with the ego's stage segment expressed in that
   agent's frame (the conditioning; zeroed for the unconditioned ablation); a head over the pooled
   agents and the ego segment gives the probabilities of `B` joint modes (a discrete latent
   shared by all agents of the scene: its prior; with `ModelConfig.latent_posterior` a
   recognition head, `StageModel.posterior`, also reads the stage's true future and the model
   trains as a discrete CVAE, see `tpp.learning.training`); per mode and agent an MLP outputs
   (accel, yaw rate) per step, bounded by `tanh`, integrated through the unicycle (`integrate`,
   speed >= 0), so every predicted motion is dynamically feasible. With `ModelConfig.base_head`
   the per-mode outputs are offsets added to one base output per agent, whose own motion
   (`StageOutput.base`) training fits to every agent's truth. With `ModelConfig.turn_prior`
   (on by default) the yaw rates also hold a learnt share of each agent's own yaw rate now
   (`turn_shift`): between constant velocity and a constant turn; `ModelConfig.dropout` acts in
   training only. The Gaussian-latent variant
   feeds `B` samples of a continuous latent instead of the mode embeddings (equal
   probabilities).
4. `advance`: the next stage's contexts, one per (pair, mode): the history window moved forward
   by the predicted states (the oldest steps dropped) and the ego's segment appended to its own.

Steps 3 and 4 live in `StageModel`, which the raster encoders (`tpp.learning.raster_models`)
share; `make_model` builds the architecture a `ModelConfig` names.

Stage `k` reads the ego's segments up to stage `k` only, so causal consistency holds by
construction. Coordinates are in the scene frame (the ego's pose now), divided by `POS_SCALE`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from tpp.learning.config import EGO_SAMPLES, ModelConfig
from tpp.prediction.kinematic import TURN_RATE_STEPS  # the "ctr" predictor's, in numpy

POS_SCALE = 20.0  # [m]
SPEED_SCALE = 10.0  # [m/s]
EXTENT_SCALE = 5.0  # [m]
OFFSET_SCALE = 1.0  # [m] the posterior's offsets from constant velocity
MAX_ACCEL = 4.0  # [m/s^2]
MAX_DECEL = 8.0  # [m/s^2]
MAX_YAW_RATE = 1.0  # [rad/s]
NUM_KINDS = 4  # tpp.types.AgentType
STATIC_KIND = 3  # AgentType.STATIC: never moves
MAP_NEIGHBOURS = 8  # lane segments each agent attends to
NEG = -1e9


@dataclass
class MapBatch:
    """Lane segments of `W` scenes: `points` `(W, L, P, 2)` scene frame [m]; `valid` `(W, L)`."""

    points: Tensor
    valid: Tensor


@dataclass
class ContextBatch:
    """`C` scene histories.

    `hist`: `(C, A, H, 4)` agent states, scene frame; `hist_valid`: `(C, A, H)`; `agent_valid`:
    `(C, A)`; `extent`: `(C, A, 2)`; `kind`: `(C, A)` long; `ego_hist`: `(C, H, 4)`;
    `ego_hist_valid`: `(C, H)`; `ego_extent`: `(C, 2)`; `scene`: `(C,)` long, the row of the
    `MapBatch`; `stage`: the 0-based stage these histories start; `features`: `(C, A + 1, F)`
    per-token features an encoder rolls forward from an earlier stage (None: none yet).
    """

    hist: Tensor
    hist_valid: Tensor
    agent_valid: Tensor
    extent: Tensor
    kind: Tensor
    ego_hist: Tensor
    ego_hist_valid: Tensor
    ego_extent: Tensor
    scene: Tensor
    stage: int
    features: Tensor | None = None


@dataclass
class PairBatch:
    """`Q` (ego node, parent scenario node) pairs: `context` `(Q,)` long into the `ContextBatch`;
    `ego_segment`: `(Q, T + 1, 4)` the ego's stage states from the stage start, scene frame;
    `is_conditioned`: `(Q,)` float, 0 masks the ego segment (the unconditioned ablation)."""

    context: Tensor
    ego_segment: Tensor
    is_conditioned: Tensor


@dataclass
class StageOutput:
    """`states`: `(Q, B, A, T, 4)` scene frame; `logits`: `(Q, B)` the prior's mode scores;
    `controls`: `(Q, B, A, T, 2)` [m/s^2, rad/s]; `context`: `(Q, 4d)` the pooled scene
    context the prior reads (and the posterior, in training); `features`: `(C, A + 1, F)`
    per-context token features for `advance` to roll forward (None: the encoder keeps none);
    `base`: `(Q, A, T, 4)` the base motion the modes offset (None: `ModelConfig.base_head` off).
    """

    states: Tensor
    logits: Tensor
    controls: Tensor
    context: Tensor | None = None
    features: Tensor | None = None
    base: Tensor | None = None


def stack_last(tensors: list[Tensor]) -> Tensor:
    """`torch.stack(tensors, -1)`, the same numbers, written one slice at a time into a fresh
    tensor: on a CPU about four times as fast for the large tensors of a stage."""
    first = tensors[0]
    out = first.new_empty((*first.shape, len(tensors)))
    for i, tensor in enumerate(tensors):
        out[..., i] = tensor
    return out


def integrate(start: Tensor, controls: Tensor, dt: float) -> Tensor:
    """The unicycle as in `tpp.dynamics.rollout`, differentiable: `start` `(..., 4)`, `controls`
    `(..., T, 2)` -> states `(..., T, 4)` after each step (speed clipped at 0).

    Without a loop over steps: the clipped speed `v[t] = max(v[t-1] + a[t] dt, 0)` is Lindley's
    recursion, `v[t] = s[t] - min(0, min over u <= t of s[u])` with `s` the unclipped running sum
    from `v[0]`; yaw and position are running sums."""
    x0, y0, v0, yaw0 = start.unbind(-1)
    accel, yaw_rate = controls.unbind(-1)
    unclipped = v0.unsqueeze(-1) + torch.cumsum(accel * dt, -1)  # (..., T)
    speed = unclipped
    # every clip is 0 where no speed goes below 0: a CPU skips it then (elsewhere the test
    # would wait for the device)
    if unclipped.device.type != "cpu" or bool((unclipped < 0).any()):
        speed = unclipped - torch.cummin(unclipped, -1).values.clamp(max=0.0)
    yaw = yaw0.unsqueeze(-1) + torch.cumsum(yaw_rate * dt, -1)
    speed_before = torch.cat([v0.unsqueeze(-1), speed[..., :-1]], -1)
    yaw_before = torch.cat([yaw0.unsqueeze(-1), yaw[..., :-1]], -1)
    step = speed_before * dt
    x = x0.unsqueeze(-1) + torch.cumsum(step * torch.cos(yaw_before), -1)
    y = y0.unsqueeze(-1) + torch.cumsum(step * torch.sin(yaw_before), -1)
    return stack_last([x, y, speed, yaw])


LATERAL_SCALE = 3.0  # [m/s^2]


def current_yaw_rate(hist: Tensor, hist_valid: Tensor, dt: float) -> Tensor:
    """`(..., A)` each agent's yaw rate now [rad/s] from its heading over the last
    `TURN_RATE_STEPS` steps of `hist` `(..., A, H, 4)`, 0 where those are not all recorded
    (`hist_valid` `(..., A, H)`), clipped to `MAX_YAW_RATE`."""
    k = TURN_RATE_STEPS
    change = hist[..., -1, 3] - hist[..., -1 - k, 3]
    change = torch.atan2(torch.sin(change), torch.cos(change))
    seen = hist_valid[..., -1 - k :].all(-1)
    return (change / (k * dt)).clamp(-MAX_YAW_RATE, MAX_YAW_RATE) * seen


def bound_controls(raw: Tensor) -> Tensor:
    """Raw decoder outputs `(..., 2)` to bounded (accel, yaw rate), slope 1 at 0."""
    scale = torch.where(raw[..., 0] >= 0, MAX_ACCEL, MAX_DECEL)
    accel = scale * torch.tanh(raw[..., 0] / scale)
    yaw_rate = MAX_YAW_RATE * torch.tanh(raw[..., 1] / MAX_YAW_RATE)
    return stack_last([accel, yaw_rate])


def relative_pose(states: Tensor, origin: Tensor) -> Tensor:
    """Poses `(..., 4)` in the frames of `origin` `(..., 4)` (broadcast): `(..., 5)`
    `[dx, dy] / POS_SCALE, cos, sin of the heading difference, speed / SPEED_SCALE`."""
    states, origin = torch.broadcast_tensors(states, origin)
    cos, sin = torch.cos(origin[..., 3]), torch.sin(origin[..., 3])
    dx = states[..., 0] - origin[..., 0]
    dy = states[..., 1] - origin[..., 1]
    dyaw = states[..., 3] - origin[..., 3]
    return stack_last(
        [
            (cos * dx + sin * dy) / POS_SCALE,
            (-sin * dx + cos * dy) / POS_SCALE,
            torch.cos(dyaw),
            torch.sin(dyaw),
            states[..., 2] / SPEED_SCALE,
        ]
    )


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class RelativeAttention(nn.Module):
    """Multi-head attention of queries `x` `(C, N, d)` over keys and values `kv` `(C, M, 2d)`
    shared by all queries or `(C, N, M, 2d)` per query (`project` them from tokens first), with
    the relative encoding `rel` `(C, N, M, r)` (the key's pose in the query's frame) as a
    per-head logit bias and, pooled by the attention weights, as an extra value; `mask`
    `(C, N, M)` true where a key may be read. Residual, layer norm and feed-forward; `dropout`
    on both residual branches in training."""

    def __init__(self, hidden: int, rel_dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = nn.Dropout(dropout)
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(hidden, 2 * hidden)
        self.bias = mlp([rel_dim, 16, heads])
        self.out = nn.Linear(hidden, hidden)
        self.rel_out = nn.Linear(heads * rel_dim, hidden)
        self.norm1 = nn.LayerNorm(hidden)
        self.ffn = mlp([hidden, 2 * hidden, hidden])
        self.norm2 = nn.LayerNorm(hidden)

    def project(self, tokens: Tensor) -> Tensor:
        return self.kv(tokens)

    def forward(self, x: Tensor, kv: Tensor, rel: Tensor, mask: Tensor) -> Tensor:
        c, n, d = x.shape
        h = self.heads
        q = self.q(x).view(c, n, h, d // h) / math.sqrt(d // h)
        k, v = kv.chunk(2, -1)
        if kv.dim() == 3:  # shared keys
            k = k.reshape(c, -1, h, d // h)
            v = v.reshape(c, -1, h, d // h)
            logits = torch.einsum("cnhe,cmhe->cnmh", q, k)
        else:
            k = k.reshape(c, n, -1, h, d // h)
            v = v.reshape(c, n, -1, h, d // h)
            logits = torch.einsum("cnhe,cnmhe->cnmh", q, k)
        logits = (logits + self.bias(rel)).masked_fill(~mask.unsqueeze(-1), NEG)
        weight = torch.softmax(logits, dim=2) * mask.any(-1)[..., None, None]  # none: 0
        if kv.dim() == 3:
            pooled = torch.einsum("cnmh,cmhe->cnhe", weight, v)
        else:
            pooled = torch.einsum("cnmh,cnmhe->cnhe", weight, v)
        rel_pooled = torch.einsum("cnmh,cnmr->cnhr", weight, rel)
        update = self.out(pooled.reshape(c, n, d)) + self.rel_out(rel_pooled.reshape(c, n, -1))
        x = self.norm1(x + self.dropout(update))
        return self.norm2(x + self.dropout(self.ffn(x)))


class StageModel(nn.Module):
    """What every scene encoder shares: the ego conditioning, the joint-mode head and latents, the
    control decoder integrated through the unicycle (`decode`) and the roll-forward of contexts
    (`advance`). A subclass builds its encoder in `__init__`, then calls `build_heads`, and
    provides `encode_map(maps)` and `encode_context(ctx, maps, map_tokens) -> (C, A + 1, d)`
    tokens (the agents', then the ego's); an encoder that rolls features forward overrides
    `encode` instead."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def build_heads(self) -> None:
        config = self.config
        d, steps = config.hidden, config.stage_steps
        ego_dim = 5 * len(EGO_SAMPLES) + 1
        self.condition = mlp([d + ego_dim, d, d])
        self.condition_norm = nn.LayerNorm(d)
        self.ego_global = mlp([ego_dim, d, d])
        self.mode_head = mlp([4 * d, d, config.num_modes])
        self.mode_embedding = nn.Embedding(config.num_modes, d)
        self.gaussian = nn.Linear(config.gaussian_dim, d)
        self.decoder_in = nn.Linear(d, d)
        self.decoder = mlp([d, 32, 2 * steps])
        decoders = [self.decoder]
        if config.base_head:
            self.base_decoder = mlp([d, d, 2 * steps])
            decoders.append(self.base_decoder)
        if config.turn_prior:
            self.turn_gate = mlp([d + 2, 32, 1])
        with torch.no_grad():  # start near constant velocity
            for decoder in decoders:
                decoder[-1].weight.mul_(0.1)
                decoder[-1].bias.zero_()
        if config.latent_posterior:  # built last: the other heads initialise as without it
            self.future_encoder = mlp([8 * steps, d, d])
            self.posterior_head = mlp([6 * d, d, config.num_modes])

    def posterior(
        self,
        context: Tensor,
        start: Tensor,
        future: Tensor,
        future_valid: Tensor,
        is_target: Tensor,
    ) -> Tensor:
        """`(Q, B)` the recognition network's mode scores, q(mode | context, future), one per
        pair like the prior (training only; prediction uses the prior). `context` `(Q, 4d)`
        (`StageOutput.context`); `start` `(Q, A, 4)` the agents' poses at the stage start;
        `future` `(Q, A, T, 4)` their true states over the stage, `future_valid` `(Q, A, T)`;
        `is_target` `(Q, A)` the agents whose future is read."""
        if not self.config.latent_posterior:
            raise ValueError("this model has no posterior: ModelConfig.latent_posterior=False")
        seen = future_valid & is_target.unsqueeze(-1)  # (Q, A, T)
        rel = relative_pose(future, start.unsqueeze(2))  # (Q, A, T, 5)
        # and the offset [m] from holding the start's speed and heading, where modes differ
        time = self.config.dt * torch.arange(
            1, future.shape[2] + 1, dtype=rel.dtype, device=rel.device
        )
        ahead = start[..., 2:3] * time / POS_SCALE  # (Q, A, T)
        offset = torch.stack([rel[..., 0] - ahead, rel[..., 1]], -1) * POS_SCALE / OFFSET_SCALE
        steps = torch.cat([rel, offset, seen.unsqueeze(-1).to(rel.dtype)], -1)
        steps = steps * seen.unsqueeze(-1)  # (Q, A, T, 8)
        x = self.future_encoder(steps.flatten(-2))  # (Q, A, d)
        has = seen.any(-1)  # (Q, A)
        weight = has.unsqueeze(-1).to(x.dtype)
        mean = (x * weight).sum(1) / weight.sum(1).clamp(min=1.0)
        peak = x.masked_fill(~has.unsqueeze(-1), NEG).amax(1).clamp(min=-10.0)
        return self.posterior_head(torch.cat([context, mean, peak], -1))

    # -- 3. decode -----------------------------------------------------------------------------
    def latent(self, kind: str, num_pairs: int, generator: torch.Generator | None = None) -> Tensor:
        """`(Q or 1, B, d)` the mode embeddings ("discrete") or `B` Gaussian samples per pair
        ("gaussian"; `num_pairs` 1 shares them across pairs), drawn on `generator`'s device and
        moved to the model's."""
        weight = self.mode_embedding.weight
        if kind == "discrete":
            return weight.unsqueeze(0)
        if kind == "gaussian":
            shape = (num_pairs, self.config.num_modes, self.config.gaussian_dim)
            device = weight.device if generator is None else generator.device
            z = torch.randn(shape, generator=generator, device=device)
            return self.gaussian(z.to(weight.device))
        raise ValueError(f"latent must be 'discrete' or 'gaussian', got {kind!r}")

    def decode(
        self,
        tokens: Tensor,
        ctx: ContextBatch,
        pairs: PairBatch,
        latent: Tensor,
        outputs: Tensor | None = None,
    ) -> StageOutput:
        """One stage for every pair: `tokens` `(C, A + 1, d)` from `encode_context`, `latent`
        `(Q or 1, B, d)` from `latent`. `outputs` `(Q, A')` (None: all `A`): the agents, by
        column, whose motion is decoded; every agent still shapes the modes' probabilities, and
        each agent's motion is the one decoding all of them gives it (a last stage, whose
        motion no later context reads, needs only the agents its reader keeps)."""
        config = self.config
        index = pairs.context
        agent_tokens = tokens[index, :-1]  # (Q, A, d)
        ego_token = tokens[index, -1]  # (Q, d)
        start = ctx.hist[index, :, -1]  # (Q, A, 4)
        valid = ctx.agent_valid[index]  # (Q, A)
        cond = pairs.is_conditioned.to(start.dtype)  # (Q,)
        segment = pairs.ego_segment[:, list(EGO_SAMPLES)]  # (Q, S, 4)
        ego_rel = relative_pose(segment.unsqueeze(1), start.unsqueeze(2))  # (Q, A, S, 5)
        ego_rel = torch.cat(
            [
                ego_rel.flatten(-2) * cond.view(-1, 1, 1),
                cond.view(-1, 1, 1).expand(*valid.shape, 1),
            ],
            -1,
        )
        x = self.condition_norm(
            agent_tokens + self.condition(torch.cat([agent_tokens, ego_rel], -1))
        )  # (Q, A, d)
        ego_own = relative_pose(segment, torch.zeros_like(segment)).flatten(-2)
        ego_own = torch.cat([ego_own * cond.view(-1, 1), cond.view(-1, 1)], -1)
        weight = valid.unsqueeze(-1).to(x.dtype)
        mean = (x * weight).sum(1) / weight.sum(1).clamp(min=1.0)
        peak = x.masked_fill(~valid.unsqueeze(-1), NEG).amax(1).clamp(min=-10.0)
        pooled = torch.cat([mean, peak, self.ego_global(ego_own), ego_token], -1)
        logits = self.mode_head(pooled)  # (Q, B)
        yaw_rate = current_yaw_rate(ctx.hist, ctx.hist_valid, config.dt)[index]  # (Q, A)
        is_static = ctx.kind[index] == STATIC_KIND  # (Q, A)
        if outputs is not None:  # the decoded agents only, from here on
            rows = torch.arange(len(index), device=index.device).unsqueeze(1)
            x, start = x[rows, outputs], start[rows, outputs]
            yaw_rate, is_static = yaw_rate[rows, outputs], is_static[rows, outputs]
        num_agents = x.shape[1]
        hidden = F.relu(self.decoder_in(x).unsqueeze(1) + latent.unsqueeze(2))  # (Q, B, A', d)
        raw = self.decoder(hidden).view(*hidden.shape[:3], config.stage_steps, 2)
        is_static = is_static.view(-1, 1, num_agents, 1, 1)
        begin = torch.where(
            is_static.view(-1, num_agents, 1),
            start * start.new_tensor([1.0, 1.0, 0.0, 1.0]),
            start,
        )  # (Q, A', 4)
        base = None
        if config.base_head:  # the modes are offsets of one base motion per agent
            base_raw = self.base_decoder(x).view(*x.shape[:2], config.stage_steps, 2)
            if config.turn_prior:
                base_raw = base_raw + self.turn_shift(x, yaw_rate, start[..., 2])
            raw = raw + base_raw.unsqueeze(1)
            base_controls = bound_controls(base_raw).masked_fill(is_static[:, 0], 0.0)
            base = integrate(begin, base_controls, config.dt)  # (Q, A', T, 4)
        elif config.turn_prior:
            raw = raw + self.turn_shift(x, yaw_rate, start[..., 2]).unsqueeze(1)
        controls = bound_controls(raw).masked_fill(is_static, 0.0)
        begin = begin.unsqueeze(1).expand(-1, latent.shape[1], -1, -1)
        states = integrate(begin, controls, config.dt)  # (Q, B, A', T, 4)
        return StageOutput(
            states=states, logits=logits, controls=controls, context=pooled, base=base
        )

    def turn_shift(self, x: Tensor, yaw_rate: Tensor, speed: Tensor) -> Tensor:
        """`(Q, A, 1, 2)` raw controls to add at every step: zero acceleration and a share in
        (0, 1) of each agent's yaw rate now (`yaw_rate` `(Q, A)`, `current_yaw_rate`), the share
        read by a small head from its fused token `x` `(Q, A, d)`, its yaw rate and lateral
        acceleration (`speed` `(Q, A)` now). Share 0 is constant velocity, 1 a constant turn:
        turning cars in town keep turning, where on a highway the yaw rate of a smoothed track
        is mostly noise."""
        cues = torch.stack([yaw_rate / MAX_YAW_RATE, yaw_rate * speed / LATERAL_SCALE], -1)
        share = torch.sigmoid(self.turn_gate(torch.cat([x, cues], -1)))  # (Q, A, 1)
        shift = torch.cat([torch.zeros_like(share), share * yaw_rate.unsqueeze(-1)], -1)
        return shift.unsqueeze(-2)

    # -- 4. advance ----------------------------------------------------------------------------
    def advance(
        self,
        ctx: ContextBatch,
        pairs: PairBatch,
        states: Tensor,
        features: Tensor | None = None,
    ) -> ContextBatch:
        """The next stage's contexts, one per (pair, mode), row `q * B + b`: every history moved
        forward by `states` `(Q, B, A, T, 4)` and the ego's by its segment (conditioned pairs;
        an unconditioned pair's ego history is masked out, its motion being unknown).
        `features` `(C, A + 1, F)` (`StageOutput.features`, else the context's own) are
        carried to the new contexts."""
        num_modes = states.shape[1]
        num_hist = ctx.hist.shape[2]
        features = ctx.features if features is None else features
        index = pairs.context.repeat_interleave(num_modes)  # (Q*B,)
        flat = states.flatten(0, 1)  # (Q*B, A, T, 4)
        hist = torch.cat([ctx.hist[index], flat], 2)[:, :, -num_hist:]
        future_valid = ctx.agent_valid[index].unsqueeze(-1).expand(*flat.shape[:3])
        hist_valid = torch.cat([ctx.hist_valid[index], future_valid], 2)[:, :, -num_hist:]
        segment = pairs.ego_segment.repeat_interleave(num_modes, 0)[:, 1:]  # (Q*B, T, 4)
        ego_hist = torch.cat([ctx.ego_hist[index], segment], 1)[:, -num_hist:]
        cond = pairs.is_conditioned.repeat_interleave(num_modes) > 0
        seg_valid = cond.view(-1, 1).expand(-1, segment.shape[1])
        ego_valid = torch.cat([ctx.ego_hist_valid[index] & cond.view(-1, 1), seg_valid], 1)
        return ContextBatch(
            hist=hist,
            hist_valid=hist_valid,
            agent_valid=ctx.agent_valid[index],
            extent=ctx.extent[index],
            kind=ctx.kind[index],
            ego_hist=ego_hist,
            ego_hist_valid=ego_valid[:, -num_hist:],
            ego_extent=ctx.ego_extent[index],
            scene=ctx.scene[index],
            stage=ctx.stage + 1,
            features=None if features is None else features[index],
        )

    def stage(
        self,
        ctx: ContextBatch,
        pairs: PairBatch,
        maps: MapBatch,
        map_tokens: Tensor,
        latent: Tensor,
        outputs: Tensor | None = None,
    ) -> StageOutput:
        """One stage: `encode` (the subclass's encoder), then `decode` (of the `outputs` agents;
        None: all)."""
        tokens, features = self.encode(ctx, maps, map_tokens)
        output = self.decode(tokens, ctx, pairs, latent, outputs)
        return dataclasses.replace(output, features=features)

    def encode(
        self, ctx: ContextBatch, maps: MapBatch, map_tokens: Tensor
    ) -> tuple[Tensor, Tensor | None]:
        """`(C, A + 1, d)` tokens and the features to roll forward (None here: the encoder
        re-reads the whole history at every stage)."""
        return self.encode_context(ctx, maps, map_tokens), None


class BehaviorModel(StageModel):
    """See the module docstring. All methods take and return the batch dataclasses above."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__(ModelConfig() if config is None else config)
        config = self.config
        d = config.hidden
        self.map_encoder = mlp([SEGMENT_FEATURES, d, d])
        self.step_encoder = nn.Linear(6 + config.num_hist, d)
        leader = LEADER_FEATURES if config.leader_features else 0
        self.agent_encoder = mlp([STATIC_FEATURES + leader + 6 * config.num_hist, d, d])
        self.time_q = nn.Linear(d, d)
        self.time_out = nn.Linear(d, d)
        self.time_norm = nn.LayerNorm(d)
        self.stage_embedding = nn.Embedding(8, d)
        self.map_attention = RelativeAttention(
            d, MAP_REL_FEATURES, config.num_heads, config.dropout
        )
        self.social = nn.ModuleList(
            RelativeAttention(d, 6, config.num_heads, config.dropout)
            for _ in range(config.num_social_layers)
        )
        self.token_dropout = nn.Dropout(config.dropout)
        self.build_heads()

    # -- 1. map --------------------------------------------------------------------------------
    def encode_map(self, maps: MapBatch) -> Tensor:
        """`(W, L, d)` one token per lane segment."""
        return self.map_encoder(segment_features(maps.points).flatten(-2))

    # -- 2. context ----------------------------------------------------------------------------
    def encode_context(self, ctx: ContextBatch, maps: MapBatch, map_tokens: Tensor) -> Tensor:
        """`(C, A + 1, d)`: the agents' tokens, then the ego's."""
        tokens = token_inputs(ctx)
        current, token_valid, hist_valid = tokens.current, tokens.valid, tokens.hist_valid
        static, steps = tokens.static, tokens.steps
        if self.config.leader_features:
            static = torch.cat([static, leader_features(current, token_valid)], -1)
        c, n, num_hist = hist_valid.shape
        d = self.config.hidden
        token = self.agent_encoder(torch.cat([static, steps.flatten(-2)], -1))
        token = self.token_dropout(token) + self.stage_embedding.weight[ctx.stage]
        # attention across time: step tokens pooled by a query from the agent's token
        position = torch.eye(num_hist, dtype=steps.dtype, device=steps.device).expand(
            c, n, num_hist, num_hist
        )
        step_tokens = F.relu(self.step_encoder(torch.cat([steps, position], -1)))  # (C,A+1,H,d)
        logits = (self.time_q(token).unsqueeze(2) * step_tokens).sum(-1) / math.sqrt(d)
        weight = torch.softmax(logits.masked_fill(~hist_valid, NEG), -1)
        token = self.time_norm(token + self.time_out((weight.unsqueeze(-1) * step_tokens).sum(2)))
        # attention to the nearest lane segments
        points = maps.points[ctx.scene]  # (C, L, P, 2)
        seg_valid = maps.valid[ctx.scene]  # (C, L)
        num_neighbours = min(MAP_NEIGHBOURS, points.shape[1])
        if num_neighbours:
            with torch.no_grad():  # by the segments' first, middle and last points
                probe = points[:, :, [0, points.shape[2] // 2, -1]]  # (C, L, 3, 2)
                gap = (probe.unsqueeze(1) - current[:, :, None, None, :2]).square().sum(-1)
                gap = gap.amin(-1).masked_fill(~seg_valid.unsqueeze(1), 1e18)  # (C, A+1, L)
                nearest = gap.topk(num_neighbours, dim=-1, largest=False).indices  # (C, A+1, K)
            row = torch.arange(c, device=nearest.device).view(c, 1, 1)
            near_points = points[row, nearest]  # (C, A+1, K, P, 2)
            near_valid = seg_valid[row, nearest] & token_valid.unsqueeze(-1)
            map_kv = self.map_attention.project(map_tokens)  # (W, L, 2d), once per scene
            near_kv = map_kv[ctx.scene.view(c, 1, 1), nearest]  # (C, A+1, K, 2d)
            rel = map_relative(near_points, current)
            token = self.map_attention(token, near_kv, rel, near_valid)
        return social_attention(self.social, token, current, token_valid)


@dataclass
class TokenInputs:
    """Per-token inputs of `C` contexts' `A + 1` tokens (the agents, then the ego):
    `current` `(C, A + 1, 4)` states now; `valid` `(C, A + 1)`; `hist_valid` `(C, A + 1, H)`;
    `static` `(C, A + 1, STATIC_FEATURES)` the pose in the scene frame, extent, kind one-hot and
    an is-ego flag; `steps` `(C, A + 1, H, 6)` the history steps in the token's current frame and
    their validity (zero where invalid)."""

    current: Tensor
    valid: Tensor
    hist_valid: Tensor
    static: Tensor
    steps: Tensor


STATIC_FEATURES = 5 + 2 + NUM_KINDS + 1


def token_inputs(ctx: ContextBatch) -> TokenInputs:
    """The inputs every encoder reads per agent and ego (see `TokenInputs`)."""
    hist = torch.cat([ctx.hist, ctx.ego_hist.unsqueeze(1)], 1)  # (C, A+1, H, 4)
    hist_valid = torch.cat([ctx.hist_valid, ctx.ego_hist_valid.unsqueeze(1)], 1)
    token_valid = torch.cat([ctx.agent_valid, ctx.ego_hist_valid[:, -1:]], 1)  # (C, A+1)
    c, n = hist.shape[:2]
    current = hist[:, :, -1]  # (C, A+1, 4)
    extent = torch.cat([ctx.extent, ctx.ego_extent.unsqueeze(1)], 1)
    kind = torch.cat([ctx.kind, torch.zeros_like(ctx.kind[:, :1])], 1)
    is_ego = hist.new_zeros(c, n, 1)
    is_ego[:, -1] = 1.0
    static = torch.cat(
        [
            relative_pose(current, torch.zeros_like(current)),
            extent / EXTENT_SCALE,
            F.one_hot(kind.clamp(0, NUM_KINDS - 1), NUM_KINDS).to(hist.dtype),
            is_ego,
        ],
        -1,
    )
    steps = torch.cat(
        [relative_pose(hist, current.unsqueeze(2)), hist_valid.unsqueeze(-1).to(hist.dtype)],
        -1,
    ) * hist_valid.unsqueeze(-1)  # (C, A+1, H, 6)
    return TokenInputs(current, token_valid, hist_valid, static, steps)


LEADER_FEATURES = 7
LEADER_LANES = (1.0, 2.5)  # [m] half widths of the strips ahead a leader is looked for in
LEADER_RANGE = 80.0  # [m] gaps are capped at this (and "none ahead" reads as it)


def leader_features(current: Tensor, valid: Tensor) -> Tensor:
    """`(C, N, LEADER_FEATURES)` per token of `current` `(C, N, 4)` (`valid` `(C, N)`): for each
    strip of `LEADER_LANES` ahead, the gap [m] to the nearest other token's centre in it and that
    token's speed minus its own; the gap to the nearest behind in the narrow strip; gaps /
    `LEADER_RANGE`, speeds / SPEED_SCALE."""
    n = valid.shape[1]
    with torch.no_grad():
        rel = relative_pose(current.unsqueeze(1), current.unsqueeze(2))  # (C, i, j, 5)
        along, across = rel[..., 0] * POS_SCALE, rel[..., 1] * POS_SCALE
        other = valid.unsqueeze(1) & ~torch.eye(n, dtype=torch.bool, device=valid.device).unsqueeze(
            0
        )
        speed = current[..., 2]
        out = []
        for half_width in LEADER_LANES:
            ahead = other & (along > 0) & (across.abs() < half_width)
            gap = along.masked_fill(~ahead, LEADER_RANGE).clamp(max=LEADER_RANGE)
            gap, j = gap.min(-1)  # (C, N)
            closing = speed.gather(1, j) - speed
            out += [gap / LEADER_RANGE, closing * (gap < LEADER_RANGE) / SPEED_SCALE]
        behind = other & (along < 0) & (across.abs() < LEADER_LANES[0])
        gap_behind = (-along).masked_fill(~behind, LEADER_RANGE).clamp(max=LEADER_RANGE)
        out.append(gap_behind.min(-1).values / LEADER_RANGE)
        has_ahead = (out[0] < 1.0).to(current.dtype)
        out += [has_ahead, (out[2] < 1.0).to(current.dtype)]
        return torch.stack(out, -1) * valid.unsqueeze(-1)


def social_attention(
    layers: nn.ModuleList, token: Tensor, current: Tensor, valid: Tensor
) -> Tensor:
    """`RelativeAttention` `layers` across the valid tokens `(C, N, d)` of each context, with
    the other token's pose `current` `(C, N, 4)` in the reader's frame and their distance."""
    c, n = valid.shape
    rel = relative_pose(current.unsqueeze(1), current.unsqueeze(2))  # (C, i, j, 5)
    distance = rel[..., :2].norm(dim=-1, keepdim=True)
    rel = torch.cat([rel, distance], -1)
    mask = valid.unsqueeze(1).expand(c, n, n)
    for layer in layers:
        token = layer(token, layer.project(token), rel, mask)
    return token


SEGMENT_FEATURES = 8 * 4  # SEGMENT_POINTS x (x, y, direction)
MAP_REL_FEATURES = 3 * 2 + 4


def segment_features(points: Tensor) -> Tensor:
    """`(..., P, 4)`: every point's position / POS_SCALE and the unit travel direction."""
    delta = points[..., 1:, :] - points[..., :-1, :]
    delta = torch.cat([delta, delta[..., -1:, :]], -2)
    direction = delta / delta.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    return torch.cat([points / POS_SCALE, direction], -1)


def map_relative(points: Tensor, pose: Tensor) -> Tensor:
    """Lane segments `(C, N, K, P, 2)` in the frames of poses `(C, N, 4)`: `(C, N, K, 10)` the
    first, middle and last point / POS_SCALE and the first and last unit directions."""
    cos = torch.cos(pose[..., 3])[:, :, None, None]
    sin = torch.sin(pose[..., 3])[:, :, None, None]
    dx = points[..., 0] - pose[:, :, None, None, 0]
    dy = points[..., 1] - pose[:, :, None, None, 1]
    local = stack_last([cos * dx + sin * dy, -sin * dx + cos * dy])  # (C, N, K, P, 2)
    num_points = points.shape[-2]
    picked = local[..., [0, num_points // 2, num_points - 1], :].flatten(-2) / POS_SCALE
    first = local[..., 1, :] - local[..., 0, :]
    last = local[..., -1, :] - local[..., -2, :]
    last = torch.where(last.norm(dim=-1, keepdim=True) > 1e-6, last, first)
    first = first / first.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    last = last / last.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    return torch.cat([picked, first, last], -1)
