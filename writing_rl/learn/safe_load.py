"""Loading a checkpoint without running code: JSON and raw tensor bytes, nothing else.

A TorchRL checkpoint (`torchrl.checkpoint`; a `.torchrl` zip archive or a folder) holds
`manifest.json` and, per component, `state.json` (the state dict's structure, JSON) beside
`state/meta.json` and `state/tensor_*.memmap` (each tensor's dtype and shape, and its raw
bytes). tensordict's own loader also follows any other entry `meta.json` names, and unpickles
a non-tensor one (a crafted archive runs code on load). Every load in this project goes
through `load_checkpoint` instead, which reads the files itself and refuses, naming the path:

- any member but those files (a pickle, a torch payload, a nested collection, a file the
  manifest does not list, a name twice), and any `meta.json` entry that is not a dense
  tensor of a plain dtype whose file holds exactly its bytes;
- a corrupt archive: each member's CRC-32, and each local header against the central
  directory (name, versions, flags, method, time, CRC, sizes, extra), members back to back
  (a flipped byte anywhere is refused, but in a member's permission bits or creating system,
  which change nothing that is loaded);
- state the state dict's JSON cannot hold (only tensors, numbers, strings, lists, tuples,
  dicts), and floating tensors with NaN or infinite values (a diverged run).

Nothing is unpickled and no class named in a file is imported. Saving stays with
`torchrl.checkpoint.Checkpoint` (atomic, the same format).
"""

from __future__ import annotations

import io
import json
import math
import re
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from writing_rl.errors import InhandError

MAX_CHECKPOINT_BYTES = 1 << 30
"""A checkpoint larger than this is refused before reading (the project's are a few MB)."""
MAX_DEPTH = 64
"""The deepest nesting of a state dict's JSON structure that is read."""

DTYPES = {
    f"torch.{name}": getattr(torch, name)
    for name in (
        "float64",
        "float32",
        "float16",
        "bfloat16",
        "int64",
        "int32",
        "int16",
        "int8",
        "uint8",
        "bool",
    )
}
_MEMBER = re.compile(
    r"components/(?P<index>\d{4})-(?P<name>[A-Za-z0-9_]+)/"
    r"(?P<file>state\.json|state/meta\.json|state/(?P<tensor>tensor_\d{8})\.memmap)"
)
_META_HEADER = {"shape", "device", "_type", "_format_version", "_class", "_names"}
_TENSOR_ENTRY = {"device", "shape", "dtype", "is_nested"}
_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")
_CENTRAL_HEADER = struct.Struct("<4sBBBBHHHHIIIHHHHHII")
_END_RECORD = struct.Struct("<4sHHHHIIH")


class CheckpointFileError(InhandError, ValueError):
    """A checkpoint that is missing, corrupt, tampered or not this code's; names the path."""


def _fail(path: Path, what: str) -> None:
    raise CheckpointFileError(f"checkpoint {path}: {what}")


def _json(path: Path, member: str, data: bytes) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        _fail(path, f"{member} is not valid JSON ({type(e).__name__})")


# --- reading the files ------------------------------------------------------------------------


def _dos_time(date_time: tuple[int, ...]) -> tuple[int, int]:
    y, mo, d, h, mi, s = date_time
    return h << 11 | mi << 5 | s // 2, (y - 1980) << 9 | mo << 5 | d


def _zip_members(path: Path, data: bytes) -> dict[str, bytes]:
    """Every member of the zip archive `data`, its structure checked byte for byte."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        _fail(path, f"not a readable checkpoint archive ({e})")
    infos = sorted(archive.infolist(), key=lambda i: i.header_offset)
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        _fail(path, "the archive names a member twice")
    if archive.comment:
        _fail(path, "the archive has a comment (not written by torchrl)")
    pos = 0
    for info in infos:
        if info.header_offset != pos:
            _fail(path, f"{info.filename}: not where the previous member ends (corrupt)")
        header = data[pos : pos + _LOCAL_HEADER.size]
        if len(header) < _LOCAL_HEADER.size:
            _fail(path, f"{info.filename}: truncated")
        sig, version, flags, method, time, date, crc, csize, usize, nlen, elen = (
            _LOCAL_HEADER.unpack(header)
        )
        start = pos + _LOCAL_HEADER.size
        name = data[start : start + nlen]
        extra = data[start + nlen : start + nlen + elen]
        encoding = "utf-8" if flags & 0x800 else "cp437"
        agrees = (
            sig == b"PK\x03\x04"
            and version == info.extract_version == info.create_version
            and (info.external_attr >> 16) & 0o170000 in (0, 0o100000)  # a plain file
            and info.external_attr & 0xFFFF == 0
            and flags == info.flag_bits
            and not flags & 0x8  # no data descriptor: the sizes are in the header
            and method == info.compress_type
            and (time, date) == _dos_time(info.date_time)
            and (crc, csize, usize) == (info.CRC, info.compress_size, info.file_size)
            and name == info.orig_filename.encode(encoding)
            and extra == info.extra
            and not info.comment
            and info.volume == 0
            and info.internal_attr == 0
        )
        if not agrees:
            _fail(path, f"{info.filename}: its header does not match the directory (corrupt)")
        pos = start + nlen + elen + csize
    if pos != archive.start_dir:
        _fail(path, "bytes between the members and the directory (corrupt)")
    # the directory as it is on disk: zipfile reads leniently (e.g. a comment length that
    # runs past the directory reads as no comment)
    for info in archive.infolist():
        raw = data[pos : pos + _CENTRAL_HEADER.size]
        if len(raw) < _CENTRAL_HEADER.size:
            _fail(path, "the directory is truncated")
        f = _CENTRAL_HEADER.unpack(raw)
        nlen, elen, clen, disk, internal = f[12:17]
        name = data[pos + _CENTRAL_HEADER.size : pos + _CENTRAL_HEADER.size + nlen]
        if (
            f[0] != b"PK\x01\x02"
            or f[18] != info.header_offset
            or name != info.orig_filename.encode("utf-8" if f[5] & 0x800 else "cp437")
            or (elen, clen, disk, internal) != (len(info.extra), 0, 0, 0)
        ):
            _fail(path, f"{info.filename}: its directory entry is corrupt")
        pos += _CENTRAL_HEADER.size + nlen + elen
    end = data[pos:]
    if len(end) != _END_RECORD.size:
        _fail(path, "bytes after the directory (corrupt or an archive comment)")
    sig, disk, cd_disk, here, total, size, offset, clen = _END_RECORD.unpack(end)
    n = len(infos)
    if (sig, disk, cd_disk, here, total, size, offset, clen) != (
        b"PK\x05\x06",
        0,
        0,
        n,
        n,
        pos - archive.start_dir,
        archive.start_dir,
        0,
    ):
        _fail(path, "its end record is corrupt")
    out = {}
    for info in infos:
        try:
            out[info.filename] = archive.read(info)  # checks the CRC-32
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
            _fail(path, f"{info.filename}: {e}")
    return out


def _folder_members(path: Path) -> dict[str, bytes]:
    out = {}
    for f in sorted(path.rglob("*")):
        rel = f.relative_to(path).as_posix()
        if f.is_symlink():
            _fail(path, f"{rel} is a symbolic link")
        if f.is_file():
            out[rel] = f.read_bytes()
        elif not f.is_dir():
            _fail(path, f"{rel} is not a plain file")
    return out


def _members(path: Path) -> dict[str, bytes]:
    if not path.exists():
        raise CheckpointFileError(f"checkpoint {path} does not exist")
    try:
        if path.is_dir():
            return _folder_members(path)
        if path.stat().st_size > MAX_CHECKPOINT_BYTES:
            _fail(path, f"larger than {MAX_CHECKPOINT_BYTES} bytes")
        return _zip_members(path, path.read_bytes())
    except OSError as e:
        _fail(path, f"cannot be read ({e.strerror or e})")


# --- the state dicts ------------------------------------------------------------------------


def _tensors(path: Path, folder: str, files: dict[str, bytes]) -> dict[str, torch.Tensor]:
    """The raw tensors of one component, from `state/meta.json` and its `.memmap` files."""
    meta = _json(path, f"{folder}/state/meta.json", files.pop("state/meta.json"))
    if not isinstance(meta, dict):
        _fail(path, f"{folder}/state/meta.json: expected an object")
    if meta.get("_class", "tensordict:TensorDict") != "tensordict:TensorDict":
        _fail(path, f"{folder}/state/meta.json: _class {meta['_class']!r} is not a TensorDict")
    out = {}
    for key, entry in meta.items():
        if key in _META_HEADER:
            continue
        if (
            not re.fullmatch(r"tensor_\d{8}", key)
            or not isinstance(entry, dict)
            or set(entry) != _TENSOR_ENTRY
        ):
            _fail(path, f"{folder}/state/meta.json: entry {key!r} is not a tensor (refused)")
        shape = entry["shape"]
        if (
            entry["dtype"] not in DTYPES
            or entry["is_nested"] is not False
            or not isinstance(shape, list)
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        ):
            _fail(path, f"{folder}/state/meta.json: entry {key!r}: not a dense tensor")
        dtype = DTYPES[entry["dtype"]]
        numel = math.prod(shape)
        raw = files.pop(f"state/{key}.memmap", None)
        expected = numel * torch.empty((), dtype=dtype).element_size()
        if raw is None and numel == 0:
            out[key] = torch.empty(shape, dtype=dtype)
            continue
        if raw is None or len(raw) != expected:
            got = "no file" if raw is None else f"{len(raw)} bytes"
            _fail(path, f"{folder}/state/{key}.memmap: expected {expected} bytes, got {got}")
        out[key] = torch.frombuffer(bytearray(raw), dtype=dtype).reshape(shape)
    if files:
        _fail(path, f"{folder}: files no tensor entry names: {sorted(files)} (refused)")
    return out


def _decode(value: Any, tensors: Mapping[str, torch.Tensor], where: str, depth: int = 0) -> Any:
    """torchrl's state-dict schema (`_encode_state_dict_value`), restricted to plain data."""
    if depth > MAX_DEPTH:
        raise ValueError(f"{where}: nested deeper than {MAX_DEPTH}")
    if not isinstance(value, dict) or not isinstance(value.get("kind"), str):
        raise ValueError(f"{where}: not a state-dict entry")
    kind = value["kind"]
    if kind in ("tensor", "numpy"):
        tensor = tensors.get(value.get("key"))
        if tensor is None:
            raise ValueError(f"{where}: names no tensor of the component")
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            bad = int((~torch.isfinite(tensor)).sum())
            raise ValueError(f"{where}: {bad} NaN or infinite values of {tensor.numel()}")
        if kind == "tensor":
            return tensor.clone()
        dtype = np.dtype(str(value.get("dtype")))
        if dtype.kind not in "biuf":
            raise ValueError(f"{where}: numpy dtype {dtype} refused")
        return tensor.numpy().astype(dtype, copy=True)
    if kind in ("dict", "ordered_dict"):
        out: dict = OrderedDict() if kind == "ordered_dict" else {}
        for item in value.get("items", []):
            if not isinstance(item, list) or len(item) != 2:
                raise ValueError(f"{where}: a malformed item")
            key = _decode(item[0], tensors, where, depth + 1)
            if isinstance(key, list | dict | torch.Tensor | np.ndarray):
                raise ValueError(f"{where}: an unhashable key")
            out[key] = _decode(item[1], tensors, f"{where}.{key}", depth + 1)
        if value.get("metadata") is not None:
            out._metadata = _decode(value["metadata"], tensors, where, depth + 1)  # type: ignore[attr-defined]
        return out
    if kind in ("list", "tuple"):
        items = [
            _decode(v, tensors, f"{where}[{i}]", depth + 1)
            for i, v in enumerate(value.get("items", []))
        ]
        return items if kind == "list" else tuple(items)
    if kind == "torch_size":
        items = value.get("items")
        if not isinstance(items, list) or not all(isinstance(n, int) for n in items):
            raise ValueError(f"{where}: a malformed size")
        return torch.Size(items)
    if kind == "value":
        v = value.get("value")
        if v is not None and not isinstance(v, bool | int | float | str):
            raise ValueError(f"{where}: a malformed value")
        return v
    raise ValueError(f"{where}: entry kind {kind!r} refused (only tensors and plain data)")


def read_checkpoint(
    path: str | Path, components: Collection[str] | None = None
) -> tuple[dict, dict[str, Any]]:
    """The manifest and the state dicts of `components` (default: all) of a checkpoint,
    validated as the module says; raises `CheckpointFileError` naming the path."""
    path = Path(path)
    members = _members(path)
    if "manifest.json" not in members:
        _fail(path, "no manifest.json (not a TorchRL checkpoint)")
    manifest = _json(path, "manifest.json", members.pop("manifest.json"))
    if (
        not isinstance(manifest, dict)
        or manifest.get("format") != "torchrl.checkpoint"
        or manifest.get("format_version") != 1
        or not isinstance(manifest.get("components"), dict)
    ):
        _fail(path, "manifest.json is not a torchrl.checkpoint version 1 manifest")
    by_folder: dict[str, dict[str, bytes]] = {}
    for member, data in members.items():
        m = _MEMBER.fullmatch(member)
        if m is None:
            _fail(path, f"{member}: not a tensor or JSON file of a component (refused)")
        folder = f"components/{m['index']}-{m['name']}"
        by_folder.setdefault(folder, {})[m["file"]] = data
    records = manifest["components"]
    listed = set()
    for name, record in records.items():
        if (
            not isinstance(record, dict)
            or record.get("adapter") != "torchrl.state_dict"
            or record.get("adapter_version") != 1
            or not isinstance(record.get("path"), str)
            or not isinstance(record.get("files"), list)
        ):
            _fail(path, f"manifest.json: component {name!r} is not a plain state dict")
        folder = record["path"]
        if not re.fullmatch(rf"components/\d{{4}}-{re.escape(str(name))}", folder):
            _fail(path, f"manifest.json: component {name!r} has path {folder!r}")
        if sorted(record["files"]) != sorted(by_folder.get(folder, {})):
            _fail(path, f"component {name!r}: its files are not the ones the manifest lists")
        listed.add(folder)
    extra = set(by_folder) - listed
    if extra:
        _fail(path, f"files of no listed component: {sorted(extra)} (refused)")
    wanted = list(records) if components is None else [c for c in components if c in records]
    states = {}
    for name in wanted:
        files = dict(by_folder[records[name]["path"]])
        if "state.json" not in files or "state/meta.json" not in files:
            _fail(path, f"component {name!r} has no state.json or state/meta.json")
        schema = _json(path, f"{records[name]['path']}/state.json", files.pop("state.json"))
        tensors = _tensors(path, records[name]["path"], files)
        try:
            states[name] = _decode(schema, tensors, name)
        except ValueError as e:
            _fail(path, f"component {e}")
    return manifest, states


def load_checkpoint(
    path: str | Path, targets: Mapping[str, Any], optional: Collection[str] = ()
) -> dict:
    """Restore each of `targets` (name -> an object with `load_state_dict`) from the checkpoint
    at `path`, in name order (as `torchrl.checkpoint` does: the random state after the rest);
    a name in `optional` may be absent. Returns the manifest."""
    path = Path(path)
    manifest, states = read_checkpoint(path, list(targets))
    missing = [n for n in targets if n not in states and n not in optional]
    if missing:
        _fail(path, f"no component {missing} (it holds {sorted(manifest['components'])})")
    for name in sorted(states):
        try:
            targets[name].load_state_dict(states[name])
        except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
            _fail(path, f"component {name!r} does not fit this code's ({e})")
    return manifest


__all__ = ["CheckpointFileError", "load_checkpoint", "read_checkpoint"]
