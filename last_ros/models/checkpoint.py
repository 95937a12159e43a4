"""Checkpoints of step 2: the three networks, their configuration and the data they came from.

Loaded with `torch.load(..., weights_only=True)` only: a checkpoint is data,
never code. Every way a file can fail to be one of ours (missing, damaged,
foreign, from an incompatible version) is a CheckpointError naming the file.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch
import torch.nn as nn

from ..models.transformers import CausalEncoder, ModelConfig, Policy, VariationalEncoder
from ..outputs import checkpoint_file, checkpoint_problem, write_whole
from . import methods as methods_

# 2: nanoGPT-style blocks with rotary positions (format 1 had nn.TransformerEncoderLayer and a learned
# position table; its weights do not fit).
CHECKPOINT_FORMAT = "last_ros.tvi/2"


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged or not one of ours."""


def build_models(method, mcfg: ModelConfig) -> nn.ModuleDict:
    """q, p and pi as the method uses them (BC: pi alone, without skills)."""
    nets = {"pi": Policy(mcfg, use_skills=method.skills)}
    if method.skills:
        nets["q"] = VariationalEncoder(mcfg, use_g=method.language_g and method.initial_segmentation,
                                       codebook=not method.variational)
        nets["p"] = CausalEncoder(mcfg)
    return nn.ModuleDict(nets)


def checkpoint(method, mcfg: ModelConfig, models: nn.Module, strings: list[str], vectors: torch.Tensor, *,
               config: dict, kept: dict | None = None, **more) -> dict:
    """A checkpoint of this format: the networks with their Method and ModelConfig, the goal vocabulary
    (strings and their sentence vectors) and the kept skills (id -> segments), what every reader needs;
    the training run adds its own fields (`more`: optimiser, random state, history, provenance)."""
    return {"format": CHECKPOINT_FORMAT, "config": config, "method": method.to_dict(), "model_config": mcfg.to_dict(),
            # each tensor its own storage: a training's parameters are views of one buffer (tvi/optim.py), which
            # torch.save would store as one, shared by every tensor of the file
            "models": {k: v.clone() for k, v in models.state_dict().items()},
            "vocab": {"strings": list(strings), "vectors": vectors},
            "kept_skills": {int(k): int(v) for k, v in (kept or {}).items()}, **more}


DIGEST = "digest"  # the key of a saved state's content digest


def content_digest(obj) -> str:
    """sha256 of a state's contents: every tensor's dtype, shape and bytes, every other value's repr, in the
    order of sorted keys. torch.load checks no checksum: 64 bytes flipped inside a file load as other
    weights (a vocabulary value of 3.9e37), and only this tells."""
    h = hashlib.sha256()

    def walk(x):
        if isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)};".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x, key=repr):
                walk(k)
                walk(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[")
            for v in x:
                walk(v)
            h.update(b"]")
        else:
            h.update(repr(x).encode() + b";")

    walk(obj)
    return h.hexdigest()


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic: a kill, a full disk or a second writer never leaves half a checkpoint (outputs.write_whole).
    Serialised in memory first, so that a failed write is an OSError with its reason, not torch's C++
    stream error. The state carries its content digest, checked by every load (read_torch)."""
    body = {k: v for k, v in state.items() if k != DIGEST}
    buf = io.BytesIO()
    torch.save({**body, DIGEST: content_digest(body)}, buf)
    write_whole(path, buf.getbuffer())


TRAINING_ONLY = ("optimizer", "rng", "threads")  # what only a resumed training reads


def weights_only(state: dict) -> dict:
    """A checkpoint to act with, not to train on: `state` without the optimiser and random state (two
    thirds of a LAST training checkpoint) and its lists of training and validation episodes. It loads
    wherever a checkpoint is taken (last-eval, last-rl, the nodes) and acts exactly as `state` does."""
    out = {k: v for k, v in state.items() if k not in TRAINING_ONLY}
    out["provenance"] = {k: v for k, v in state.get("provenance", {}).items()
                         if k not in ("train_episodes", "val_episodes")}
    out["weights_only"] = True
    return out


def device_problem(device: str) -> str:
    """Why `device` cannot hold a model on this machine, or "" if it can: the one check of a device
    setting (last-train, last-eval, last-rl, the nodes)."""
    try:
        kind = torch.device(device).type
    except RuntimeError:
        return "not a torch device (cpu, cuda, cuda:1, ...)"
    return "CUDA is not available on this machine" if kind == "cuda" and not torch.cuda.is_available() else ""


def read_torch(path: Path, device="cpu", what: str = "checkpoint", data: bytes | None = None):
    """torch.load(path, weights_only=True), or CheckpointError naming the file: one that the safe unpickler
    refuses (a class, a function, an instruction it does not run: torch words each its own way) is unsafe,
    and torch's advice to load it anyway is not ours to give; anything else is damaged or not a torch file.
    `data`: the file's bytes, read already (what is loaded is then what was digested)."""
    try:
        state = torch.load(path if data is None else io.BytesIO(data), map_location=device, weights_only=True)
    except Exception as exc:
        text = str(exc)
        if "weights only load failed" in text.lower():
            raise CheckpointError(f"{path}: not a last_ros {what}: it holds Python objects besides tensors and plain "
                                  "data, and will not be loaded (that could run code)") from None
        why = text.splitlines()[0] if text else type(exc).__name__
        why = why.split(". ")[0].rstrip(".")  # its first sentence, whole
        raise CheckpointError(f"{path}: not a loadable {what} (damaged, or not a torch file: {why})") from None
    if isinstance(state, dict) and DIGEST in state:  # files saved before digests were written have none
        if content_digest({k: v for k, v in state.items() if k != DIGEST}) != state.pop(DIGEST):
            raise CheckpointError(f"{path}: damaged: its contents differ from the digest saved with them (a "
                                  f"disk or copy error, or an edit); train or export it again")
    return state


def file_digest(data: bytes) -> str:
    """What names a checkpoint file wherever it is played (Action.model, Skill.model): the first 16 hex
    digits of the sha256 of its bytes."""
    return hashlib.sha256(data).hexdigest()[:16]


def load_checkpoint(path: str | Path, device="cpu", digest: bool = False):
    """A checkpoint (a file, or a folder's checkpoint.pt), loaded with weights_only=True; CheckpointError
    names the file and the problem. With `digest`: (the state, file_digest of the very bytes loaded)."""
    path = checkpoint_file(path)
    if problem := checkpoint_problem(path):
        raise CheckpointError(problem)
    try:
        data = path.read_bytes() if digest else None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    state = read_torch(path, device, "checkpoint", data)
    found = state.get("format") if isinstance(state, dict) else type(state).__name__
    if isinstance(found, str) and found.startswith("last_ros.tvi/") and found != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: made by another version of last_ros (format {found!r}, this one reads "
                              f"{CHECKPOINT_FORMAT!r}); train it again with last-train")
    if found != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a last_ros TVI checkpoint (format {found!r}, expected {CHECKPOINT_FORMAT!r})")
    return (state, file_digest(data)) if digest else state


def models_from_checkpoint(state: dict, device="cpu", path: str | Path = "checkpoint", **model_overrides):
    """(models, method, model config) from a loaded checkpoint; `model_overrides` may change test-time
    settings such as the attention window. CheckpointError if the weights do not fit."""
    try:
        method = methods_.Method(**state["method"])
        mcfg = ModelConfig(**{**state["model_config"], **model_overrides})
        models = build_models(method, mcfg).to(device)
        models.load_state_dict(state["models"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: incompatible checkpoint ({type(exc).__name__}: {str(exc)[:300]})") from None
    return models, method, mcfg
