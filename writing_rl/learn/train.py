"""`inhand train`: PPO with TorchRL on the batched writing environment (Sec. IV-B.1, V-A).

By default one in-process `Collector` over `WritingEnv` (N environments in one MuJoCo batch);
`--collectors N` (processes here) or `--ray ADDRESS --workers N` (a Ray cluster) collect in
workers instead (`writing_rl.learn.collection`: synchronous, weights sent after every update,
each batch's policy version checked). Then `GAE`, `ClipPPOLoss`, a TanhNormal
`ProbabilisticActor` and a separate value network (`writing_rl.learn.networks`), observation
normalization saved with the policy. A fine-tune (`--init-from`) may hold its actor near the
policy it started from with a KL penalty (`TrainConfig.anchor_kl`, `anchor_kl`).

The run folder `runs/<run>/` gets, before any work, `config.json` (the resolved `TrainConfig`,
the simulator parameters and the git revision); then TensorBoard event files (`tb/`; the global
step is environment frames, continuous across resumes), rotated checkpoints
(`checkpoints/`, TorchRL archives, atomic, weights only: optimizer, step counter,
normalization, global and per-environment random state included), and at the end
`policy.torchrl` (the final checkpoint) and the evaluation (`evaluate.json`, `evaluate.md`,
`evaluate.png`). `inhand train --resume runs/<run>` continues a killed run from its last
checkpoint; SIGINT / SIGTERM finish the batch, save, and exit.

A run holds its folder's lock (`writing_rl.learn.run_lock`) from `create` / `resume` to
`close`: a second run on the folder is refused, naming the holder; a killed run's lock is
taken over. Holding it, a run first removes what a kill during a checkpoint write left behind
(`clean_staging`: torchrl's `.NAME.stage-*` / `.NAME.archive-*`; a `.NAME.backup-*` whose
checkpoint is gone is put back). A resume purges the TensorBoard steps logged after its
checkpoint (TensorBoard's `purge_step`), so each step shows once. Checkpoints are read by
`writing_rl.learn.safe_load` (tensors and JSON only, nothing unpickled).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.checkpoint import (
    Checkpoint,
    CheckpointRotation,
    GlobalRNGState,
    StopOnSignal,
)
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from writing_rl.errors import InhandError
from writing_rl.learn.collection import (
    as_env_by_time,
    batch_policy_version,
    is_distributed,
    make_collector,
    send_weights,
)
from writing_rl.learn.config import TrainConfig, config_to_dict, git_revision, read_run_config
from writing_rl.learn.networks import make_networks, truth_vector
from writing_rl.learn.run_lock import RunLock
from writing_rl.learn.safe_load import load_checkpoint, read_checkpoint
from writing_rl.sim.params import SimParams, params_to_dict
from writing_rl.task.env import WritingEnv
from writing_rl.task.reward import TERMS
from writing_rl.task.writing_task import observation_slices


class _JSONState:
    """A checkpoint component holding JSON-able values (step counter, numpy RNG states)."""

    def __init__(self, get, set_):
        self._get, self._set = get, set_

    def state_dict(self) -> dict[str, str]:
        return {"json": json.dumps(self._get())}

    def load_state_dict(self, state: dict[str, str]) -> None:
        self._set(json.loads(state["json"]))


class _OptimizerState:
    """The optimizer as a checkpoint component that also loads the one-group state of runs
    from before the critic had its own learning rate (`TrainConfig.critic_lr`): that group's
    parameters, in `params` order, are split into this optimizer's groups by identity."""

    def __init__(self, optim: torch.optim.Optimizer, params: list[torch.nn.Parameter]):
        self.optim, self.params = optim, params

    def state_dict(self) -> dict:
        return self.optim.state_dict()

    def load_state_dict(self, state: dict) -> None:
        groups = self.optim.param_groups
        if len(state["param_groups"]) == 1 and len(groups) > 1:
            (old,) = state["param_groups"]
            position = {id(p): i for i, p in enumerate(self.params)}
            order = [position[id(p)] for g in groups for p in g["params"]]
            new_index = {old_i: new_i for new_i, old_i in enumerate(order)}
            saved = state["state"]
            state = {
                "state": {new_index[int(i)]: v for i, v in saved.items()},
                "param_groups": [],
            }
            start = 0
            for g in groups:
                n = len(g["params"])
                hyper = {k: v for k, v in old.items() if k != "params"} | {"lr": g["lr"]}
                state["param_groups"].append({**hyper, "params": list(range(start, start + n))})
                start += n
        self.optim.load_state_dict(state)


OBS = observation_slices()
_STAGING = re.compile(r"\.(?P<target>.+)\.(?P<what>stage|archive|backup)-[0-9a-f]{32}")
"""torchrl.checkpoint's temporary names beside a checkpoint being written (`Checkpoint.save`,
`_publish_path`)."""


def clean_staging(folder: Path) -> list[Path]:
    """Remove the staging folders and archives a kill during `Checkpoint.save` left in
    `folder`; a backup whose checkpoint is missing (killed between the two renames of the
    publish) is renamed back. Call it only holding the run's lock. Returns what it touched."""
    touched = []
    if not folder.is_dir():
        return touched
    for path in sorted(folder.iterdir()):
        m = _STAGING.fullmatch(path.name)
        if m is None:
            continue
        target = folder / m["target"]
        if m["what"] == "backup" and not target.exists():
            os.replace(path, target)
        elif path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
        touched.append(path)
    return touched


def _latest_checkpoint(folder: Path) -> Path | None:
    """The newest `checkpoint-<step>.torchrl` in `folder` (by step), or None."""
    steps = {}
    if folder.is_dir():
        for path in folder.iterdir():
            m = re.fullmatch(r"checkpoint-(\d+)(\.torchrl)?", path.name)
            if m:
                steps[int(m[1])] = path
    return steps[max(steps)] if steps else None


@dataclass
class Trainer:
    """Everything a run holds; built by `Trainer.create` or `Trainer.resume`."""

    config: TrainConfig
    params: SimParams
    run_dir: Path
    env: WritingEnv | None = field(init=False)
    """The trainer's own environments (the in-process collector's); None when workers own
    them (`collection.is_distributed`)."""
    frames: int = 0
    iteration: int = 0
    anchor: ProbabilisticActor | None = field(init=False, default=None)
    """The frozen policy a fine-tune is held near (`anchor_to`); None without `anchor_kl`."""

    def __post_init__(self) -> None:
        c = self.config
        torch.manual_seed(c.seed)
        torch.set_num_threads(1)
        self.env = None
        if not is_distributed(c):
            self.env = WritingEnv(
                c.num_envs, self.params, c.training_task(), seed=c.seed, nthread=c.physics_threads
            )
        self.unstable_steps = 0  # workers' unstable steps, counted from their batches
        self.actor, self.critic, self.norm = make_networks(
            c.hidden, c.layers, c.init_scale, c.critic_inputs
        )
        self.truth_norm = getattr(self.critic.module, "truth_norm", None)  # TruthCritic's
        self.advantage = GAE(
            gamma=c.gamma, lmbda=c.lmbda, value_network=self.critic, average_gae=True
        )
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=c.clip_epsilon,
            entropy_coeff=c.entropy_coeff,
            critic_coeff=c.critic_coeff,
            loss_critic_type="smooth_l1",
        )
        # fused: one kernel for all parameters (5% of the update on 2 cores, same algorithm)
        critic_ids = {id(p) for p in self.critic.parameters()}
        groups = [
            {"params": [p for p in self.loss.parameters() if id(p) not in critic_ids]},
            {
                "params": [p for p in self.loss.parameters() if id(p) in critic_ids],
                "lr": c.critic_lr or c.lr,
            },
        ]
        self.optim = torch.optim.Adam(groups, lr=c.lr, fused=True)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(c.frames_per_batch),
            sampler=SamplerWithoutReplacement(),
            batch_size=c.minibatch,
        )
        self.rng_state = GlobalRNGState()
        task = self.env.task if self.env is not None else None

        def env_rng_get():  # workers' generators are not saved (`collection`: a resume reseeds)
            return [g.bit_generator.state for g in task.rng.generators] if task else []

        def env_rng_set(states):
            if task is None:
                return
            for g, s in zip(task.rng.generators, states, strict=True):
                g.bit_generator.state = s

        def run_get():
            return {"frames": self.frames, "iteration": self.iteration}

        def run_set(d):
            self.frames, self.iteration = int(d["frames"]), int(d["iteration"])

        self.components = {
            "actor": self.actor,
            "critic": self.critic,
            "optim": _OptimizerState(self.optim, list(self.loss.parameters())),
            "rng": self.rng_state,
            "env_rng": _JSONState(env_rng_get, env_rng_set),
            "run": _JSONState(run_get, run_set),
        }
        self.checkpoint = Checkpoint(format="archive", **self.components)
        self.rotation = CheckpointRotation(
            self.run_dir / "checkpoints", keep_last=c.keep_checkpoints
        )

    # --- runs ------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        config: TrainConfig,
        params: SimParams,
        run_dir: Path,
        init_from: Path | None = None,
    ) -> Trainer:
        """A new run; `init_from` starts its networks (and the observation normalization they
        hold) from another run's checkpoint (fine-tuning: new settings, fresh optimizer).
        The run holds its folder's lock until `close`."""
        run_dir = Path(run_dir)
        if config.anchor_kl > 0 and init_from is None:
            raise InhandError(
                f"anchor_kl = {config.anchor_kl}: the KL anchor holds a fine-tune near the "
                "policy it starts from; give that policy with --init-from"
            )
        if run_dir.exists() and not run_dir.is_dir():
            raise InhandError(f"--run {run_dir}: exists and is not a folder")
        if _latest_checkpoint(run_dir / "checkpoints") is not None:
            raise InhandError(f"{run_dir} already holds a run: resume it with --resume {run_dir}")
        lock = RunLock(run_dir).acquire()
        try:
            return cls._create_locked(config, params, run_dir, init_from, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _create_locked(cls, config, params, run_dir, init_from, lock) -> Trainer:
        for folder in (run_dir, run_dir / "checkpoints"):
            clean_staging(folder)
        (run_dir / "config.json").write_text(
            json.dumps(
                {
                    "train": config_to_dict(config),
                    "params": params_to_dict(params),
                    "git_revision": git_revision(),
                    **({"init_from": str(init_from)} if init_from else {}),
                },
                indent=2,
            )
        )
        trainer = cls(config, params, run_dir)
        trainer.lock = lock
        if init_from is not None:
            trainer.initialize_from(Path(init_from))
            if config.anchor_kl > 0:
                trainer.anchor_to(Path(init_from))
        return trainer

    def initialize_from(self, path: Path) -> None:
        """Load the actor (and the critic, where the checkpoint has one that fits this run's
        `critic_inputs`: the shipped policy is actor-only, an older run's critic saw only the
        observation; then the critic starts fresh, which `--critic-warmup-frames` is for)
        from `path`."""
        try:
            _, states = read_checkpoint(path, ["critic"])
            critic = states.get("critic")
            fits = critic is not None and set(critic) == set(self.critic.state_dict())
            targets = {"actor": self.actor, **({"critic": self.critic} if fits else {})}
            load_checkpoint(path, targets)
        except InhandError as e:
            raise InhandError(f"cannot initialize from {path}: {e}") from None
        if not fits:
            print(
                f"{path}: no critic for this run's critic_inputs ({self.config.critic_inputs}); "
                "the critic starts fresh (--critic-warmup-frames lets it learn first)",
                file=sys.stderr,
            )

    def anchor_to(self, path: Path) -> None:
        """Hold the actor near the policy at `path` (`TrainConfig.anchor_kl`): a frozen copy
        of that actor with its own observation normalization, never updated."""
        actor, _, _ = make_networks(self.config.hidden, self.config.layers, self.config.init_scale)
        try:
            load_checkpoint(path, {"actor": actor})
        except InhandError as e:
            raise InhandError(f"cannot anchor to {path}: {e}") from None
        self.anchor = actor.requires_grad_(False)

    @classmethod
    def resume(cls, run_dir: Path, total_frames: int | None = None) -> Trainer:
        """Continue `run_dir` from its last checkpoint; `total_frames` extends its budget (a
        finished run trains on), recorded in its config.json under `extended`."""
        run_dir = Path(run_dir)
        cfg_path = run_dir / "config.json"
        if not cfg_path.exists():
            raise InhandError(f"{run_dir} is not a training run (no config.json)")
        lock = RunLock(run_dir).acquire()
        try:
            return cls._resume_locked(run_dir, cfg_path, total_frames, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _resume_locked(cls, run_dir, cfg_path, total_frames, lock) -> Trainer:
        for folder in (run_dir, run_dir / "checkpoints"):
            clean_staging(folder)
        config, params, saved = read_run_config(cfg_path)
        if total_frames is not None and total_frames != saved["train"]["total_frames"]:
            if total_frames < saved["train"]["total_frames"]:
                raise InhandError(
                    f"--total-frames {total_frames} is below the run's budget "
                    f"{saved['train']['total_frames']}: a resume can only extend it"
                )
            saved.setdefault("extended", []).append(
                {"from": saved["train"]["total_frames"], "to": total_frames}
            )
            saved["train"]["total_frames"] = total_frames
            config = dataclasses.replace(config, total_frames=total_frames)
            tmp = cfg_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(saved, indent=2))
            tmp.replace(cfg_path)
        trainer = cls(config, params, run_dir)
        trainer.lock = lock
        if config.anchor_kl > 0:  # the policy the run started from, as config.json names it
            if "init_from" not in saved:
                raise InhandError(f"{cfg_path}: anchor_kl > 0 but no init_from to anchor to")
            trainer.anchor_to(Path(saved["init_from"]))
        path = _latest_checkpoint(run_dir / "checkpoints")
        if path is not None:  # else: killed before its first checkpoint, nothing to lose
            trainer.load(path)
        return trainer

    def load(self, path: Path) -> None:
        """Every component from the checkpoint at `path` (tensors and JSON only)."""
        load_checkpoint(path, self.components)

    def save(self) -> Path:
        return self.rotation.save(self.checkpoint, step=self.frames)

    def close(self) -> None:
        """Release the run folder's lock (a later run may use the folder)."""
        lock = getattr(self, "lock", None)
        if lock is not None:
            lock.release()

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- training --------------------------------------------------------------------------

    def train(self, progress: bool = True, max_iterations: int | None = None) -> dict:
        """Train to `total_frames` (or `max_iterations` more batches); returns the last stats."""
        from torch.utils.tensorboard import SummaryWriter

        c = self.config
        remaining = c.total_frames - self.frames
        if remaining <= 0:
            return {}
        # steps after the last checkpoint (logged before a kill) are purged: each step once
        writer = SummaryWriter(log_dir=str(self.run_dir / "tb"), purge_step=self.frames + 1)
        collector = None
        bar = tqdm(
            total=c.total_frames,
            initial=self.frames,
            unit="frame",
            disable=not progress,
            desc="train",
            dynamic_ncols=True,
        )
        last_save = time.monotonic()
        pictures, last_picture = None, -math.inf
        stats: dict = {}
        saved_frames = self.frames
        try:
            # workers' environments are reseeded past the frames trained (`collection`)
            collector = make_collector(
                c, self.params, self.actor, self.env, seed_offset=self.frames
            )
            sends = 1  # weights sent to the workers so far (make_collector sends once)
            batches = iter(collector)
            t_start = time.perf_counter()
            with StopOnSignal() as stop:
                while True:
                    try:
                        batch = next(batches)
                    except Exception:  # a worker failed: keep what the finished batches trained
                        if self.frames > saved_frames:
                            self.save()
                        raise
                    batch = as_env_by_time(batch)
                    version = batch_policy_version(batch)
                    t_batch = time.perf_counter()
                    stats = self._update(batch)
                    if version is not None:  # workers: how stale the batch was, then new weights
                        stats["collect/policy_version"] = float(version)
                        stats["collect/policy_lag"] = float(sends - version)
                        self.unstable_steps += int(batch["next", "unstable"].sum())
                        send_weights(collector, self.actor)
                        sends += 1
                    self.frames += batch.numel()
                    self.iteration += 1
                    stats["perf/frames_per_s"] = batch.numel() / max(
                        time.perf_counter() - t_start, 1e-9
                    )
                    t_start = time.perf_counter()
                    stats["perf/update_s"] = t_start - t_batch
                    stats["sim/unstable_count"] = float(
                        self.env.unstable_count if self.env is not None else self.unstable_steps
                    )
                    for k, v in stats.items():
                        writer.add_scalar(k, v, global_step=self.frames)
                    bar.update(batch.numel())
                    bar.set_postfix(
                        x_err_mm=f"{stats['track/x_err_mm']:.2f}",
                        y_err_mm=f"{stats['track/y_err_mm']:.2f}",
                    )
                    done = self.frames >= c.total_frames or (
                        max_iterations is not None and self.iteration >= max_iterations
                    )
                    if c.picture_minutes > 0 and (
                        done or time.monotonic() - last_picture > 60 * c.picture_minutes
                    ):
                        if pictures is None:
                            from writing_rl.learn.pictures import TrainingPictures

                            pictures = TrainingPictures(self.params, c)
                        image, scalars = pictures(self.actor)
                        writer.add_image("writing", image, self.frames, dataformats="HWC")
                        for k, v in scalars.items():
                            writer.add_scalar(k, v, global_step=self.frames)
                        last_picture = time.monotonic()
                        t_start = time.perf_counter()  # not the next batch's frames/s
                    due = time.monotonic() - last_save > 60 * c.checkpoint_minutes
                    if done or due or stop.requested:
                        self.save()
                        saved_frames, last_save = self.frames, time.monotonic()
                    if done or stop.requested:
                        break
        finally:
            if collector is not None:
                collector.shutdown()
            bar.close()
            writer.close()
        return stats

    def _update(self, batch: TensorDict) -> dict[str, float]:
        torch.set_num_threads(self.config.update_threads)
        try:
            return self._update_on(batch)
        finally:
            torch.set_num_threads(1)

    def _update_on(self, batch: TensorDict) -> dict[str, float]:
        c = self.config
        warmup = self.frames < c.critic_warmup_frames
        self.norm.update(batch["observation"])
        if self.truth_norm is not None:
            self.truth_norm.update(truth_vector(batch))
        with torch.no_grad():
            self.advantage(batch)
        self.buffer.empty()
        self.buffer.extend(batch.reshape(-1))
        sums: dict[str, float] = {}
        count = 0
        for _ in range(c.epochs):
            for _ in range(max(1, c.frames_per_batch // c.minibatch)):
                mb = self.buffer.sample()
                out = self.loss(mb)
                if warmup:  # a fresh critic learns the policy's values first (no PPO step)
                    total = out["loss_critic"]
                else:
                    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                if self.anchor is not None:
                    kl = anchor_kl(self.anchor, self.actor, mb["observation"])
                    sums["anchor_kl"] = sums.get("anchor_kl", 0.0) + float(kl.detach())
                    if not warmup:
                        total = total + c.anchor_kl * kl
                self.optim.zero_grad()
                total.backward()
                grad = torch.nn.utils.clip_grad_norm_(self.loss.parameters(), c.max_grad_norm)
                self.optim.step()
                for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx"):
                    if k in out.keys():
                        sums[k] = sums.get(k, 0.0) + float(out[k].detach().mean())
                sums["grad_norm"] = sums.get("grad_norm", 0.0) + float(grad)
                count += 1
        stats = {f"train/{k}": v / count for k, v in sums.items()}
        stats["train/lr"] = self.optim.param_groups[0]["lr"]
        stats["train/critic_lr"] = self.optim.param_groups[1]["lr"]
        stats["train/explained_variance"] = explained_variance(batch)
        stats["train/critic_warmup"] = float(warmup)
        nxt = batch["next"]
        for t in TERMS:
            stats[f"reward/{t}"] = float(nxt["reward_terms", t].mean())
        stats["reward/total"] = float(nxt["reward"].mean())
        err = nxt["truth", "track_err"].abs() * 1000
        stats["track/x_err_mm"] = float(err[..., 0].mean())
        stats["track/y_err_mm"] = float(err[..., 1].mean())
        # the pen-tip force: the simulator's truth, and f_ext as the policy observes it (its
        # pose source's estimate), named apart
        f = nxt["truth", "tip_force"]
        stats["contact/true_tip_force_mean"] = float(f.mean())
        stats["contact/true_tip_force_std"] = float(f.std())
        f_est = nxt["observation"][..., OBS["ext_force"]]
        stats["contact/f_ext_estimate_mean"] = float(f_est.mean())
        stats["contact/f_ext_estimate_std"] = float(f_est.std())
        done = nxt["done"]
        stats["episode/done_fraction"] = float(done.float().mean())
        stats["episode/terminated"] = float(nxt["terminated"].float().sum())
        if "chain" in nxt.keys():  # the share of steps in a grasp that wrote a glyph before
            stats["episode/chained_share"] = float((nxt["chain"] > 0).float().mean())
        return stats


def anchor_kl(
    anchor: ProbabilisticActor, actor: ProbabilisticActor, observation: torch.Tensor
) -> torch.Tensor:
    """KL(anchor || actor) of the two policies' pre-tanh Normals at `observation` [B, 49],
    summed over the actions and averaged over B (nats; the tanh squashing is the same
    bijection for both, so this is also the KL of their TanhNormals). Differentiable in the
    actor's weights only."""
    with torch.no_grad():
        loc_a, scale_a = anchor.module[0].module(observation)
    loc, scale = actor.module[0].module(observation)
    kl = torch.log(scale / scale_a) + (scale_a**2 + (loc_a - loc) ** 2) / (2 * scale**2) - 0.5
    return kl.sum(-1).mean()


def explained_variance(batch: TensorDict) -> float:
    """1 - Var(value target - value) / Var(value target) over a batch after `GAE` (the critic's
    values and their GAE targets): 1 a critic that predicts the returns, 0 one no better than
    their mean, negative worse; NaN for a batch whose targets do not vary."""
    target = batch["value_target"].reshape(-1)
    value = batch["state_value"].reshape(-1)
    var = float(target.var())
    return 1.0 - float((target - value).var()) / var if var > 0 else float("nan")


def train_main(
    config: TrainConfig | None,
    params: SimParams | None,
    run_dir: Path,
    resume: bool = False,
    progress: bool = True,
    total_frames: int | None = None,
    init_from: Path | None = None,
) -> Trainer:
    """Create or resume a run (a resume may extend the budget to `total_frames`; a new run may
    start from another's networks, `init_from`), train it, evaluate it (if configured)."""
    if resume:
        trainer = Trainer.resume(run_dir, total_frames)
    else:
        trainer = Trainer.create(config, params, run_dir, init_from)
    with trainer:  # the run folder stays locked until the evaluation is written
        trainer.train(progress=progress)
        final = trainer.run_dir / "policy.torchrl"
        if trainer.frames >= trainer.config.total_frames:
            trainer.checkpoint.save(final)
            if trainer.config.evaluate:
                from writing_rl.learn.evaluate import evaluate_checkpoint, write_report

                report, runs = evaluate_checkpoint(final, progress=progress)
                write_report(report, runs, trainer.run_dir / "evaluate")
    return trainer
