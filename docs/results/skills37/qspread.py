"""Issue 37, part 3: do the critics of a hierarchical SAC run see a choice worth making? (Issue 17's sixth stop
measured it with a scratch script; this is it, kept.) For each `last-rl` run folder, the learner and replay of
its rl_state.pt are restored as a resume restores them, and over N transitions sampled from the replay:

- the spread of min(Q_1, Q_2)(h_t, .) across the kept skills (max - min), its median and quartiles, beside the
  mean of Q over the skills: how much the critics think the choice of skill matters;
- how often the critics' best skill is pi_psi's most likely one (1 / #kept is chance), and how often it is
  p's (the prior's).

    python docs/results/skills37/qspread.py runs/rl37/MiniBoss/last-s0 runs/rl37/SynthSeq/last-s0 ...

Prints one markdown row per run. Hierarchical runs (--tune heads) only.
"""

import sys
from dataclasses import fields
from pathlib import Path

import torch

from last_ros.agent import Checkpoint
from last_ros.models.checkpoint import read_torch
from last_ros.rl.loop import RLConfig, _policy_and_prior
from last_ros.rl.sac import HighLevelSAC

N = 20_000


def spread(folder: Path) -> dict:
    state = read_torch(folder / "rl_state.pt", "cpu", "RL state")
    names = {f.name for f in fields(RLConfig)}
    cfg = RLConfig(**{k: v for k, v in state["config"].items() if k in names})
    if cfg.method != "hierarchical":
        raise SystemExit(f"{folder}: a {cfg.method} run; only hierarchical runs choose among skills")
    ckpt = Checkpoint(cfg.checkpoint)
    start, kept, prior = _policy_and_prior(cfg, ckpt)
    sac = HighLevelSAC(start, kept, cfg, prior=prior, tune="heads")
    sac.load(state["learner"])
    replay = sac.restore_replay(state["replay"], folder)
    torch.manual_seed(0)
    batch = replay.sample(N, torch.Generator().manual_seed(0), "cpu")
    with torch.no_grad():
        t = sac._terms(batch, critics_grad=False)
        q = torch.min(*t["q"])  # (N, kept)
        gap = q.max(-1).values - q.min(-1).values
        best = q.argmax(-1)
        quart = torch.quantile(gap, torch.tensor([0.25, 0.5, 0.75]))
    return {"run": str(folder), "steps": state["steps"], "kept": len(kept), "n": len(gap),
            "q_mean": q.mean().item(), "gap_q1": quart[0].item(), "gap_median": quart[1].item(),
            "gap_q3": quart[2].item(), "best_is_actor": (best == t["log_k"].argmax(-1)).float().mean().item(),
            "best_is_prior": (best == t["prior_k"].argmax(-1)).float().mean().item()}


def main(folders) -> None:
    print("| run | steps | kept | transitions | mean Q | spread of min Q across skills: median [quartiles] "
          "| critics' best = pi_psi's most likely | = p's |")
    print("|---|---|---|---|---|---|---|---|")
    for f in folders:
        r = spread(Path(f))
        print(f"| {r['run']} | {r['steps']} | {r['kept']} | {r['n']} | {r['q_mean']:.3f} | {r['gap_median']:.4f} "
              f"[{r['gap_q1']:.4f}, {r['gap_q3']:.4f}] | {r['best_is_actor']:.0%} | {r['best_is_prior']:.0%} "
              f"(chance {1 / r['kept']:.0%}) |")


if __name__ == "__main__":
    main(sys.argv[1:])
