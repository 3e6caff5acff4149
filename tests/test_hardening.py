"""Checkpoints and run folders under attack and faults (issue 21): a crafted checkpoint runs no
code on any load, corrupt or non-finite weights are refused, a run folder has one run at a
time, and a kill during a checkpoint write leaves nothing behind a resume trips over."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from writing_rl.apps.cli import main
from writing_rl.errors import InhandError
from writing_rl.learn.config import config_to_dict, make_config
from writing_rl.learn.evaluate import SHIPPED, load_policy
from writing_rl.learn.run_lock import RunLock, RunLockedError
from writing_rl.learn.safe_load import CheckpointFileError, read_checkpoint
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams, params_to_dict

STATE = "components/0000-actor/state"


class _Exploit:
    """Unpickling this creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _rewrite(src: Path, dst: Path, edit, add: dict[str, bytes]) -> None:
    """Copy the archive `src` to `dst`, `edit(name, data) -> data` on each member, plus `add`;
    the manifest lists the added files (as an attacker would)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = edit(info.filename, zin.read(info.filename))
            if info.filename == "manifest.json":
                m = json.loads(data)
                folder = m["components"]["actor"]["path"]
                m["components"]["actor"]["files"] += [
                    n[len(folder) + 1 :] for n in add if n.startswith(folder)
                ]
                data = json.dumps(m).encode()
            zout.writestr(info, data)
        for name, data in add.items():
            zout.writestr(name, data)


def craft_non_tensor(src: Path, dst: Path, marker: Path) -> Path:
    """The issue's attack: a pickled non-tensor field added to the actor's tensordict (and
    listed in its manifest); tensordict's memmap loader unpickles it."""

    def edit(name: str, data: bytes) -> bytes:
        if name == f"{STATE}/meta.json":
            meta = json.loads(data)
            meta["evil"] = {"type": "NonTensorData"}
            return json.dumps(meta).encode()
        return data

    nontensor = {"_type": "<class 'tensordict.tensorclass.NonTensorData'>", "_metadata": None}
    _rewrite(
        src,
        dst,
        edit,
        {
            f"{STATE}/evil/meta.json": json.dumps({**nontensor, "_is_non_tensor": True}).encode(),
            f"{STATE}/evil/other.pickle": pickle.dumps({"data": _Exploit(marker)}),
        },
    )
    return dst


@pytest.fixture()
def shipped(tmp_path) -> Path:
    """A copy of the shipped policy with its config.json."""
    folder = tmp_path / "shipped"
    folder.mkdir()
    shutil.copy(SHIPPED, folder / "policy.torchrl")
    shutil.copy(SHIPPED.parent / "config.json", folder / "config.json")
    return folder / "policy.torchrl"


def test_the_crafted_archive_ran_code_through_tensordicts_loader(shipped, tmp_path):
    """The attack is real (so the tests below test something): torchrl's own load runs it."""
    from torchrl.checkpoint import Checkpoint

    marker = tmp_path / "pwned"
    evil = craft_non_tensor(shipped, tmp_path / "evil.torchrl", marker)
    actor, _, _ = load_policy(shipped)
    with pytest.warns(FutureWarning):  # tensordict's only sign; then it fails or succeeds
        try:
            Checkpoint(actor=actor).load(evil, components=["actor"])
        except Exception:
            pass
    assert marker.exists()


def _run_folder(tmp_path: Path, checkpoint: Path) -> Path:
    """A tiny run whose latest checkpoint is `checkpoint`."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    cfg = {
        "train": config_to_dict(make_config(**TINY_TRAIN)),
        "params": params_to_dict(SimParams()),
    }
    (run / "config.json").write_text(json.dumps(cfg))
    shutil.copy(checkpoint, run / "checkpoints" / "checkpoint-64.torchrl")
    return run


LOAD_SITES = {
    "load_policy": lambda evil, tmp: load_policy(evil),
    "init_from": lambda evil, tmp: Trainer.create(
        make_config(**TINY_TRAIN), SimParams(), tmp / "new", init_from=evil
    ),
    "resume": lambda evil, tmp: Trainer.resume(_run_folder(tmp, evil)),
}


@pytest.mark.parametrize("site", sorted(LOAD_SITES))
def test_a_crafted_checkpoint_runs_no_code_on_load(site, shipped, tmp_path):
    marker = tmp_path / "pwned"
    evil = craft_non_tensor(shipped, shipped.parent / "evil.torchrl", marker)
    with pytest.raises(InhandError, match=rf"{tmp_path}.*\.torchrl: .*not a tensor"):
        LOAD_SITES[site](evil, tmp_path)
    assert not marker.exists()


@pytest.mark.parametrize("command", ["export", "evaluate", "write"])
def test_the_commands_refuse_a_crafted_checkpoint_in_one_line(command, shipped, tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = str(craft_non_tensor(shipped, shipped.parent / "evil.torchrl", marker))
    argv = {
        "export": ["export", evil, "--out", str(tmp_path / "export")],
        "evaluate": ["evaluate", evil, "--json", str(tmp_path / "e.json"), "--quiet"],
        "write": ["write", "hi", "--checkpoint", evil, "--out", str(tmp_path / "w.png")],
    }[command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "evil.torchrl" in err[0] and err[0].startswith("inhand: error:")
    assert not marker.exists()
    assert not (tmp_path / "export").exists()


def test_the_eager_backend_runs_no_code_even_with_a_matching_digest(shipped, tmp_path):
    from writing_rl.deploy.export import PolicyRunner, export

    export(shipped, tmp_path / "export")
    marker = tmp_path / "pwned"
    evil = craft_non_tensor(shipped, shipped.parent / "evil.torchrl", marker)
    m = json.loads((tmp_path / "export" / "manifest.json").read_text())
    m["checkpoint"] = str(evil)  # an attacker who rewrites the manifest too
    m["checkpoint_sha256"] = hashlib.sha256(evil.read_bytes()).hexdigest()
    (tmp_path / "export" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InhandError, match="not a tensor"):
        PolicyRunner(tmp_path / "export", "eager")
    assert not marker.exists()


def test_other_payloads_are_refused_before_anything_is_read(shipped, tmp_path):
    marker = tmp_path / "pwned"
    payloads = {
        # torchrl's pickle-based payload format (torch.load, weights only: refused anyway)
        "torch": {f"{STATE[:-6]}/state.pt": pickle.dumps(_Exploit(marker))},
        # a file the manifest does not list
        "unlisted": {"components/0001-other/state.json": b"{}"},
    }
    for name, add in payloads.items():
        dst = tmp_path / f"{name}.torchrl"
        _rewrite(shipped, dst, lambda n, d: d, add)
        with pytest.raises(CheckpointFileError, match=f"{name}.torchrl"):
            read_checkpoint(dst)
    # a tensor file holding a pickle instead of its bytes
    dst = tmp_path / "swapped.torchrl"
    _rewrite(
        shipped,
        dst,
        lambda n, d: pickle.dumps(_Exploit(marker)) if n.endswith("00000000.memmap") else d,
        {},
    )
    with pytest.raises(CheckpointFileError, match="expected 196 bytes"):
        read_checkpoint(dst)
    assert not marker.exists()


def test_non_finite_weights_are_refused_at_export(shipped, tmp_path, capsys):
    from torchrl.checkpoint import Checkpoint

    actor, _, _ = load_policy(shipped)
    with torch.no_grad():
        actor.module[0].module[1][0].weight[0, 0] = float("nan")  # the first layer's
    Checkpoint(format="archive", actor=actor).save(shipped.parent / "nan.torchrl")
    assert main(["export", str(shipped.parent / "nan.torchrl"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "nan.torchrl" in err and "1.0.weight: 1 NaN or infinite values" in err
    assert not (tmp_path / "o").exists()


def test_a_flipped_byte_is_refused(shipped, tmp_path):
    """A sample of single-byte flips over the archive (data, local headers, the directory);
    only a member's permission bits or creating system may change unnoticed (they change
    nothing that is loaded), so the sample leaves those out."""
    data = shipped.read_bytes()
    with zipfile.ZipFile(shipped) as z:
        start = z.start_dir
        unchecked = set()
        pos = start
        for info in z.infolist():
            unchecked |= {pos + 5, pos + 7, pos + 40, pos + 41}
            pos += 46 + len(info.filename.encode()) + len(info.extra) + len(info.comment)
    rng = np.random.default_rng(0)
    offsets = set(rng.integers(0, start, 40).tolist()) | set(range(start, len(data), 7))
    flipped = tmp_path / "flipped.torchrl"
    for offset in sorted(offsets - unchecked):
        b = bytearray(data)
        b[offset] ^= 0x10
        flipped.write_bytes(b)
        with pytest.raises(CheckpointFileError, match="flipped.torchrl"):
            read_checkpoint(flipped)
            raise AssertionError(f"a flip at byte {offset} of {len(data)} was not noticed")


# --- one run per folder ------------------------------------------------------------------------


def _hold_lock(folder: Path) -> subprocess.Popen:
    """Another process holding `folder`'s run lock (it prints 'held' once it does)."""
    code = (
        "import sys, time; from writing_rl.learn.run_lock import RunLock; "
        f"lock = RunLock({str(folder)!r}).acquire(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_on_a_folder_is_refused_naming_the_holder(tmp_path, capsys):
    run = tmp_path / "run"
    holder = _hold_lock(run)
    try:
        with pytest.raises(RunLockedError, match=rf"in use by pid {holder.pid} on "):
            RunLock(run).acquire()
        argv = ["train", "--run", str(run), "--quiet", "--num-envs", "4"]
        argv += ["--frames-per-batch", "64", "--pool-size", "2"]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {holder.pid}" in err[0]
        assert not (run / "config.json").exists()  # refused before any work
    finally:
        holder.kill()
        holder.wait()


def test_a_killed_runs_lock_is_taken_over(tmp_path):
    run = tmp_path / "run"
    holder = _hold_lock(run)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    lock = RunLock(run).acquire()
    assert lock.took_over["pid"] == holder.pid  # its record, stale: the kernel dropped its lock
    with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
        RunLock(run).acquire()  # held now, in this process too
    lock.release()
    RunLock(run).acquire().release()


# --- a kill during a checkpoint write -----------------------------------------------------------


def _steps(run: Path, tag: str) -> list[tuple[int, float]]:
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_a_resume_after_a_kill_mid_write_cleans_up_and_logs_each_step_once(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    run = tmp_path / "run"
    with Trainer.create(make_config(total_frames=128, **TINY_TRAIN), SimParams(), run) as t:
        t.train(progress=False, max_iterations=1)  # saved at 64 frames
    # the kill: the second batch was logged (step 128), then the checkpoint write died
    time.sleep(1.1)  # event files are named by the second: each later one sorts after
    stale = SummaryWriter(log_dir=str(run / "tb"))
    stale.add_scalar("train/lr", -1.0, global_step=128)
    stale.close()
    time.sleep(1.1)
    ckpts = run / "checkpoints"
    hexa = "0" * 32
    (saved,) = ckpts.iterdir()
    (ckpts / f".checkpoint-128.torchrl.stage-{hexa}" / "components").mkdir(parents=True)
    (ckpts / f".checkpoint-128.torchrl.archive-{hexa}").write_bytes(b"PK partial")
    # killed between the publish's two renames: the only copy of 64 is its backup
    os.replace(saved, ckpts / f".{saved.name}.backup-{hexa}")
    with Trainer.resume(run) as t:
        assert t.frames == 64
        assert list(ckpts.iterdir()) == [saved]
        t.train(progress=False)
    steps = _steps(run, "train/lr")
    assert [s for s, _ in steps] == [64, 128]
    assert steps[1][1] > 0  # the resumed run's value, not the killed run's


def test_a_run_folder_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "run").write_text("")
    with pytest.raises(InhandError, match="not a folder"):
        Trainer.create(make_config(**TINY_TRAIN), SimParams(), tmp_path / "run")
