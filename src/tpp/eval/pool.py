"""Episodes run one after another, in local worker processes, or as Ray tasks; every simulator's
episodes the same way, each giving its record (`tpp.sim.protocol.episode_record`). With `batch`
above one, each worker takes `batch` episodes at a time and steps them side by side where its
simulator can (`run_batch`: the built-in one), so that their learned predictions run batched."""

from __future__ import annotations

import logging
import multiprocessing
import socket
from collections.abc import Callable, Iterator
from typing import TypeVar

from tpp.eval.simulators import (
    EvalConfig,
    make_episode_planner,
    make_episode_planners,
    open_simulator,
)
from tpp.sim.protocol import Episode, episode_record

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")


def run_episode(episode: Episode, config: EvalConfig) -> dict:
    """Simulate one episode; returns its JSON record (metrics, or the error that stopped it)."""
    try:
        simulator = open_simulator(config)
        planner = make_episode_planner(episode, simulator)
        return episode_record(episode, simulator.run(episode, planner))
    except Exception as error:  # one bad scene (or a dead SUMO) must not stop the evaluation
        log.warning("episode %s failed: %s", episode.key, error)
        return episode_record(episode, error=error)


def run_episode_batch(episodes: list[Episode], config: EvalConfig) -> list[dict]:
    """The records of `episodes`, stepped side by side where the simulator can (`run_batch`),
    else one after another. A batch that fails is run again one episode at a time, so each
    failure is its own episode's record."""
    simulator = open_simulator(config) if len(episodes) > 1 else None
    if simulator is None or not hasattr(simulator, "run_batch"):
        return [run_episode(episode, config) for episode in episodes]
    try:
        planners = make_episode_planners(episodes, simulator)
        results = simulator.run_batch(episodes, planners)
    except Exception as error:
        log.warning("a batch of %d episodes failed (%s): running each alone", len(episodes), error)
        return [run_episode(episode, config) for episode in episodes]
    return [episode_record(episode, result) for episode, result in zip(episodes, results)]


def episode_results(
    todo: list[Episode],
    config: EvalConfig,
    workers: int = 1,
    ray_address: str | None = None,
    batch: int = 1,
) -> Iterator[dict]:
    """The records of `todo` as they finish: on Ray at `ray_address` when given, else in
    `workers` local processes (one: in this process, in order); `batch` episodes at a time
    (`run_episode_batch`)."""
    if batch < 1:
        raise ValueError(f"batch must be at least 1 episode, got {batch}")
    groups = [todo[i : i + batch] for i in range(0, len(todo), batch)]
    if ray_address:
        yield from _ray_results(groups, config, ray_address)
    else:
        for records in process_map(_run_packed, [(g, config) for g in groups], workers):
            yield from records


def process_map(
    function: Callable[[T], R], items: list[T], workers: int = 1, is_ordered: bool = False
) -> Iterator[R]:
    """`function` of every item: in this process, in order, for one worker; else in `workers`
    fresh ("spawn") processes, as they finish (in order with `is_ordered`). `function` must be
    importable by name in the workers."""
    if workers <= 1:
        yield from map(function, items)
        return
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        results = pool.imap if is_ordered else pool.imap_unordered
        yield from results(function, items)


def _run_packed(args: tuple[list[Episode], EvalConfig]) -> list[dict]:
    return run_episode_batch(*args)


def _ray_results(groups: list[list[Episode]], config: EvalConfig, address: str) -> Iterator[dict]:
    """Run each group of episodes as a Ray task (one CPU each, `run_episode_batch`), yielding
    records as they finish.

    `address` as `ray.init` takes it: "local" starts a new instance on this machine (even when
    `RAY_ADDRESS` is set or a `ray start` cluster runs here), "auto" joins the cluster `RAY_ADDRESS`
    or `ray start` names (ConnectionError when there is none), "HOST:PORT" or "ray://HOST:PORT" a
    given one (a plain HOST:PORT that does not accept a connection within 10 s raises
    ConnectionError instead of Ray's minutes of retries). A Ray already initialised in this process
    is used as it is and left running; one started here is shut down at the end. The cluster's
    workers must import `tpp` and read scene files at the same paths. A task lost with its worker
    (crash, out of memory) becomes an error record, so a rerun retries it.
    """
    try:
        import ray
    except ImportError as error:
        raise ImportError("--ray needs Ray: pip install 'tpp[ray]'") from error
    is_started_here = not ray.is_initialized()
    if is_started_here:
        host, _, port = address.rpartition(":")
        if host and port.isdigit() and "://" not in address:
            try:
                socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
            except OSError as error:
                raise ConnectionError(
                    f"no Ray cluster answers at {address} ({error}); start one with "
                    "`ray start --head` or use --ray local"
                ) from error
        ray.init(address=address, log_to_driver=False)
    pending: list = []
    try:
        remote = ray.remote(run_episode_batch)
        shared_config = ray.put(config)
        group_of = {remote.remote(group, shared_config): group for group in groups}
        pending = list(group_of)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                records = ray.get(done[0])
            except ray.exceptions.RayError as error:
                message = str(error).strip().splitlines()
                reason = f"{type(error).__name__}: {message[0] if message else ''}"
                records = []
                for episode in group_of[done[0]]:
                    log.warning("episode %s lost on Ray: %s", episode.key, error)
                    records.append(episode_record(episode, error=reason))
            yield from records
    finally:
        for ref in pending:  # left when the caller stops early
            ray.cancel(ref)
        if is_started_here:
            ray.shutdown()
