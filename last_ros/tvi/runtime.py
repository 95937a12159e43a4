"""What a training run needs besides the algorithm (tvi/train.py): the train/validation split and length-
bucketed batches, data-parallel ranks, random state and thread count for bit-exact resume, the check
that a checkpoint may resume, the checkpoint's contents, and the logs."""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ..data.account import observation_digest
from ..models.checkpoint import checkpoint
from ..options import differences


def split(keys: list, fraction: float, seed: int) -> tuple[set, set]:
    order = torch.randperm(len(keys), generator=torch.Generator().manual_seed(seed)).tolist()
    n_val = max(1, round(len(keys) * fraction)) if len(keys) > 1 and fraction > 0 else 0
    val = {keys[i] for i in order[:n_val]}
    return set(keys) - val, val


def batches(lengths: list[int], batch_size: int, seed: int, pool: int = 50) -> list[list[int]]:
    """Shuffled batches of similar lengths, so that padding stays small.

    Shuffle, sort each pool of `pool` batches' worth of episodes by length, cut
    it into batches, then shuffle the batches. Deterministic in `seed`.
    """
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(lengths), generator=g).tolist()
    out = []
    for i in range(0, len(order), pool * batch_size):
        chunk = sorted(order[i:i + pool * batch_size], key=lambda j: lengths[j])
        out += [chunk[j:j + batch_size] for j in range(0, len(chunk), batch_size)]
    return [out[i] for i in torch.randperm(len(out), generator=g).tolist()]


def distributed(cfg) -> tuple[int, int, bool]:
    """(rank, world size, whether this call joined the process group). Under torchrun (WORLD_SIZE > 1) it
    joins the group, NCCL on GPUs and gloo on CPU, unless the caller already has (to train several runs
    in one launch: a group cannot be joined again once left)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, False
    import torch.distributed as dist

    joined = not dist.is_initialized()
    if joined:
        dist.init_process_group("nccl" if cfg.device.startswith("cuda") else "gloo")
    if cfg.device.startswith("cuda"):
        cfg.device = f"cuda:{os.environ.get('LOCAL_RANK', '0')}"
        torch.cuda.set_device(cfg.device)
    return dist.get_rank(), world, joined


# Settings a run may resume under with other values: where it runs and what it reports, not what it learns
# (and the number of epochs, as long as the epochs done were trained as the new total would train them).
RESUME_FREE = ("bags", "out", "device", "eval_episodes", "snapshots", "epochs")


def data_digests(trajs, train_keys, val_keys) -> dict[str, str]:
    """What the training and validation episodes hold, two digests each: `train`/`val` over every episode's
    level, seed, actions and stored segmentation; `train_obs`/`val_obs` over what it saw as well: every
    observation, the mission, the rewards and how it ended (a bag edited in place, a grid changed, resumes
    no more). In no order. Paths and episode ids name episodes; these say what is in them, so another
    recording laid out the same way does not pass for this one. (Checkpoints saved before `*_obs` existed
    are compared on the first two.)"""
    def one(t) -> bytes:
        h = hashlib.sha256(f"{t.provenance.level}\0{t.provenance.seed}\0".encode())
        h.update(np.asarray(t.actions, np.int64).tobytes())
        if t.beta_bar is not None:
            h.update(np.asarray(t.beta_bar, bool).tobytes() + "\0".join(t.g or []).encode())
        return h.digest()

    def seen(t, first: bytes) -> bytes:  # `first`: one(t)
        observed = observation_digest([*t.images, t.final_image], [*t.directions, t.final_direction or 0])
        h = hashlib.sha256(first + f"{t.goal}\0{int(t.terminated)}{int(t.truncated)}\0{observed}".encode())
        h.update(np.asarray(t.rewards, np.float32).tobytes())
        return h.digest()

    firsts = {t.key: one(t) for t in trajs}
    out = {}
    for suffix, per in (("", firsts), ("_obs", {t.key: seen(t, firsts[t.key]) for t in trajs})):
        out.update({name + suffix: hashlib.sha256(b"".join(sorted(per[k] for k in keys))).hexdigest()
                    for name, keys in (("train", train_keys), ("val", val_keys))})
    return out


def schedule_span(state: dict | None, cfg) -> int:
    """The epochs the warm-up and Gumbel schedules span: --epochs, re-planned on a resume when the epochs
    done followed the same schedules (then the run is the uninterrupted one); past a finished run whose
    schedules would differ, they stay as they ended and the extra epochs train at their final values."""
    if state is None:
        return cfg.epochs
    planned, done = state.get("schedule_epochs", state["config"]["epochs"]), range(state["epoch"])
    if state["epoch"] >= planned and cfg.epochs > planned and _schedule(cfg, planned, done) != _schedule(
            cfg, cfg.epochs, done):
        return planned
    return cfg.epochs


def _schedule(cfg, span: int, epochs) -> list[tuple]:
    """(compress, Gumbel temperature) of each epoch under schedules spanning `span` epochs."""
    from .loss import gumbel_temperature

    warmup = math.ceil(cfg.warmup * span)
    return [(e >= warmup, gumbel_temperature(cfg, e, span)) for e in epochs]


def resume_mismatch(state: dict, cfg, train_keys, val_keys, digests: dict | None = None) -> list[str]:
    """What differs between a checkpoint's settings and data and this run's TrainConfig `cfg` (empty: it
    may resume). `digests`: this run's data_digests, compared where the checkpoint has them."""
    if state.get("weights_only"):
        return ["the checkpoint holds weights only (last-export): it acts, but no training resumes from it"]
    # A setting the checkpoint predates was at its default there.
    saved = {**asdict(type(cfg)()), **state["config"]}
    now = asdict(cfg)
    differs = differences(saved, now, [k for k in now if k not in RESUME_FREE])
    # Another --epochs re-plans the schedules of an unfinished run: the epochs done must have followed the
    # re-planned ones (a finished run's stay as they ended: schedule_span).
    planned, span = state.get("schedule_epochs", saved["epochs"]), schedule_span(state, cfg)
    done = range(state["epoch"])
    if not differs and span != planned and _schedule(cfg, planned, done) != _schedule(cfg, span, done):
        differs.append(f"epochs {planned} there, {cfg.epochs} now: the warm-up or Gumbel schedule of the "
                       f"{state['epoch']} epoch(s) done would differ")

    def where(keys):  # episodes by their bag's path below the bags' common folder: moving the data is fine
        keys = [tuple(k) for k in keys]
        root = os.path.commonpath([b for b, _ in keys]) if len(keys) > 1 else ""
        return sorted((os.path.relpath(b, root) if root else Path(b).name, e) for b, e in keys)

    prov = state["provenance"]
    if where(prov["train_episodes"]) != where(train_keys) or where(prov["val_episodes"]) != where(val_keys):
        differs.append(f"data: {len(prov['train_episodes'])} training and {len(prov['val_episodes'])} validation "
                       f"episodes there, {len(train_keys)} and {len(val_keys)} now"
                       + (", not the same ones" if len(prov["train_episodes"]) == len(train_keys) else ""))
    elif digests and prov.get("digests"):
        there = prov["digests"]
        which = [n for n in ("train", "val") if there[n] != digests[n]]
        seen = [n for n in ("train", "val") if n not in which and there.get(f"{n}_obs", digests[f"{n}_obs"])
                != digests[f"{n}_obs"]]
        if which:
            differs.append(f"data: the same bag layout and episode ids, but other episodes in them "
                           f"({' and '.join(which)}: level, seed, actions or segmentation differ)")
        elif seen:
            differs.append(f"data: the same episodes, but what they saw differs ({' and '.join(seen)}: an "
                           "observation, the mission, a reward or how an episode ended); was a bag changed?")
    return differs


def rng_states(world: int, device: str) -> list[dict]:
    """The random generators of every rank (rank order): CPU, and CUDA where training runs on it."""
    mine = {"cpu": torch.get_rng_state()}
    if str(device).startswith("cuda"):
        mine["cuda"] = torch.cuda.get_rng_state(device)
    if world == 1:
        return [mine]
    import torch.distributed as dist

    states = [None] * world
    dist.all_gather_object(states, mine)
    return states


def restore_rng(states: list[dict], rank: int, world: int, device: str, log) -> None:
    if len(states) != world:  # the draws of another world size cannot be replayed
        log(f"resuming with {world} process(es) a run of {len(states)}: random draws differ from an uninterrupted run")
    mine = states[rank % len(states)]
    if ("cuda" in mine) != str(device).startswith("cuda"):  # the Gumbel noise comes from another generator
        log(f"resuming on {device} a run that began on {'a GPU' if 'cuda' in mine else 'the CPU'}: random draws "
            "differ from an uninterrupted run")
    torch.set_rng_state(mine["cpu"])
    if "cuda" in mine and str(device).startswith("cuda"):
        torch.cuda.set_rng_state(mine["cuda"], device)


def checkpoint_state(*, cfg, method, mcfg, models, opt, rng, epoch, history, vocab, trajs, train_keys, val_keys,
                     usage, kept=None, final=None, digests=None, schedule_epochs=None) -> dict:
    """A training run's checkpoint: models/checkpoint.py's fields, and the optimiser, the random state and
    thread count to resume from, the history, the skill usage, q's final statistics and where the data
    came from."""
    return checkpoint(
        method, mcfg, models, vocab.strings, torch.from_numpy(vocab.vectors), config=asdict(cfg), kept=kept,
        optimizer=opt.state_dict(), rng=rng, threads=torch.get_num_threads(), epoch=epoch, history=history,
        schedule_epochs=schedule_epochs or cfg.epochs,  # what the warm-up and Gumbel schedules span
        skill_usage={int(k): int(v) for k, v in usage.items()},
        **({"final": {k: v for k, v in final.items() if k != "usage"}} if final is not None else {}),
        provenance={"bags": sorted({t.provenance.bag for t in trajs}),
                    "segmentation": method.segmentation if method.initial_segmentation else None,
                    "train_episodes": [list(k) for k in sorted(train_keys)],
                    "val_episodes": [list(k) for k in sorted(val_keys)],
                    "digests": digests or data_digests(trajs, train_keys, val_keys)})


def mean_over_ranks(terms: dict, device) -> dict:
    import torch.distributed as dist

    keys = list(terms)
    # On the training device: NCCL reduces only CUDA tensors.
    t = torch.tensor([terms[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return {k: v / dist.get_world_size() for k, v in zip(keys, t.tolist())}
