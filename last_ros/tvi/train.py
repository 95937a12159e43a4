"""Step 2: temporal variational inference with the MDL objective, from bags (paper Sec. 4.2-4.5).

The algorithm, top to bottom:

1. read the bags and their stored initial segmentation (beta_bar, g); embed
   every goal and annotation once with the frozen sentence encoder; split
   train/validation by episode;
2. build q (bidirectional), p and pi (causal) for the chosen Method;
3. each step: sample beta, k from q under the constraint (Eq. 4, Gumbel
   straight-through), score pi's actions, the two KL terms to p (Eq. 3) and
   the compression term (MDL, Sec. 4.3; or LOVE's), with lambda = 0 and no
   compression gradient during warm-up;
4. each epoch: validation accuracy of pi under q's skills and under a greedy
   rollout of p, segments per trajectory against the LLM's, skills in use;
   a checkpoint (resumable to the same result);
5. at the end (and at each snapshot epoch): prune the skills used less than a
   threshold, list the kept ones.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..agent.hierarchy import replay_high_level
from ..options import option
from ..models.transformers import ModelConfig
from . import methods as methods_
from .checkpoint import (CHECKPOINT_FORMAT, CheckpointError, build_models, load_checkpoint,  # noqa: F401
                         models_from_checkpoint, save_checkpoint)
from .data import Vocabulary, collate, episodes
from .objective import (decode, kl_beta, kl_k, love_compression, mdl_loss, mdl_prior, policy_nll, sample_skills,
                        switch_probability)


@dataclass
class TrainConfig:
    bags: list[str] = option([], "bag folders, .mcap files or folders of bags")
    out: str = option("runs/train", "output folder: checkpoint, metrics.csv, TensorBoard logs, pictures")
    method: str = option("last", "the method (see --list-methods)")
    segmentation: str = option("", "stored initial segmentation to train from (default: the method's, rules or expert)")
    size: str = option("default", "model size: default, or paper (256/512, 3 layers, 8 heads)", choices=("default", "paper"))
    model: dict = option({}, "ModelConfig overrides on top of the size preset")
    epochs: int = option(20, "passes over the training episodes (paper: 80 or 140)")
    batch_size: int = option(16, "episodes per batch (paper: 16)")
    lr: float = option(3e-4, "AdamW learning rate (paper: 3e-4)")
    kl_weight: float = option(1e-4, "weight of both KL terms of Eq. 3 (paper: 1e-4)")
    lam: float = option(0.1, "lambda, the weight of the compression term (paper: 1, 0.1, 0.01)")
    warmup: float = option(0.25, "fraction of the epochs with lambda = 0 and no compression gradient into q")
    compression: str = option("", "override the method's compression term: mdl (App. E), mdl-prior (code length "
                                "against fitted priors), love", choices=("", "mdl", "mdl-prior", "love"))
    tau: float = option(1.0, "Gumbel-softmax temperature")
    tau_final: float = option(0.0, "anneal the Gumbel temperature geometrically from --tau at the first epoch to "
                                   "this at the last (0: constant)")
    K: int = option(100, "size of the skill library (paper: 100)")
    val_fraction: float = option(0.1, "share of the episodes held out for validation")
    eval_episodes: int = option(64, "validation episodes scored after each epoch")
    prune_threshold: float = option(0.01, "keep the skills that start at least this share of q's segments")
    snapshots: list[int] = option([], "epochs whose pruned model is also kept, as checkpoint_e<N>.pt", item=int)
    seed: int = option(0, "random seed (the train/validation split, initialisation, Gumbel noise)")
    device: str = option("cpu", "cpu, cuda, cuda:1, ...")
    max_episodes: int = option(0, "use only the first N episodes (0: all)")

    def check(self) -> None:
        """ValueError naming the first setting that cannot work (as its command-line flag)."""
        flag = lambda name: {"lam": "--lambda", "K": "--K"}.get(name, "--" + name.replace("_", "-"))  # noqa: E731
        rules = [(n, lambda v: v >= 1, "must be >= 1") for n in ("epochs", "batch_size", "K", "eval_episodes")]
        rules += [(n, lambda v: v >= 0, "must be >= 0") for n in ("max_episodes", "lam", "kl_weight", "tau_final")]
        rules += [(n, lambda v: v > 0, "must be > 0") for n in ("lr", "tau")]
        rules += [(n, lambda v: 0 <= v < 1, "must be in [0, 1)") for n in ("val_fraction", "prune_threshold")]
        rules += [("warmup", lambda v: 0 <= v <= 1, "must be in [0, 1]"),
                  ("snapshots", lambda v: all(1 <= e <= self.epochs for e in v), f"each must be in 1..{self.epochs}")]
        for name, ok, why in rules:
            if not ok(getattr(self, name)):
                raise ValueError(f"{flag(name)} {getattr(self, name)}: {why}")
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise ValueError(f"--out {self.out}: a file, not a folder")


# ----------------------------------------------------------------------------- the loss


LISA_COMMITMENT = 0.25  # the VQ commitment weight


def llm_starts(beta_bar: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T) bool: where the LLM's pieces start (and the first step)."""
    starts = beta_bar.bool().clone()
    starts[:, 0] = True
    return starts & mask


def previous_skill(k: torch.Tensor) -> torch.Tensor:
    """k_t-1 as p's input: (B, T, K+1), the last slot marking 'no skill yet' at t = 1."""
    B, T, K = k.shape
    none = torch.zeros(B, 1, K + 1, device=k.device, dtype=k.dtype)
    none[..., K] = 1
    return torch.cat([none, F.pad(k[:, :-1], (0, 1))], 1)


def gumbel_temperature(cfg: TrainConfig, epoch: int) -> float:
    """The Gumbel-softmax temperature of `epoch` (0-based): --tau, or with --tau-final the geometric
    schedule from --tau to --tau-final (Jang et al., 2017, anneal it so the relaxed samples approach the
    discrete ones as training settles)."""
    if not cfg.tau_final or cfg.epochs == 1:
        return cfg.tau
    return cfg.tau * (cfg.tau_final / cfg.tau) ** (epoch / (cfg.epochs - 1))


def losses(models, batch, method, cfg: TrainConfig, compress: bool, tau: float | None = None) -> tuple[torch.Tensor, dict]:
    """The training loss of one batch, normalised per step, and its terms for the logs; `tau` is this
    epoch's Gumbel temperature (default --tau)."""
    mask, actions = batch["mask"], batch["actions"]
    n = mask.sum().clamp_min(1)
    if not method.skills:  # BC: the same policy network, no skills
        nll = policy_nll(models["pi"](batch), actions, mask)
        return nll / n, {"nll": nll.item() / n.item()}
    beta_bar = batch["beta_bar"]
    if method.variational:
        q_beta, q_k = models["q"](batch)
        beta, k = sample_skills(q_beta, q_k, beta_bar, mask, cfg.tau if tau is None else tau, method.constraint)
        switch_p = switch_probability(q_beta, beta_bar, mask, method.constraint)
    else:  # LISA: the LLM's segments are the skills, each quantised to its nearest skill vector
        beta = llm_starts(beta_bar, mask)
        switch_p = beta.float()
        k, commit = models["q"].quantise_segments(batch, beta)
    k_prev = previous_skill(k)
    p_beta, p_k = models["p"](batch, k_prev)
    nll = policy_nll(models["pi"](batch, k, beta), actions, mask)
    if method.variational:
        klb = kl_beta(q_beta, p_beta, beta_bar, mask, method.constraint)
        klk = kl_k(q_k, p_k, switch_p, mask)
        loss = nll + cfg.kl_weight * (klb + klk)
    else:  # LISA's high-level policy learns the segments' skills and boundaries by cross-entropy
        free = mask.clone()
        free[:, 0] = False
        klb = (F.cross_entropy(p_beta.transpose(1, 2), beta_bar.long(), reduction="none") * free).sum()
        klk = (F.cross_entropy(p_k.transpose(1, 2), k.argmax(-1).detach(), reduction="none") * switch_p).sum()
        loss = nll + klb + klk + LISA_COMMITMENT * commit
    # LISA's p terms are cross-entropies to the LLM's boundaries and the quantised skills, not KLs.
    names = ("kl_beta", "kl_k") if method.variational else ("ce_beta", "ce_k")
    terms = {"nll": nll.item() / n.item(), names[0]: klb.item() / n.item(), names[1]: klk.item() / n.item()}
    compression = cfg.compression or method.compression
    if compression and method.variational:  # (never for LISA, whose q has no distribution to compress)
        with torch.set_grad_enabled(compress and torch.is_grad_enabled()):
            q_probs = q_k.softmax(-1)
            comp = {"mdl": lambda: mdl_loss(q_probs, switch_p, k_prev[..., :-1].detach(), mask),
                    "mdl-prior": lambda: mdl_prior(q_probs, switch_p, mask),
                    "love": lambda: love_compression(q_probs, beta, mask)}[compression]()
        if compress:  # during warm-up lambda = 0 and no compression gradient reaches q
            loss = loss + cfg.lam * comp
        terms[compression] = comp.item() / n.item()
    return loss / n, terms


# ----------------------------------------------------------------------------- evaluation


def q_skills(models, batch, method):
    """q's most likely skills: beta (B, T) long, k (B, T) long (LISA: the LLM's pieces, quantised)."""
    mask = batch["mask"]
    if method.variational:
        return decode(*models["q"](batch), batch["beta_bar"], mask, method.constraint)
    beta = llm_starts(batch["beta_bar"], mask)
    return beta.long(), models["q"].quantise_segments(batch, beta)[0].argmax(-1)


def effective_starts(k: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T) bool: the first step, and every step whose skill differs from the step before."""
    change = torch.ones_like(mask)
    change[:, 1:] = k[:, 1:] != k[:, :-1]
    return change & mask


@torch.no_grad()
def evaluate(models, eps, table, method, cfg: TrainConfig, K: int, rollout: bool = True) -> dict:
    """Action accuracy under q and under a rollout of p, segments per trajectory, skill usage, and how
    often each level of the hierarchy ends a skill: q's beta_t = 1 per step on the demonstrations
    (`switch_q`) against p's in its rollout (`switch_p`), the first step included.

    `rollout=False` skips p (for skill usage over a whole dataset; acc_p is then not measured)."""
    models.eval()
    right_q = right_p = steps = segs = segs_llm = switch_q = switch_p = 0
    usage = Counter()
    for i in range(0, len(eps), 32):
        batch = collate(eps[i:i + 32], table, cfg.device)
        mask, actions = batch["mask"], batch["actions"]
        steps += mask.sum().item()
        if not method.skills:
            hit = (models["pi"](batch).argmax(-1) == actions) & mask
            right_q += hit.sum().item()
            right_p += hit.sum().item()
            continue
        bb = batch["beta_bar"]
        beta, k = q_skills(models, batch, method)
        right_q += ((models["pi"](batch, F.one_hot(k, K).float(), beta).argmax(-1) == actions) & mask).sum().item()
        switch_q += (beta.bool() & mask).sum().item()
        if rollout:
            beta_p, k_p = replay_high_level(models["p"], batch)
            right_p += ((models["pi"](batch, F.one_hot(k_p, K).float(), beta_p).argmax(-1) == actions)
                        & mask).sum().item()
            switch_p += (beta_p.bool() & mask).sum().item()
        # A segment starts where the skill changes: a switch back to the same skill
        # costs no code (its MDL term equals staying) and continues the segment.
        starts = effective_starts(k, mask)
        segs += starts.sum().item()
        segs_llm += llm_starts(bb, mask).sum().item()
        usage.update(k[starts].tolist())
    models.train()
    n = max(len(eps), 1)
    # BC has no skills: acc_q = acc_p = pi's accuracy, and no segments to count.
    out = {"acc_q": right_q / max(steps, 1), "acc_p": right_p / max(steps, 1), "usage": dict(usage)}
    if method.skills:
        out.update(segments=segs / n, segments_llm=segs_llm / n, skills_used=len(usage), switch_q=switch_q / max(steps, 1))
        if rollout:
            out["switch_p"] = switch_p / max(steps, 1)
    return out


# ----------------------------------------------------------------------------- training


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


class Objective(nn.Module):
    """The networks and `losses` as one module, so DistributedDataParallel can wrap a single forward."""

    def __init__(self, models, method, cfg):
        super().__init__()
        self.models, self.method, self.cfg = models, method, cfg

    def forward(self, batch, compress: bool, tau: float):
        return losses(self.models, batch, self.method, self.cfg, compress, tau)


def distributed(cfg: TrainConfig) -> tuple[int, int, bool]:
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


def train(cfg: TrainConfig, resume: bool = True, log=print, progress: bool = True) -> dict | None:
    """Train; returns the result on rank 0 (None on the other ranks of a DDP run)."""
    from ..data import load_trajectories

    cfg.check()
    rank, world, joined = distributed(cfg)
    if rank:
        log, progress = (lambda *_: None), False
    torch.manual_seed(cfg.seed + rank)  # each rank its own Gumbel noise
    method = methods_.get(cfg.method, **({"segmentation": cfg.segmentation} if cfg.segmentation else {}))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"

    # 1. data
    # Without the initial segmentation (LOVE and its ablation) no stored segmentation is needed.
    trajs = load_trajectories(cfg.bags, segmentation=method.segmentation if method.initial_segmentation else None)
    trajs.sort(key=lambda t: t.key)
    if cfg.max_episodes:
        trajs = trajs[:cfg.max_episodes]
    if not trajs:
        raise ValueError(f"no complete episodes in {', '.join(map(str, cfg.bags))}")
    texts = {t.goal for t in trajs} | {x for t in trajs for x in (t.g or [])}  # every G and g to embed
    state = load_checkpoint(ckpt_path) if resume and ckpt_path.exists() else None
    train_keys, val_keys = split([t.key for t in trajs], cfg.val_fraction, cfg.seed)
    if state is not None:
        differs = resume_mismatch(state, cfg, train_keys, val_keys)
        if differs:
            raise CheckpointError(f"{ckpt_path}: made with other settings or data ({'; '.join(differs)}); to keep it, "
                                  "use another --out; to start this one over, --no-resume")
        vocab = Vocabulary(state["vocab"]["strings"], state["vocab"]["vectors"].numpy())
    else:
        vocab = Vocabulary.build(texts)
    table = torch.from_numpy(vocab.vectors).to(cfg.device)
    all_eps = episodes(trajs, vocab, method.initial_segmentation)
    train_eps = [e for e in all_eps if e.key in train_keys]
    val_eps = [e for e in all_eps if e.key in val_keys][:cfg.eval_episodes] or train_eps[:cfg.eval_episodes]
    longest = max(len(e) for e in all_eps)

    # 2. models
    preset = ModelConfig.paper if cfg.size == "paper" else ModelConfig
    # Causal attention spans the longest training episode: training sees every episode whole, and an
    # online step past that length attends to the steps at distances training saw (models/transformers.py).
    mcfg = preset(**{"K": cfg.K, "window": longest, **cfg.model})
    models = build_models(method, mcfg).to(cfg.device)
    opt = torch.optim.AdamW(models.parameters(), lr=cfg.lr)
    start_epoch, history = 0, []
    if state is not None:
        models.load_state_dict(state["models"])
        opt.load_state_dict(state["optimizer"])
        _restore_rng(state["rng"], rank, world, cfg.device, log)
        restore_threads(state.get("threads"), log)
        start_epoch, history = state["epoch"], state["history"]
        log(f"resuming {ckpt_path} after epoch {start_epoch}")
    n_params = sum(p.numel() for p in models.parameters())
    log(f"{method.name}: {len(train_eps)} train / {len(val_eps)} validation episodes, "
        f"{sum(map(len, train_eps))} train steps, {n_params / 1e6:.2f} M parameters, K={cfg.K}, "
        f"size {cfg.size}, device {cfg.device}")

    objective = Objective(models, method, cfg)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        # LISA's path leaves q's beta and k heads unused; DDP must be told, or it waits for their gradients.
        objective = DistributedDataParallel(objective, find_unused_parameters=method.skills and not method.variational)
    writer = _tensorboard(out) if rank == 0 else None
    warmup_epochs = math.ceil(cfg.warmup * cfg.epochs)
    rng = state["rng"] if state is not None else _rng_states(world, cfg.device)
    for epoch in range(start_epoch, cfg.epochs):
        compress, tau = epoch >= warmup_epochs, gumbel_temperature(cfg, epoch)
        plan = batches([len(e) for e in train_eps], cfg.batch_size, cfg.seed * 100003 + epoch)
        if world > 1:  # every rank takes a share of each batch: one smaller than the world would leave some empty
            plan = [idx for idx in plan if len(idx) >= world]
        sums, t0, n_batches = Counter(), time.perf_counter(), len(plan)
        bar = _bar(n_batches, f"epoch {epoch + 1}/{cfg.epochs}", progress)
        for idx in plan:
            # Each rank takes its share of the same global batch; DDP averages the gradients.
            batch = collate([train_eps[i] for i in idx[rank::world]], table, cfg.device)
            loss, terms = objective(batch, compress, tau)
            if world > 1:
                terms = _mean_over_ranks(terms, cfg.device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(models.parameters(), 1.0)
            opt.step()
            sums.update(terms)
            if bar is not None:
                bar.set_postfix({k: f"{v:.3f}" for k, v in terms.items()}, refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
        rng = _rng_states(world, cfg.device)  # every rank's, so that a resumed run draws what this one would
        if rank:
            torch.distributed.barrier()  # rank 0 evaluates and saves
            continue
        metrics = evaluate(models, val_eps, table, method, cfg, cfg.K)
        row = {"epoch": epoch + 1, "seconds": round(time.perf_counter() - t0, 2),
               "lambda": cfg.lam * compress if (cfg.compression or method.compression) else 0.0,
               **({"tau": round(tau, 4)} if cfg.tau_final else {}),
               **{k: round(v / n_batches, 5) for k, v in sums.items()},
               **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items() if k != "usage"}}
        history.append(row)
        log("  ".join(f"{k} {v}" for k, v in row.items()))
        _write_csv(out / "metrics.csv", history)
        if writer is not None:
            for k, v in row.items():
                if k != "epoch":
                    writer.add_scalar(k, v, epoch + 1)
            writer.flush()
        save_checkpoint(ckpt_path, _state(cfg, method, mcfg, models, opt, rng, epoch + 1, history, vocab, trajs,
                                          train_keys, val_keys, metrics.get("usage", {})))
        if epoch + 1 in cfg.snapshots and epoch + 1 < cfg.epochs:  # (the last epoch's is written below)
            final, usage, kept = prune(models, train_eps + val_eps, table, method, cfg)
            save_checkpoint(out / f"checkpoint_e{epoch + 1}.pt", _state(
                cfg, method, mcfg, models, opt, rng, epoch + 1, history, vocab, trajs, train_keys, val_keys, usage,
                kept, final))
        if world > 1:
            torch.distributed.barrier()
    if writer is not None:
        writer.close()
    if joined:
        torch.distributed.destroy_process_group()
    if rank:
        return None

    # 5. prune: keep the skills that start at least `prune_threshold` of the segments
    if state is not None and start_epoch >= cfg.epochs and "final" in state:  # finished before: as it was
        usage, kept = state["skill_usage"], state["kept_skills"]
        final = {**state["final"], "usage": usage} if method.skills else {}
    else:
        final, usage, kept = prune(models, train_eps + val_eps, table, method, cfg)
        state = _state(cfg, method, mcfg, models, opt, rng, cfg.epochs, history, vocab, trajs, train_keys, val_keys,
                       usage, kept, final)
        save_checkpoint(ckpt_path, state)
        if cfg.epochs in cfg.snapshots:
            save_checkpoint(out / f"checkpoint_e{cfg.epochs}.pt", state)
    return {"checkpoint": str(ckpt_path), "history": history, "final": final, "kept_skills": kept, "usage": usage,
            "models": models, "method": method, "vocab": vocab, "val_eps": val_eps, "table": table, "K": cfg.K}


# Settings a run may resume under with other values: where it runs and what it reports, not what it learns
# (and the number of epochs, as long as the epochs done were trained as the new total would train them).
RESUME_FREE = ("bags", "out", "device", "eval_episodes", "snapshots", "epochs")


def resume_mismatch(state: dict, cfg: TrainConfig, train_keys, val_keys) -> list[str]:
    """What differs between a checkpoint's settings and data and this run's (empty: it may resume)."""
    # A setting the checkpoint predates was at its default there.
    saved = {**asdict(TrainConfig()), **state["config"]}
    differs = [f"{k} {saved.get(k)!r} there, {v!r} now" for k, v in asdict(cfg).items()
               if k not in RESUME_FREE and saved.get(k) != v]
    # The warm-up is a share of the epochs: the epochs done must fall on the same side of it.
    before, now = math.ceil(saved["warmup"] * saved["epochs"]), math.ceil(cfg.warmup * cfg.epochs)
    if any((e >= before) != (e >= now) for e in range(state["epoch"])):
        differs.append(f"epochs {saved['epochs']} there, {cfg.epochs} now, and the warm-up would have ended after "
                       f"epoch {now}, not {before}")

    def where(keys):  # episodes by their bag's path below the bags' common folder: moving the data is fine
        keys = [tuple(k) for k in keys]
        root = os.path.commonpath([b for b, _ in keys]) if len(keys) > 1 else ""
        return sorted((os.path.relpath(b, root) if root else Path(b).name, e) for b, e in keys)

    prov = state["provenance"]
    if where(prov["train_episodes"]) != where(train_keys) or where(prov["val_episodes"]) != where(val_keys):
        differs.append(f"data: {len(prov['train_episodes'])} training and {len(prov['val_episodes'])} validation "
                       f"episodes there, {len(train_keys)} and {len(val_keys)} now"
                       + (", not the same ones" if len(prov["train_episodes"]) == len(train_keys) else ""))
    return differs


def prune(models, eps, table, method, cfg: TrainConfig) -> tuple[dict, dict, dict]:
    """(q's statistics over `eps`, skill usage, kept skills): the skills that start at least
    `prune_threshold` of q's segments (Sec. 4.3), most used first."""
    if not method.skills:
        return {}, {}, {}
    final = evaluate(models, eps, table, method, cfg, cfg.K, rollout=False)
    usage = final["usage"]
    total = sum(usage.values()) or 1
    kept = {int(k): n for k, n in sorted(usage.items(), key=lambda kv: -kv[1]) if n / total >= cfg.prune_threshold}
    return final, usage, kept


def _rng_states(world: int, device: str) -> list[dict]:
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


def _restore_rng(states: list[dict], rank: int, world: int, device: str, log) -> None:
    if len(states) != world:  # the draws of another world size cannot be replayed
        log(f"resuming with {world} process(es) a run of {len(states)}: random draws differ from an uninterrupted run")
    mine = states[rank % len(states)]
    if ("cuda" in mine) != str(device).startswith("cuda"):  # the Gumbel noise comes from another generator
        log(f"resuming on {device} a run that began on {'a GPU' if 'cuda' in mine else 'the CPU'}: random draws "
            "differ from an uninterrupted run")
    torch.set_rng_state(mine["cpu"])
    if "cuda" in mine and str(device).startswith("cuda"):
        torch.cuda.set_rng_state(mine["cuda"], device)


def restore_threads(threads: int | None, log) -> None:
    """Run on as many CPU threads as the run began with: a matrix product's sums are split by thread, so
    another count (torchrun sets OMP_NUM_THREADS=1; last-experiment gives each job its share) changes
    the last bits of every weight, and the resumed run would no longer be the uninterrupted one."""
    if threads and threads != torch.get_num_threads():
        log(f"resuming on {threads} CPU thread(s) as the run began, not this environment's "
            f"{torch.get_num_threads()}: results depend on the count")
        torch.set_num_threads(threads)


def _state(cfg, method, mcfg, models, opt, rng, epoch, history, vocab, trajs, train_keys, val_keys, usage, kept=None,
           final=None):
    return {
        "format": CHECKPOINT_FORMAT, "config": asdict(cfg), "method": method.to_dict(), "model_config": mcfg.to_dict(),
        "models": models.state_dict(), "optimizer": opt.state_dict(), "rng": rng, "threads": torch.get_num_threads(),
        "epoch": epoch, "history": history,
        "vocab": {"strings": vocab.strings, "vectors": torch.from_numpy(vocab.vectors)},
        "skill_usage": {int(k): int(v) for k, v in usage.items()},
        "kept_skills": {int(k): int(v) for k, v in (kept or {}).items()},
        **({"final": {k: v for k, v in final.items() if k != "usage"}} if final is not None else {}),
        "provenance": {"bags": sorted({t.provenance.bag for t in trajs}),
                       "segmentation": method.segmentation if method.initial_segmentation else None,
                       "train_episodes": [list(k) for k in sorted(train_keys)],
                       "val_episodes": [list(k) for k in sorted(val_keys)]},
    }


def _mean_over_ranks(terms: dict, device) -> dict:
    import torch.distributed as dist

    keys = list(terms)
    # On the training device: NCCL reduces only CUDA tensors.
    t = torch.tensor([terms[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return {k: v / dist.get_world_size() for k, v in zip(keys, t.tolist())}


def _write_csv(path: Path, history: list[dict]) -> None:
    keys = list(dict.fromkeys(k for row in history for k in row))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(history)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _bar(total, desc, enabled):
    if not enabled:
        return None
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="batch", file=sys.stderr, leave=False)


@torch.no_grad()
def infer_skills(models, eps, table, method, K: int, device=None) -> list[tuple]:
    """Per episode, q's most likely (beta, k) under the constraint, as numpy arrays (on the models' and
    the table's device unless told)."""
    device = device or table.device
    models.eval()
    out = []
    for i in range(0, len(eps), 32):
        chunk = eps[i:i + 32]
        beta, k = q_skills(models, collate(chunk, table, device), method)
        out += [(beta[j, :len(e)].cpu().numpy(), k[j, :len(e)].cpu().numpy()) for j, e in enumerate(chunk)]
    models.train()
    return out
