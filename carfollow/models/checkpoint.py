"""Checkpoints are plain dicts of tensors, numbers and strings.

They load with ``torch.load(path, weights_only=True)``: no pickled classes, so a checkpoint
from an untrusted source cannot run code, and it stays readable across package versions.
Writes go to a temporary file first and are renamed into place, so an interrupted save never
leaves a truncated checkpoint behind.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from ..errors import UserError

FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, kind: str, state: dict[str, Any], config_yaml: str = "",
                    owner: dict | None = None, **extra: Any) -> Path:
    """``owner`` (:meth:`carfollow.models.registry.FitTask.owner`): the job the checkpoint belongs to,
    checked by :func:`check_owner` before a job reuses a checkpoint it finds in its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": FORMAT_VERSION, "kind": kind, "config_yaml": config_yaml, "state": state, **extra}
    if owner is not None:
        payload["owner"] = dict(owner)
    payload = on_cpu(payload)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def on_cpu(obj: Any) -> Any:
    """``obj`` with every tensor inside (dicts, lists, tuples) on the CPU: a checkpoint written by a
    fit on a GPU then loads on a machine without one. A CPU tensor is returned as it is (no copy),
    so what a CPU fit saves is unchanged."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


class CheckpointError(UserError, ValueError):
    """A checkpoint file that cannot be used: truncated, corrupt, foreign, or missing keys."""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - torch raises OSError, EOFError, UnicodeDecodeError, RuntimeError, ...
        why = (str(e).strip().splitlines() or [""])[0][:160]  # torch's messages run to paragraphs
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({type(e).__name__}: {why}); delete it or "
                              "rerun with force=true") from None
    if not isinstance(payload, dict) or "kind" not in payload or "state" not in payload:
        raise CheckpointError(f"{path}: not a carfollow checkpoint (no 'kind'/'state' keys); delete it or rerun "
                              "with force=true")
    return payload


def require_keys(payload: dict[str, Any], keys: Iterable[str], path: str | Path = "") -> None:
    """Each dotted key (``"network.history"``) must be in the payload; the error names the missing ones."""
    missing = []
    for dotted in keys:
        node = payload
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                missing.append(dotted)
                break
            node = node[part]
    if missing:
        raise CheckpointError(f"{path or '<checkpoint>'}: {payload.get('kind')!r} checkpoint lacks {missing} "
                              "(written by another version, or not this kind's); delete it or rerun with force=true")


def _who(owner: dict) -> str:
    job = f", job {owner['job'][:12]}" if owner.get("job") else ""
    return (f"{owner.get('kind')} model {owner.get('model')!r} (driver {owner.get('driver')!r}, "
            f"seed {owner.get('seed')}{job})")


def check_owner(payload: dict[str, Any], expected: dict, path: str | Path = "") -> None:
    """A checkpoint found in a job's folder must be that job's own: the same kind, model name,
    driver and seed, and (where ``expected`` names one) the same job fingerprint. Anything else,
    a checkpoint of another model copied there or one that records no owner, is refused, naming
    both, instead of being reused as this job's result."""
    owner = payload.get("owner")
    if not isinstance(owner, dict):
        raise CheckpointError(f"{path or '<checkpoint>'}: a {payload.get('kind')!r} checkpoint that records no owning "
                              f"job (written by an older carfollow, or not by a carfollow job), found where "
                              f"{_who(expected)} belongs; delete it or rerun with force=true")
    keys = [k for k in ("kind", "model", "driver", "seed", "job") if k != "job" or expected.get("job")]
    if any(str(owner.get(k)) != str(expected.get(k)) for k in keys):
        raise CheckpointError(f"{path or '<checkpoint>'}: this checkpoint is {_who(owner)}, not this job's "
                              f"{_who(expected)}; move it away, or rerun with force=true to refit")


def content_hash(paths: Iterable[str | Path]) -> str:
    """A hash of the files' contents, in the given order: results derived from checkpoints store it,
    so that a model re-fitted since (same path, new weights) is scored again instead of reused."""
    h = hashlib.sha1()
    for path in paths:
        h.update(Path(path).read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def fit_key(checkpoints: dict[str, str]) -> str:
    """One string per fit: seeds whose per-driver checkpoints are the same files hold the same fit
    (a seed-free kind, Loess, serves every seed with the first seed's models)."""
    return json.dumps(checkpoints, sort_keys=True)
