"""`inhand export CKPT --out DIR`: the policy as ONNX and TorchScript, with a manifest.

The exported module maps the observation [B, 49] (layout in the manifest) to the mean action
[B, 6] in [-1, 1]: the training run's observation normalization, the MLP, tanh (the TanhNormal's
deterministic action) and a final clip. What the action means (offset or delta mode, its scale
in rad) is in the manifest, with the simulator parameters (or calibration) the policy was
trained on, as a file beside it. `PolicyRunner` runs any backend and rejects non-finite
observations before inference, naming the offending entries.

Integrity: the manifest's `files` lists every file the controller reads (`REQUIRED_FILES`:
the ONNX and TorchScript models and the parameter file) with its SHA-256, and the exported
checkpoint's SHA-256 for the eager backend (`checkpoint_sha256`); `read_manifest` refuses a
manifest that is not JSON, lacks a key, or lists fewer files, and `PolicyRunner` checks every
listed file (and the checkpoint, for eager) before loading anything. The checkpoint itself is
read tensors-only (`writing_rl.learn.safe_load`): corrupt, tampered or non-finite weights are
refused at export.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from writing_rl.errors import InhandError
from writing_rl.sim.params import params_to_dict, read_json_file
from writing_rl.task.writing_task import OBS_DIM, observation_slices

BACKENDS = ("eager", "torchscript", "onnx")
MANIFEST_FORMAT = "inhand-policy-export"
REQUIRED_FILES = ("policy.onnx", "policy.ts", "params.json")
"""The files of an export the controller reads; each is in the manifest's `files`."""


class MeanPolicy(nn.Module):
    """Observation [B, 49] -> mean action [B, 6] (normalization, MLP, tanh, clip)."""

    def __init__(self, actor):
        super().__init__()
        net = actor.module[0].module  # Sequential(RunningNorm, MLP, NormalParamExtractor)
        self.norm, self.mlp = net[0], net[1]

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        out = self.mlp(self.norm(observation))
        loc = out[..., : out.shape[-1] // 2]
        return torch.clamp(torch.tanh(loc), -1.0, 1.0)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_file(path: Path, digest: str, what: str) -> None:
    """`path` exists and has SHA-256 `digest`, else `InhandError` naming it."""
    if not path.is_file():
        raise InhandError(f"{path}: {what} is missing")
    try:
        ok = _sha256(path) == digest
    except OSError as e:
        raise InhandError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    if not ok:
        raise InhandError(f"{path}: does not match the manifest's SHA-256 (tampered or corrupt)")


def read_manifest(folder: str | Path) -> dict:
    """An export's `manifest.json`, its structure checked (not yet its files' digests)."""
    folder = Path(folder)
    path = folder / "manifest.json"
    if not path.exists():
        raise InhandError(f"{folder} is not a policy export (no manifest.json)")
    m = read_json_file(path, "export manifest")

    def bad(key: str, expected: str) -> None:
        raise InhandError(f"{path}: key {key!r}: expected {expected}")

    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        bad("format", repr(MANIFEST_FORMAT))
    files = m.get("files")
    if not isinstance(files, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in files.items()
    ):
        bad("files", "an object of file name -> SHA-256")
    missing = [f for f in (*REQUIRED_FILES, m.get("params_file")) if f not in files]
    if missing:
        bad("files", f"every file the controller reads, {list(REQUIRED_FILES)} (lacks {missing})")
    for name in files:
        if Path(name).name != name or name in ("", ".", ".."):
            bad("files", f"plain file names in the export folder, not {name!r}")
    obs, act = m.get("observation"), m.get("action")
    if not isinstance(obs, dict) or not isinstance(obs.get("layout"), dict):
        bad("observation", "an object with the layout")
    if not all(
        isinstance(v, list) and len(v) == 2 and all(isinstance(i, int) for i in v)
        for v in obs["layout"].values()
    ):
        bad("observation.layout", "name -> [start, stop]")
    if not isinstance(act, dict) or act.get("mode") not in ("offset", "delta"):
        bad("action", "an object with mode offset or delta")
    for key in ("scale_rad", "max_offset_rad"):
        v = act.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v < 0:
            bad(f"action.{key}", "a finite number >= 0")
    for key in ("checkpoint", "checkpoint_sha256", "params_file"):
        if not isinstance(m.get(key), str):
            bad(key, "a string")
    return m


def export(checkpoint: str | Path, out: str | Path) -> dict:
    """Write DIR/policy.onnx, DIR/policy.ts, DIR/params.json and DIR/manifest.json."""
    import mujoco
    import onnx
    import onnxruntime

    from writing_rl.learn.config import git_revision
    from writing_rl.learn.evaluate import load_policy

    actor, config, params = load_policy(checkpoint)
    if config.wrist != "compliant" or not config.observe_extrinsic:
        raise InhandError(
            f"{checkpoint}: an ablation variant (wrist {config.wrist}, observe_extrinsic "
            f"{config.observe_extrinsic}, preset {config.preset}) is a comparison in simulation; "
            "the controller runs the compliant wrist and the estimator: export a run of the "
            "default preset"
        )
    if config.action_mode not in ("offset", "delta"):
        raise InhandError(
            f"{checkpoint}: action mode {config.action_mode!r} (the grasp-frame action, an "
            "experiment in simulation) is not exported yet: the controller maps offset and "
            "delta actions"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    module = MeanPolicy(actor).eval()
    example = torch.zeros(1, OBS_DIM)
    with torch.no_grad():
        traced = torch.jit.trace(module, example)
    traced.save(str(out / "policy.ts"))
    torch.onnx.export(
        module,
        (example,),
        str(out / "policy.onnx"),
        input_names=["observation"],
        output_names=["action"],
        dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}},
        dynamo=False,
    )
    onnx.checker.check_model(onnx.load(str(out / "policy.onnx")))
    (out / "params.json").write_text(json.dumps(params_to_dict(params), indent=2))
    task = config.task()
    manifest = {
        "format": MANIFEST_FORMAT,
        "version": 1,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": _sha256(Path(checkpoint)),
        "observation": {
            "dim": OBS_DIM,
            "dtype": "float32",
            "layout": {k: [s.start, s.stop] for k, s in observation_slices().items()},
        },
        "action": {
            "dim": 6,
            "range": [-1.0, 1.0],
            "mode": task.action_mode,
            "scale_rad": task.action_scale if task.action_mode == "offset" else task.delta_scale,
            "max_offset_rad": task.max_offset,
            "joints": ["f1_mcp", "f1_pip", "f2_mcp", "f2_pip", "f3_mcp", "f3_pip"],
        },
        "pose_source": task.pose_source,
        # the target's pace the policy was trained at (its observation carries the velocity)
        "target_speed_mm_s": {
            "shapes": 1000.0 * task.speed,
            "glyphs": 1000.0 * task.glyph_pace,
        },
        "params_file": "params.json",
        "params_sha256": _sha256(out / "params.json"),
        "files": {name: _sha256(out / name) for name in REQUIRED_FILES},
        "versions": {
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "mujoco": mujoco.__version__,
            "git_revision": git_revision(),
        },
        "policy_hz": params.physics.policy_hz,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


class PolicyRunner:
    """One backend of an export folder: `runner(obs [B, 49] float32) -> action [B, 6]`."""

    def __init__(
        self, folder: str | Path, backend: str = "onnx", params_file: str | Path | None = None
    ):
        folder = Path(folder)
        if backend not in BACKENDS:
            raise InhandError(f"backend {backend!r}: expected one of {BACKENDS}")
        self.manifest = read_manifest(folder)
        layout = {k: tuple(v) for k, v in self.manifest["observation"]["layout"].items()}
        expected = {k: (s.start, s.stop) for k, s in observation_slices().items()}
        if layout != expected:
            raise InhandError(
                f"{folder}: the export's observation layout {layout} does not "
                f"match this code's {expected}"
            )
        for name, digest in self.manifest["files"].items():
            _check_file(folder / name, digest, f"the export's {name}")
        if (
            params_file is not None
            and _sha256(Path(params_file)) != self.manifest["files"][self.manifest["params_file"]]
        ):
            raise InhandError(
                f"{params_file}: not the parameter / calibration file the policy "
                f"was exported with ({self.manifest['params_file']})"
            )
        self.backend = backend
        if backend == "onnx":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.inter_op_num_threads = 1
            self._session = ort.InferenceSession(
                str(folder / "policy.onnx"), opts, providers=["CPUExecutionProvider"]
            )
        elif backend == "torchscript":
            self._module = torch.jit.load(str(folder / "policy.ts"))
        else:
            from writing_rl.learn.evaluate import load_policy

            ckpt = Path(self.manifest["checkpoint"])
            if not ckpt.is_file():
                raise InhandError(
                    f"{folder / 'manifest.json'}: the eager backend reloads the exported "
                    f"checkpoint {ckpt}, which is not there (use onnx or torchscript, or "
                    "export again)"
                )
            _check_file(ckpt, self.manifest["checkpoint_sha256"], "exported checkpoint")
            actor, _, _ = load_policy(ckpt)
            self._module = MeanPolicy(actor).eval()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim == 1:
            obs = obs[None]
        if obs.shape[-1] != OBS_DIM:
            raise InhandError(f"observation has {obs.shape[-1]} entries, expected {OBS_DIM}")
        bad = ~np.isfinite(obs)
        if bad.any():
            cols = sorted(set(np.flatnonzero(bad.any(axis=0)).tolist()))
            names = [
                k
                for k, s in observation_slices().items()
                if any(s.start <= c < s.stop for c in cols)
            ]
            raise InhandError(
                f"observation is not finite in {names} (entries {cols}); refusing to run the policy"
            )
        if self.backend == "onnx":
            return self._session.run(None, {"observation": obs})[0]
        with torch.no_grad():
            return self._module(torch.from_numpy(obs)).numpy()


__all__ = ["BACKENDS", "REQUIRED_FILES", "MeanPolicy", "PolicyRunner", "export", "read_manifest"]
