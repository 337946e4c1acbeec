"""Episodes run one after another, in local worker processes, or as Ray tasks; every simulator's
episodes the same way, each giving its record (`tpp.sim.protocol.episode_record`)."""

from __future__ import annotations

import logging
import multiprocessing
import socket
from collections.abc import Callable, Iterator
from typing import TypeVar

from tpp.eval.simulators import EvalConfig, make_episode_planner, open_simulator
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


def episode_results(
    todo: list[Episode], config: EvalConfig, workers: int = 1, ray_address: str | None = None
) -> Iterator[dict]:
    """The records of `todo` as they finish: on Ray at `ray_address` when given, else in
    `workers` local processes (one: in this process, in order)."""
    if ray_address:
        yield from _ray_results(todo, config, ray_address)
    else:
        yield from process_map(_run_packed, [(e, config) for e in todo], workers)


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


def _run_packed(args: tuple[Episode, EvalConfig]) -> dict:
    return run_episode(*args)


def _ray_results(todo: list[Episode], config: EvalConfig, address: str) -> Iterator[dict]:
    """Run the episodes as Ray tasks (one CPU each), yielding records as they finish.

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
        remote = ray.remote(run_episode)
        shared_config = ray.put(config)
        episode_of = {remote.remote(episode, shared_config): episode for episode in todo}
        pending = list(episode_of)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                record = ray.get(done[0])
            except ray.exceptions.RayError as error:
                episode = episode_of[done[0]]
                log.warning("episode %s lost on Ray: %s", episode.key, error)
                message = str(error).strip().splitlines()
                record = episode_record(
                    episode, error=f"{type(error).__name__}: {message[0] if message else ''}"
                )
            yield record
    finally:
        for ref in pending:  # left when the caller stops early
            ray.cancel(ref)
        if is_started_here:
            ray.shutdown()
