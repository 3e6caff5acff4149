"""`inhand bench train --collectors 1 2` / `--ray local --workers 1 2`: training's frames per
second with collection in worker processes or on Ray workers, beside the one-process default
measured in the same run, and a projection to more workers.

Every setting runs the real trainer's PPO update (`Trainer._update`) on real batches of the
default configuration (256 environments x 32 steps), with a fresh policy. Per batch it times
the collection (`next(collector)`: the workers' stepping, the batch's transfer and its
assembly), the update and the weights' send; medians over `batches` batches after one warm-up
batch. The default is the in-process collector with `physics_threads` 2 (this machine's cores)
and 2 update threads, measured first and again last (`default_drift`: last / first; the
settings are compared with the mean of the two); a setting with N workers gives each
`max(1, cores // N)` MuJoCo threads, so every setting uses the same cores.

The projection (`projection`, per kind with a two-worker row): a synchronous batch of B
frames on W workers takes the collection of one worker's share, `B / (W r)` (r: frames per
second of one worker on one core, the transfer included: the two-worker row's collection rate
/ 2), the learner's update, `B u` (u: seconds per frame, the default's; it does not shrink with
workers: PPO updates on every frame), and the weights' send to each worker, `W s` (s: the
two-worker row's send time / 2; in-process nothing is sent). So frames per second
= 1 / (1 / (W r) + u + W s / B), at most about 1 / u, and past the best W the sends take
over. Assumed: a worker collects as fast as here and the transfer and the send per worker stay
as measured (one machine, two workers; a cluster's network adds to both), the learner on the
same threads, the batch fixed (`frames_per_batch`).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from writing_rl.errors import InhandError
from writing_rl.learn import collection
from writing_rl.learn.config import make_config
from writing_rl.sim.params import SimParams

PROJECTED_WORKERS = (2, 4, 16, 64)


def _measure(trainer, collector, batches: int) -> dict:
    """Median collection, update and send times of `batches` batches after a warm-up one."""
    collect, update, send = [], [], []
    it = iter(collector)
    for k in range(batches + 1):
        t0 = time.perf_counter()
        batch = collection.as_env_by_time(next(it))
        t1 = time.perf_counter()
        trainer._update(batch)
        t2 = time.perf_counter()
        collection.send_weights(collector, trainer.actor)
        t3 = time.perf_counter()
        if k > 0:
            collect.append(t1 - t0)
            update.append(t2 - t1)
            send.append(t3 - t2)
    c, u, s = (statistics.median(x) for x in (collect, update, send))
    fpb = trainer.config.frames_per_batch
    per_batch = [fpb / sum(x) for x in zip(collect, update, send, strict=True)]
    return {
        "end_to_end_frames_per_s": fpb / (c + u + s),
        "collect_only_frames_per_s": fpb / c,
        "learner_share": (u + s) / (c + u + s),
        "update_s": u,
        "send_weights_s": s,
        "collect_s": c,
        "end_to_end_range": [min(per_batch), max(per_batch)],
    }


def _setting(kind: str, workers: int, cores: int, ray: str | None, params, batches) -> dict:
    from writing_rl.learn.train import Trainer

    threads = cores if kind == "default" else max(1, cores // workers)
    extra = {"ray": ray, "workers": workers} if kind == "ray" else {}
    if kind == "processes" and workers > 1:  # validated as a run's; no trainer environment
        extra = {"collectors": workers}
    cfg = make_config(
        physics_threads=threads,
        update_threads=cores,
        evaluate=False,
        checkpoint_minutes=1e9,
        picture_minutes=0.0,
        **extra,
    )
    with tempfile.TemporaryDirectory() as tmp, Trainer.create(cfg, params, Path(tmp) / "r") as tr:
        t0 = time.perf_counter()
        if kind == "default":
            collector = collection.make_collector(cfg, params, tr.actor, tr.env)
        elif kind == "processes":
            collector = collection.process_collector(cfg, params, tr.actor, workers=workers)
        else:
            collector = collection.ray_collector(cfg, params, tr.actor, workers=workers)
        startup = time.perf_counter() - t0
        try:
            result = _measure(tr, collector, batches)
        finally:
            collector.shutdown()
    return {
        "kind": kind,
        "workers": workers,
        "physics_threads_per_worker": threads,
        "startup_s": startup,
        **result,
    }


def projection(
    per_worker_frames_per_s: float,
    learner_s_per_frame: float,
    send_s_per_worker: float,
    frames_per_batch: int,
) -> dict:
    """Frames per second of W synchronous workers, 1 / (1 / (W r) + u + W s / B) (module
    docstring), for `PROJECTED_WORKERS`, the best W and the bound 1 / u."""
    r, u, s, b = per_worker_frames_per_s, learner_s_per_frame, send_s_per_worker, frames_per_batch

    def rate(w: int) -> float:
        return 1.0 / (1.0 / (w * r) + u + w * s / b)

    best = max(range(1, 1025), key=rate)
    return {
        "per_worker_frames_per_s": r,
        "learner_s_per_frame": u,
        "send_s_per_worker": s,
        "frames_per_batch": b,
        "frames_per_s": {str(w): rate(w) for w in PROJECTED_WORKERS},
        "best_workers": best,
        "best_frames_per_s": rate(best),
        "bound_frames_per_s": 1.0 / u,
        "model": "1 / (1 / (W r) + u + W s / B): a worker's share, the update, the sends",
    }


def bench_collection(
    collectors: tuple[int, ...] = (1, 2),
    ray: str | None = None,
    workers: tuple[int, ...] = (1, 2),
    batches: int = 5,
    params: SimParams | None = None,
    cores: int | None = None,
) -> dict:
    """The default (in-process) and every requested setting, measured in this one run; with
    a two-worker process setting, the projection to `PROJECTED_WORKERS`."""
    params = params or SimParams()
    cores = cores or os.cpu_count() or 1
    runs = [("default", 1)] + [("processes", n) for n in collectors]
    if ray:
        try:
            import ray as _ray
        except ImportError:
            raise InhandError(collection.RAY_EXTRA_MESSAGE) from None
        runs += [("ray", n) for n in workers]
        if ray == collection.RAY_LOCAL and not _ray.is_initialized():  # one instance for all
            _ray.init(num_cpus=max(os.cpu_count() or 1, *workers), include_dashboard=False,
                      log_to_driver=False)  # fmt: skip
    runs.append(("default", 1))  # again at the end: the machine's drift over the run
    try:
        results = [_setting(kind, n, cores, ray, params, batches) for kind, n in runs]
    finally:
        if ray == collection.RAY_LOCAL:
            import ray as _ray

            _ray.shutdown()
    first, last = results[0], results[-1]
    default = {  # the mean of the default's two measurements, first and last
        k: (first[k] + last[k]) / 2
        for k in ("end_to_end_frames_per_s", "collect_only_frames_per_s")
        + ("update_s", "send_weights_s")
    }
    for r in results:
        r["vs_default"] = r["end_to_end_frames_per_s"] / default["end_to_end_frames_per_s"]
    out = {
        "results": results,
        "default_end_to_end_frames_per_s": default["end_to_end_frames_per_s"],
        "default_drift": last["end_to_end_frames_per_s"] / first["end_to_end_frames_per_s"],
        "cores": cores,
        "batches": batches,
        "statistic": "median",
        "torch": torch.__version__,
    }
    fpb = make_config().frames_per_batch
    u = default["update_s"] / fpb
    out["projection"] = {
        kind: projection(two["collect_only_frames_per_s"] / 2, u, two["send_weights_s"] / 2, fpb)
        for kind in ("processes", "ray")
        for two in results
        if two["kind"] == kind and two["workers"] == 2
    }
    return out
