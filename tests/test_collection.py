"""Collection in workers (`writing_rl.learn.collection`): `--collectors N` (TorchRL's
MultiSyncCollector, processes here) and `--ray local --workers N` (TorchRL's RayCollector).

The oracle for "weights updated on the workers": each batch's `loc` (the actor's mean action,
computed in a worker) against the learner's actor on the same observations before it updates
on that batch. Workers that kept their first weights (or a stale observation normalization)
differ from the second batch on. The seeds: environment i of a two-worker batch starts as
environment i of the one-process batch.
"""

from __future__ import annotations

import copy
import json
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from writing_rl.errors import InhandError, ParameterError
from writing_rl.learn import collection
from writing_rl.learn.config import make_config
from writing_rl.learn.evaluate import load_policy
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams
from writing_rl.task.env import WritingEnv


def _train_watching_weights(run, **settings) -> tuple[Trainer, list[dict]]:
    """Three iterations; per batch: the largest |loc - learner's loc| and |loc - the first
    weights' loc|, its policy versions, its shape and its first observations."""
    cfg = make_config(total_frames=192, **TINY_TRAIN, **settings)
    trainer = Trainer.create(cfg, SimParams(), run)
    first = copy.deepcopy(trainer.actor.module[0])  # the weights a stale worker would keep
    seen: list[dict] = []
    update = trainer._update

    def loc(head, batch):
        with torch.no_grad():
            return head(batch.select("observation").clone())["loc"]

    def watched(batch):
        seen.append(
            {
                "loc_diff": float((loc(trainer.actor.module[0], batch) - batch["loc"]).abs().max()),
                "stale_diff": float((loc(first, batch) - batch["loc"]).abs().max()),
                "versions": batch["next", "policy_version"].unique().tolist(),
                "shape": tuple(batch.shape),
                "first_obs": batch["observation"][:, 0].clone(),
            }
        )
        return update(batch)

    trainer._update = watched
    trainer.train(progress=False)
    trainer.close()
    return trainer, seen


def _check_weights_reached_the_workers(seen: list[dict]) -> None:
    assert [s["shape"] for s in seen] == [(4, 16)] * 3  # [environments, time] as in-process
    assert [s["versions"] for s in seen] == [[1], [2], [3]]  # sent before each batch
    for s in seen:
        assert s["loc_diff"] < 1e-5, s["loc_diff"]
    for s in seen[1:]:  # after an update: first weights would be told apart
        assert s["stale_diff"] > 1e-3, s["stale_diff"]


def _one_process_first_observations(seed: int = 0) -> torch.Tensor:
    cfg = make_config(**TINY_TRAIN, seed=seed)
    env = WritingEnv(cfg.num_envs, SimParams(), cfg.training_task(), seed=seed)
    return env.reset()["observation"]


def test_two_processes_collect_with_the_learners_weights_after_every_update(tmp_path):
    run = tmp_path / "run"
    trainer, seen = _train_watching_weights(run, collectors=2)
    _check_weights_reached_the_workers(seen)
    assert trainer.env is None  # the workers own the environments
    # environment i of the two workers' batch is seeded as environment i of one process
    torch.testing.assert_close(seen[0]["first_obs"], _one_process_first_observations())
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    lag = [e.value for e in acc.Scalars("collect/policy_lag")]
    assert lag == [0.0, 0.0, 0.0]
    assert [e.value for e in acc.Scalars("collect/policy_version")] == [1.0, 2.0, 3.0]
    assert "sim/unstable_count" in acc.Tags()["scalars"]
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["collectors"] == 2
    actor, config, _ = load_policy(sorted((run / "checkpoints").iterdir())[-1])
    assert config.collectors == 2
    assert float(actor.module[0].module[0].count) == 192

    # reproducible for a given worker count: the same run again ends with the same weights
    again, _ = _train_watching_weights(tmp_path / "again", collectors=2)
    for a, b in zip(trainer.actor.parameters(), again.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_resumed_two_process_run_reseeds_its_workers_past_the_frames_trained(
    tmp_path, monkeypatch
):
    cfg = make_config(total_frames=64, **TINY_TRAIN, collectors=2)
    assert collection.worker_seeds(cfg) == [0, 2]
    assert collection.worker_seeds(cfg, seed_offset=64) == [64, 66]
    import writing_rl.learn.train as train_module

    offsets, first_obs = [], []
    make = train_module.make_collector

    def recording(*args, seed_offset=0, **kwargs):
        offsets.append(seed_offset)
        return make(*args, seed_offset=seed_offset, **kwargs)

    monkeypatch.setattr(train_module, "make_collector", recording)
    run = tmp_path / "run"
    for resume in (False, True):
        trainer = (
            Trainer.resume(run, total_frames=128)
            if resume
            else Trainer.create(cfg, SimParams(), run)
        )
        update = trainer._update
        trainer._update = lambda b, u=update: first_obs.append(b["observation"][:, 0]) or u(b)
        with trainer:
            trainer.train(progress=False)
    assert offsets == [0, 64] and trainer.frames == 128
    # the resumed workers' environments start as environments seeded 64 + i in one process
    torch.testing.assert_close(first_obs[1], _one_process_first_observations(seed=64))


def test_a_worker_that_dies_stops_the_run_with_the_finished_batches_saved(tmp_path, monkeypatch):
    import os
    import signal

    import writing_rl.learn.train as train_module

    collectors = []
    make = train_module.make_collector
    monkeypatch.setattr(
        train_module,
        "make_collector",
        lambda *a, **k: collectors.append(make(*a, **k)) or collectors[-1],
    )
    cfg = make_config(total_frames=64 * 5, **TINY_TRAIN, collectors=2)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    update = trainer._update

    def update_then_kill_a_worker(batch):
        out = update(batch)
        if trainer.iteration == 0:  # after the first batch's update: a worker is killed
            os.kill(collectors[0].procs[0].pid, signal.SIGKILL)
        return out

    trainer._update = update_then_kill_a_worker
    with trainer, pytest.raises(Exception):  # noqa: B017  (torchrl's own error, any kind)
        trainer.train(progress=False)
    saved = sorted((tmp_path / "run" / "checkpoints").iterdir())
    assert [p.name for p in saved] == ["checkpoint-000000000064.torchrl"]  # the finished batch
    with Trainer.resume(tmp_path / "run") as resumed:
        assert resumed.frames == 64


def test_ray_local_with_two_workers_trains_and_checkpoints(tmp_path):
    ray = pytest.importorskip("ray", reason="the distributed extra (ray) is not installed")
    run = tmp_path / "run"
    try:
        trainer, seen = _train_watching_weights(run, ray="local", workers=2)
    finally:
        ray.shutdown()
    _check_weights_reached_the_workers(seen)
    torch.testing.assert_close(seen[0]["first_obs"], _one_process_first_observations())
    actor, config, _ = load_policy(sorted((run / "checkpoints").iterdir())[-1])
    assert (config.ray, config.workers) == ("local", 2)
    for a, b in zip(actor.parameters(), trainer.actor.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_cluster_started_with_ray_start_is_joined_by_its_address(tmp_path):
    """The README's cluster recipe on one machine: `ray start --head` in its own processes,
    then training given HOST:PORT (not `local`): the address is checked, joined, its CPUs
    counted, and the weights reach the workers as with a local instance."""
    ray = pytest.importorskip("ray", reason="the distributed extra (ray) is not installed")
    cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if cli is None:
        pytest.skip("the ray command is not installed")
    if Path(tempfile.gettempdir(), "ray", "ray_current_cluster").exists():
        pytest.skip("a Ray cluster runs on this machine: `ray stop` would stop it too")
    port = _free_port()
    head = [cli, "start", "--head", f"--port={port}", "--num-cpus=2"]
    head += ["--include-dashboard=false", "--disable-usage-stats"]
    try:
        subprocess.run(head, check=True, capture_output=True, timeout=120)
        address = f"127.0.0.1:{port}"
        collection.check_ray_address(address)
        _, seen = _train_watching_weights(
            tmp_path / "run", ray=address, workers=2, physics_threads=1
        )
    finally:
        ray.shutdown()
        subprocess.run([cli, "stop"], capture_output=True, timeout=120)
    _check_weights_reached_the_workers(seen)
    _, config, _ = load_policy(sorted((tmp_path / "run" / "checkpoints").iterdir())[-1])
    assert (config.ray, config.workers) == (address, 2)


def test_ray_without_the_extra_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    cfg = make_config(total_frames=64, **TINY_TRAIN, ray="local", workers=2)
    with Trainer.create(cfg, SimParams(), tmp_path / "run") as trainer:
        with pytest.raises(InhandError, match=r"pip install -e \"\.\[distributed\]\""):
            trainer.train(progress=False)


@pytest.mark.parametrize(
    "address, message",
    [
        ("127.0.0.1:1", "no Ray head answers there"),  # nothing listens on port 1
        ("headnode", "expected HEAD_HOST:PORT"),
        ("headnode:port", "expected HEAD_HOST:PORT"),
    ],
)
def test_a_ray_address_nothing_answers_at_is_refused_at_once(address, message):
    with pytest.raises(InhandError, match=message):
        collection.check_ray_address(address)
    collection.check_ray_address("local")  # started here
    collection.check_ray_address("auto")  # Ray's own: this machine's cluster


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"workers": 2}, "needs train.ray"),
        ({"ray": "local", "workers": 2, "collectors": 2}, "one or the other"),
        ({"collectors": 3}, "train.collectors = 3: train.num_envs = 4 is not a multiple"),
        ({"collectors": 0}, "train.collectors = 0"),
        ({"ray": "local", "workers": 0}, "train.workers = 0"),
    ],
)
def test_collection_settings_that_cannot_work_are_refused(settings, message):
    with pytest.raises(ParameterError, match=message):
        make_config(**{**TINY_TRAIN, **settings})


def test_the_default_collects_in_process_with_the_trainers_environments(tmp_path):
    cfg = make_config(total_frames=64, **TINY_TRAIN)
    assert not collection.is_distributed(cfg) and collection.worker_count(cfg) == 1
    with Trainer.create(cfg, SimParams(), tmp_path / "run") as trainer:
        collector = collection.make_collector(cfg, trainer.params, trainer.actor, trainer.env)
        try:
            assert type(collector).__name__ == "Collector"
            batch = next(iter(collector))
            assert ("next", "policy_version") not in batch.keys(include_nested=True)
            assert collection.batch_policy_version(batch) is None
        finally:
            collector.shutdown()
        with pytest.raises(ValueError, match="needs the trainer's environment"):
            collection.make_collector(cfg, trainer.params, trainer.actor, None)
