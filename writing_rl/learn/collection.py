"""Where the training batches come from: one process, N processes, or N Ray workers.

`TrainConfig.collectors` and `TrainConfig.ray` / `TrainConfig.workers` choose (`make_collector`):

- the default (`collectors = 1`, no `ray`): one in-process `torchrl.collectors.Collector` over
  the trainer's own `WritingEnv` (all `num_envs` environments in one MuJoCo batch on
  `physics_threads` threads). Nothing here changes that path.
- `collectors = N > 1`: TorchRL's `MultiSyncCollector`, N processes on this machine, each with
  its own `WritingEnv` of `num_envs / N` environments and `physics_threads` MuJoCo threads.
  Weights go through shared memory (`SharedMemWeightSyncScheme(atomic=True)`: a worker sees
  new weights only when the learner sends them).
- `ray = ADDRESS`, `workers = N`: TorchRL's `RayCollector` (synchronous), N remote collectors
  on a Ray cluster (`ray start --head` on one machine, `ray start --address HEAD:6379` on the
  others; `local`: a Ray instance started in this process). Each worker reserves
  `physics_threads` CPUs. Needs the `distributed` extra (`pip install -e ".[distributed]"`).

Every batch is collected synchronously with the learner's current weights: the trainer sends
them after every update (`send_weights`), and each step carries torchrl's `PolicyVersion`
stamp (the number of weight sends the worker had seen; `make_collector` sends once before the
first batch, so a batch collected after k updates carries version k + 1), so the trainer
checks and logs how stale a batch is (`policy_lag`: 0 here, PPO's batches stay on-policy).

Seeding, reproducible for a given worker count: worker w's environment j is seeded
`seed + w * n + j` (n = num_envs / N), so environment i of the whole batch has the seed
`seed + i` it has in one process; the actions' noise comes from each worker's own torch
generator, seeded with its first environment's seed (so the noise, and the run, differ
between worker counts: the same seeds, not the same numbers). A resume reseeds the workers'
environments with `seed_offset` = the frames already trained (the workers' states are not in
the checkpoint), so a resumed multi-worker run continues reproducibly but not identically to
an uninterrupted one.

The batch the trainer gets is [num_envs, T] in every mode (Ray's stack of [N, n, T] is
flattened), so the update does not know where it came from.
"""

from __future__ import annotations

import functools
import ipaddress
import os
import signal
import socket
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType

from writing_rl.errors import InhandError
from writing_rl.sim.params import SimParams
from writing_rl.task.env import WritingEnv
from writing_rl.task.writing_task import TaskConfig

if TYPE_CHECKING:
    from writing_rl.learn.config import TrainConfig

RAY_LOCAL = "local"
"""`--ray local`: start a Ray instance in this process (one machine, for trying the path)."""
WORKER_MEMORY = 2 * 1024**3
"""Bytes of memory each Ray worker reserves (torchrl's default; a 128-environment batch with
its model and pool takes about 0.5 GB)."""
UNBOUNDED_FRAMES = 2**62
"""`total_frames` for the collectors: the trainer decides when to stop (Ray's collector stops
at its `total_frames`, it has no "unbounded")."""
RAY_CONNECT_TIMEOUT_S = 5.0
"""How long `check_ray_address` waits for the head's port (Ray itself retries for minutes)."""
RAY_EXTRA_MESSAGE = (
    '--ray needs Ray: install the distributed extra (pip install -e ".[distributed]")'
)


def worker_count(config: TrainConfig) -> int:
    """How many collecting workers a run has (1: the default in-process collector)."""
    return config.workers if config.ray else config.collectors


def is_distributed(config: TrainConfig) -> bool:
    """Whether collection runs outside the trainer's process (workers own the environments)."""
    return worker_count(config) > 1 or bool(config.ray)


def worker_env(
    num_envs: int, params: SimParams, task: TaskConfig, seed: int, nthread: int
) -> WritingEnv:
    """One worker's environments (runs in the worker: its torch generator is seeded here, so
    the actions' noise is reproducible; torch on one thread, MuJoCo on `nthread`). The worker
    ignores SIGINT: Ctrl-C reaches the whole process group, and the trainer, not its workers,
    decides to stop (it finishes the batch and saves; `StopOnSignal`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    return WritingEnv(num_envs, params, task, seed=seed, nthread=nthread)


def worker_seeds(
    config: TrainConfig, seed_offset: int = 0, workers: int | None = None
) -> list[int]:
    """The first environment seed of each worker: `seed + seed_offset + w * num_envs / N`
    (N: `workers`, by default the config's `worker_count`)."""
    count = workers or worker_count(config)
    per_worker = config.num_envs // count
    return [config.seed + seed_offset + w * per_worker for w in range(count)]


def worker_env_factories(
    config: TrainConfig, params: SimParams, seed_offset: int = 0, workers: int | None = None
) -> list[Callable[[], WritingEnv]]:
    """Picklable constructors of each worker's `WritingEnv` (they run in the workers)."""
    seeds = worker_seeds(config, seed_offset, workers)
    per_worker = config.num_envs // len(seeds)
    task = config.training_task()
    return [
        functools.partial(worker_env, per_worker, params, task, seed, config.physics_threads)
        for seed in seeds
    ]


def _batches(config: TrainConfig) -> dict:
    """What every worker collector is given alike: the batch size, no frame limit (the
    trainer stops), and exploration (the actor samples)."""
    return dict(
        frames_per_batch=config.frames_per_batch,
        total_frames=UNBOUNDED_FRAMES,
        exploration_type=ExplorationType.RANDOM,
    )


def make_collector(
    config: TrainConfig,
    params: SimParams,
    actor,
    env: WritingEnv | None = None,
    seed_offset: int = 0,
):
    """The collector `config` asks for, iterating batches of `config.frames_per_batch` frames
    with exploration (the actor samples). `env`: the trainer's own environment, used (and
    required) only by the default in-process collector. `seed_offset`: see the module's
    seeding (0 for a new run)."""
    if not is_distributed(config):
        if env is None:
            raise ValueError("the in-process collector needs the trainer's environment")
        return Collector(
            env,
            actor,
            frames_per_batch=config.frames_per_batch,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
    if config.ray:
        return ray_collector(config, params, actor, seed_offset=seed_offset)
    return process_collector(config, params, actor, seed_offset=seed_offset)


def process_collector(
    config: TrainConfig,
    params: SimParams,
    actor,
    workers: int | None = None,
    seed_offset: int = 0,
) -> MultiSyncCollector:
    """TorchRL's `MultiSyncCollector` on `workers` processes (default `config.collectors`; the
    benchmark also runs one), the learner's weights sent once."""
    from torchrl.weight_update import SharedMemWeightSyncScheme

    collector = MultiSyncCollector(
        worker_env_factories(config, params, seed_offset, workers),
        actor,
        **_batches(config),
        cat_results=0,
        track_policy_version=True,
        auto_register_policy_transforms=False,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    return _sent_once(collector, actor)


def ray_collector(
    config: TrainConfig,
    params: SimParams,
    actor,
    workers: int | None = None,
    seed_offset: int = 0,
):
    """TorchRL's synchronous `RayCollector`, `workers` (default `config.workers`) remote
    `Collector`s on the Ray cluster at `config.ray` (`local`: started here, with enough CPUs
    declared for every worker's `physics_threads`), the learner's weights sent once. The
    cluster must hold every worker's reservation (`physics_threads` CPUs, `WORKER_MEMORY`):
    checked, since Ray would leave the workers pending and the constructor waiting."""
    check_ray(config.ray)
    import ray
    from torchrl.collectors.distributed import RayCollector

    count = workers or config.workers
    threads = config.physics_threads
    if config.ray == RAY_LOCAL:
        init = {"num_cpus": max(os.cpu_count() or 1, count * threads)}
    else:
        init = {"address": config.ray}
    init.update(include_dashboard=False, log_to_driver=False)
    if not ray.is_initialized():
        ray.init(**init)
    have = ray.cluster_resources()
    if have.get("CPU", 0) < count * threads or have.get("memory", 0) < count * WORKER_MEMORY:
        raise InhandError(
            f"--ray {config.ray}: {count} workers need {count * threads} CPUs "
            f"(--physics-threads {threads} each) and {count * WORKER_MEMORY / 2**30:g} GiB; the "
            f"cluster has {have.get('CPU', 0):g} CPUs and {have.get('memory', 0) / 2**30:.1f} GiB"
        )
    collector = RayCollector(
        worker_env_factories(config, params, seed_offset, count),
        actor,
        **_batches(config),
        collector_class=Collector,
        collector_kwargs={"auto_register_policy_transforms": False, "track_policy_version": True},
        sync=True,
        num_collectors=count,
        ray_init_config=init,
        remote_configs={"num_cpus": threads, "memory": WORKER_MEMORY},
    )
    return _sent_once(collector, actor)


def _sent_once(collector, actor):
    """The learner's weights sent before the first batch; the workers shut down if that
    fails (a worker process left behind would hold the interpreter at exit)."""
    try:
        send_weights(collector, actor)
    except BaseException:
        collector.shutdown()
        raise
    return collector


def check_ray(address: str) -> None:
    """Before any work: Ray is installed (the `distributed` extra) and `address` answers
    (`check_ray_address`); one-line errors otherwise."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise InhandError(RAY_EXTRA_MESSAGE) from None
    check_ray_address(address)


def check_ray_address(address: str) -> None:
    """Refuse, in one line, a `--ray HOST:PORT` whose port does not answer within
    `RAY_CONNECT_TIMEOUT_S` (Ray would retry for minutes), or one that is not HOST:PORT.
    `local` and `auto` (Ray's own: the cluster this machine belongs to) pass unchecked. A head
    on another machine also needs this machine's own name to resolve to an address the
    workers reach: torchrl's `RayWeightSyncScheme` sends the weights over torch.distributed
    from `gethostbyname(gethostname())`; a loopback answer is refused (fix /etc/hosts)."""
    if address in (RAY_LOCAL, "auto"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise InhandError(
            f"--ray {address!r}: expected HEAD_HOST:PORT (the head's `ray start --head --port "
            "PORT`), 'auto' or 'local'"
        )
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise InhandError(
            f"--ray {address}: no Ray head answers there ({e}); start one with "
            f"`ray start --head --port {port}` on {host}, or use --ray local"
        ) from None
    if not _is_loopback(host) and _is_loopback(_own_address()):
        raise InhandError(
            f"--ray {address}: this machine's name ({socket.gethostname()}) resolves to "
            f"{_own_address()}, which workers on other machines cannot reach (torchrl sends "
            "the weights from that address): map the name to this machine's network address "
            "in /etc/hosts"
        )


def _own_address() -> str:
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return "127.0.0.1"


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def send_weights(collector, actor) -> None:
    """After an update: the workers get the learner's weights (parameters and the observation
    normalization's buffers) before they collect the next batch. Nothing to do in-process."""
    if isinstance(collector, Collector):
        return
    if isinstance(collector, MultiSyncCollector):
        collector.update_policy_weights_()
    else:
        collector.update_policy_weights_(actor)


def as_env_by_time(batch: TensorDictBase) -> TensorDictBase:
    """The batch as [environments, time] (Ray's synchronous collector stacks its workers'
    [n, T] batches into [N, n, T])."""
    if batch.ndim == 3:
        return batch.reshape(-1, batch.shape[-1])
    return batch


def batch_policy_version(batch: TensorDictBase) -> int | None:
    """The oldest policy version that chose an action in `batch` (torchrl's `PolicyVersion`
    stamp on each step's `next`), or None when the batch has none (the in-process collector)."""
    key = ("next", "policy_version")
    if key not in batch.keys(include_nested=True):
        return None
    return int(batch[key].min())
