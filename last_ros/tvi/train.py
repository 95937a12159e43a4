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
   rollout of p, segments per trajectory against the initial segmentation's, skills in use;
   a checkpoint (resumable to the same result);
5. at the end (and at each snapshot epoch): prune the skills used less than a
   threshold, list the kept ones.

The loss of a batch is tvi/loss.py, the measurements and pruning tvi/metrics.py, and the bookkeeping
around them (batching, ranks, random state, resume, logs) tvi/runtime.py.
"""

from __future__ import annotations

import math
import time
from collections import Counter, defaultdict
from pathlib import Path

import torch

from ..data import load_trajectories
from ..models import methods as methods_
from ..models.checkpoint import (
    CheckpointError,
    build_models,
    load_checkpoint,
    save_checkpoint,
)
from ..models.transformers import ModelConfig
from ..outputs import hold
from ..progress import Progress
from ..runs import restore_threads, tensorboard, write_csv
from ..segment.store import check_fallbacks
from .config import TrainConfig
from .data import Vocabulary, collate, episodes
from .loss import Objective, gumbel_temperature
from .metrics import current_names, evaluate, prune
from .optim import FlatAdamW
from .runtime import (
    batches,
    checkpoint_state,
    data_digests,
    distributed,
    mean_over_ranks,
    restore_rng,
    resume_mismatch,
    rng_states,
    schedule_span,
    split,
)




def check_unique(trajs) -> None:
    """ValueError naming the level and seed pairs recorded more than once (two sittings of one recording at
    once, or one folder copied into another): each would weigh twice, and could land in training and
    validation both."""
    where = defaultdict(list)
    for t in trajs:
        where[t.provenance.level, t.provenance.seed].append(f"{t.provenance.bag} episode {t.provenance.episode_id}")
    twice = {pair: places for pair, places in where.items() if len(places) > 1}
    if twice:
        shown = "; ".join(f"{lv} seed {seed} ({', '.join(places)})" for (lv, seed), places in sorted(twice.items())[:3])
        raise ValueError(f"{len(twice)} level and seed pair(s) recorded more than once: {shown}"
                         + (f"; and {len(twice) - 3} more" if len(twice) > 3 else "") + "; keep one recording of each")


def train(cfg: TrainConfig, resume: bool = True, log=print, progress: bool = True) -> dict | None:
    """Train; returns the result on rank 0 (None on the other ranks of a DDP run)."""
    cfg.check()
    rank, world, joined = distributed(cfg)
    if rank:
        log, progress = (lambda *_: None), False
    torch.manual_seed(cfg.seed + rank)  # each rank its own Gumbel noise
    method = methods_.get(cfg.method, **({"segmentation": cfg.segmentation} if cfg.segmentation else {}))
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"

    # 1. data: read and checked before --out is made or held, so that a bad bag or a missing segmentation
    # leaves nothing behind
    # Without the initial segmentation (LOVE and its ablation) no stored segmentation is needed.
    trajs = load_trajectories(cfg.bags, segmentation=method.segmentation if method.initial_segmentation else None)
    if method.initial_segmentation:
        check_fallbacks(trajs, method.segmentation)
    trajs.sort(key=lambda t: t.key)
    if cfg.max_episodes:
        trajs = trajs[:cfg.max_episodes]
    if not trajs:
        raise ValueError(f"no complete episodes in {', '.join(map(str, cfg.bags))}")
    check_unique(trajs)
    out.mkdir(parents=True, exist_ok=True)
    if rank == 0:  # the rank that writes holds the folder: a second last-train on it is refused
        held = hold(out, "last-train")  # noqa: F841 (held while this runs)
    texts = {t.goal for t in trajs} | {x for t in trajs for x in (t.g or [])}  # every G and g to embed
    state = load_checkpoint(ckpt_path) if resume and ckpt_path.exists() else None
    train_keys, val_keys = split([t.key for t in trajs], cfg.val_fraction, cfg.seed)
    digests = data_digests(trajs, train_keys, val_keys)  # what is in them: stored, and compared on resume
    if state is not None:
        differs = resume_mismatch(state, cfg, train_keys, val_keys, digests)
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
    # AdamW on the parameters as one flat tensor: torch.optim.AdamW's arithmetic to the bit, in a dozen ops
    # a step instead of a dozen per parameter tensor (tvi/optim.py)
    opt = FlatAdamW(models.parameters(), lr=cfg.lr)
    start_epoch, history = 0, []
    if state is not None:
        models.load_state_dict(state["models"])
        opt.load_state_dict(state["optimizer"])
        restore_rng(state["rng"], rank, world, cfg.device, log)
        restore_threads(state.get("threads"), log)
        start_epoch, history = state["epoch"], [current_names(r) for r in state["history"]]
        log(f"resuming {ckpt_path} after epoch {start_epoch}")
    # what every checkpoint of this run holds besides its epoch's state
    saved = dict(cfg=cfg, method=method, mcfg=mcfg, models=models, opt=opt, vocab=vocab, trajs=trajs, digests=digests,
                 train_keys=train_keys, val_keys=val_keys, schedule_epochs=schedule_span(state, cfg))
    n_params = sum(p.numel() for p in models.parameters())
    log(f"{method.name}: {len(train_eps)} train / {len(val_eps)} validation episodes, "
        f"{sum(map(len, train_eps))} train steps, {n_params / 1e6:.2f} M parameters, K={cfg.K}, "
        f"size {cfg.size}, device {cfg.device}")

    objective = Objective(models, method, cfg)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        # LISA's path leaves q's beta and k heads unused; DDP must be told, or it waits for their gradients.
        objective = DistributedDataParallel(objective, find_unused_parameters=method.skills and not method.variational)
    writer = tensorboard(out) if rank == 0 else None
    span = schedule_span(state, cfg)  # what the warm-up and Gumbel schedules span
    warmup_epochs = math.ceil(cfg.warmup * span)
    rng = state["rng"] if state is not None else rng_states(world, cfg.device)
    for epoch in range(start_epoch, cfg.epochs):
        compress, tau = epoch >= warmup_epochs, gumbel_temperature(cfg, epoch, span)
        plan = batches([len(e) for e in train_eps], cfg.batch_size, cfg.seed * 100003 + epoch)
        if world > 1:  # every rank takes a share of each batch: one smaller than the world would leave some empty
            plan = [idx for idx in plan if len(idx) >= world]
        sums, t0, n_batches = Counter(), time.perf_counter(), len(plan)
        bar = Progress(n_batches, f"epoch {epoch + 1}/{cfg.epochs}", "batch", progress)
        for idx in plan:
            # Each rank takes its share of the same global batch; DDP averages the gradients.
            batch = collate([train_eps[i] for i in idx[rank::world]], table, cfg.device)
            loss, terms = objective(batch, compress, tau)
            if world > 1:
                terms = mean_over_ranks(terms, cfg.device)
            bad = [k for k, v in terms.items() if not math.isfinite(v)]
            if bad:  # every rank sees the same means; the last checkpoint is the last finite epoch's
                raise ValueError(f"epoch {epoch + 1}: {', '.join(f'{k} = {terms[k]}' for k in bad)} (not finite) "
                                 f"at batch {plan.index(idx) + 1} of {n_batches}; training stopped, "
                                 f"{'the last checkpoint kept' if ckpt_path.exists() else 'nothing saved'}")
            opt.zero_grad()
            loss.backward()
            opt.clip_grad_norm_(1.0)
            opt.step()
            sums.update(terms)
            bar.set_postfix({k: f"{v:.3f}" for k, v in terms.items()}, refresh=False)
            bar.update(1)
        bar.close()
        rng = rng_states(world, cfg.device)  # every rank's, so that a resumed run draws what this one would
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
        write_csv(out / "metrics.csv", history)
        if writer is not None:
            # train/: the epoch's mean loss terms; val/: measured on the held-out demonstrations; run/: the rest
            for k, v in row.items():
                if k != "epoch":
                    writer.add_scalar(f"{'train' if k in sums else 'val' if k in metrics else 'run'}/{k}", v, epoch + 1)
            writer.flush()
        save_checkpoint(ckpt_path, checkpoint_state(**saved, rng=rng, epoch=epoch + 1, history=history,
                                                    usage=metrics.get("usage", {})))
        if epoch + 1 in cfg.snapshots and epoch + 1 < cfg.epochs:  # (the last epoch's is written below)
            final, usage, kept = prune(models, train_eps + val_eps, table, method, cfg)
            save_checkpoint(out / f"checkpoint_e{epoch + 1}.pt", checkpoint_state(
                **saved, rng=rng, epoch=epoch + 1, history=history, usage=usage, kept=kept, final=final))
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
        state = checkpoint_state(**saved, rng=rng, epoch=cfg.epochs, history=history, usage=usage, kept=kept,
                                 final=final)
        save_checkpoint(ckpt_path, state)
        if cfg.epochs in cfg.snapshots:
            save_checkpoint(out / f"checkpoint_e{cfg.epochs}.pt", state)
    return {"checkpoint": str(ckpt_path), "history": history, "ran": max(cfg.epochs - start_epoch, 0), "final": final,
            "kept_skills": kept, "usage": usage, "models": models, "method": method, "vocab": vocab, "val_eps": val_eps, "table": table, "K": cfg.K}

