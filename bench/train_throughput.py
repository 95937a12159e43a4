"""Training throughput of step 2 (LAST), and the share of this machine's matmul peak it reaches.

Method. Real demonstrations (a segmented bag, `--bags`) are batched as the
trainer batches them (length-bucketed, batch 16) and LAST's full training
step (q, p and pi forward, the ELBO, KLs and MDL, backward, gradient clipping, AdamW) is timed
for `--steps` steps after 3 warm-up steps, at the default size and at the
paper's (256/512, 3 layers, 8 heads), three ways from the same initial weights, a step of each in
turn on every batch (so that the machine's drift falls on all alike):
  before   the grid encoder written out (GridEncoder.written_out), the skills held a step at a time
           (objective.held_stepwise), torch's clip_grad_norm_ and torch's AdamW with its per-tensor
           loop (torch's CPU default): training before issue 41;
  table    the grid encoder's table and FlatAdamW (tvi/optim.py): the sixth sitting's changes;
  now      and the skills held in closed form (objective.HeldSkills) and clipped on the flat
           gradient (FlatAdamW.clip_grad_norm_): what last-train runs.
Language vectors are random unit vectors: their content does not change the cost, and it spares
loading the encoder. FLOPs per step are counted by torch's FlopCounterMode on one step of `now`
(matmuls and attention, forward and backward; the written-out encoder does more of them, so GFLOP/s
compares the useful work). The peak is a dense fp32 torch.matmul of 2048x2048 matrices timed in
the same run, before and after the training steps; the fraction is achieved GFLOP/s over the median
peak. Per-step ratios against `before` are medians over the batches. On CPU it also gives the
matmul and attention kernels' share of `now`'s step (the profiler's self time of those ops over one more
pass, against the unprofiled time): what is left when every other op is counted free.

    ./last run python bench/train_throughput.py --bags data/demos [--device cuda] [--json out.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time

import numpy as np
import torch
import torch.nn as nn

from last_ros.data import load_trajectories
from last_ros.models.transformers import ModelConfig
from last_ros.models import methods
from last_ros.tvi.data import Vocabulary, collate, episodes
from last_ros.models.checkpoint import build_models
from last_ros.tvi.loss import losses
from last_ros.tvi.runtime import batches
from last_ros.tvi.config import TrainConfig
from last_ros.tvi.optim import FlatAdamW
from last_ros.tvi import objective


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def matmul_peak(device, n=2048, repeats=5) -> float:
    """GFLOP/s of a dense fp32 n x n matmul, the median of `repeats`."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    a @ b
    sync(device)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(3):
            a @ b
        sync(device)
        rates.append(3 * 2 * n ** 3 / (time.perf_counter() - t) / 1e9)
    return statistics.median(rates)


VARIANTS = ("before", "table", "now")


HELD = objective.HeldSkills


class Stepwise:  # the skills held as before issue 41, in HeldSkills' place
    apply = staticmethod(objective.held_stepwise)


def build(variant, models):
    """The optimizer and grid encoder of one variant, on its own copy of the models."""
    models = copy.deepcopy(models)
    if variant != "before":
        return models, FlatAdamW(models.parameters(), lr=3e-4)
    for net in models.values():  # the grid encoder as it was computed before its table
        net.grid.forward = net.grid.written_out
    return models, torch.optim.AdamW(models.parameters(), lr=3e-4, foreach=False)


def bench_size(size, eps, table, device, steps) -> list[dict]:
    from torch.utils.flop_counter import FlopCounterMode

    method = methods.get("last")
    mcfg = (ModelConfig.paper if size == "paper" else ModelConfig)(window=max(len(e) for e in eps))  # as train() sets it
    built = build_models(method, mcfg).to(device)
    runs = {v: build(v, built) for v in VARIANTS}
    cfg = TrainConfig()
    plan = batches([len(e) for e in eps], cfg.batch_size, seed=0)
    plan = [plan[i % len(plan)] for i in range(steps + 4)]  # a small bag is cycled
    data = [collate([eps[i] for i in idx], table, device) for idx in plan]

    def step(variant, batch) -> float:
        models, opt = runs[variant]
        objective.HeldSkills = HELD if variant == "now" else Stepwise
        sync(device)
        t = time.perf_counter()
        loss, _ = losses(models, batch, method, cfg, compress=True)
        opt.zero_grad()
        loss.backward()
        if variant == "now":
            opt.clip_grad_norm_(1.0)
        else:
            nn.utils.clip_grad_norm_(models.parameters(), 1.0)
        opt.step()
        sync(device)
        return time.perf_counter() - t

    for batch in data[:3]:
        for v in VARIANTS:
            step(v, batch)
    counter = FlopCounterMode(display=False)
    with counter:
        step("now", data[3])
    flops_per_token = counter.get_total_flops() / data[3]["mask"].numel()
    timed = data[4:]
    seconds = {v: [] for v in VARIANTS}
    for i, batch in enumerate(timed):
        for v in VARIANTS[i % 3:] + VARIANTS[:i % 3]:  # each variant first in turn
            seconds[v].append(step(v, batch))
    # On a GPU the profiler's CPU self time of a kernel is its launch: the share is measured on CPU only.
    kernels = None if device.startswith("cuda") else kernel_seconds(lambda: [step("now", batch) for batch in timed])
    real = sum(b["mask"].sum().item() for b in timed)
    padded = sum(b["mask"].numel() for b in timed)
    return [{"size": size, "variant": v, "params_M": sum(p.numel() for p in built.parameters()) / 1e6,
             "steps": len(timed), "seconds": sum(seconds[v]), "timesteps_per_s": real / sum(seconds[v]),
             "padded_per_s": padded / sum(seconds[v]), "gflops": flops_per_token * padded / sum(seconds[v]) / 1e9,
             "vs_before": statistics.median(b / s for b, s in zip(seconds["before"], seconds[v])),
             "kernel_share": kernels and kernels / sum(seconds[v]),
             "ceiling_vs_before": kernels and sum(seconds["before"]) / kernels}
            for v in VARIANTS]


KERNELS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::_scaled_dot_product_flash_attention_for_cpu",
           "aten::_scaled_dot_product_flash_attention_for_cpu_backward")


def kernel_seconds(run) -> float:
    """Seconds of `run` spent in the matmul and attention kernels (the profiler's self time of those ops):
    what a step would take if every other op were free."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in KERNELS) / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bags", default="runs/demo/bags", help="segmented bags (the default training set is best)")
    ap.add_argument("--segmentation", default="rules")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--sizes", default="default,paper")
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.manual_seed(0)
    trajs = load_trajectories(args.bags, segmentation=args.segmentation)
    strings = sorted({t.goal for t in trajs} | {x for t in trajs for x in t.g})
    vectors = np.random.default_rng(0).standard_normal((len(strings), 384)).astype(np.float32)
    vocab = Vocabulary(strings, vectors / np.linalg.norm(vectors, axis=1, keepdims=True))
    eps = episodes(trajs, vocab)
    table = torch.from_numpy(vocab.vectors).to(args.device)
    print(f"training throughput: {len(eps)} episodes from {args.bags}, {sum(map(len, eps))} steps, "
          f"mean length {np.mean([len(e) for e in eps]):.1f}; device {args.device}, "
          f"{torch.get_num_threads()} torch threads")
    peaks = [matmul_peak(args.device)]
    rows = []
    for size in args.sizes.split(","):
        rows += bench_size(size, eps, table, args.device, args.steps)
        peaks.append(matmul_peak(args.device))
    peak = statistics.median(peaks)
    print(f"dense fp32 matmul peak (2048^2, median of {len(peaks)} measurements): {peak:.1f} GFLOP/s")
    print(f"{'size':<8} {'variant':<8} {'params':>8} {'timesteps/s':>12} {'padded/s':>10} {'GFLOP/s':>9} "
          f"{'of peak':>8} {'vs before (median per step)':>28} {'matmul+attention share':>23}")
    for r in rows:
        r["fraction_of_peak"] = r["gflops"] / peak
        print(f"{r['size']:<8} {r['variant']:<8} {r['params_M']:>7.2f}M {r['timesteps_per_s']:>12.0f} "
              f"{r['padded_per_s']:>10.0f} {r['gflops']:>9.1f} {r['fraction_of_peak']:>8.1%} {r['vs_before']:>27.2f}x "
              f"{format(r['kernel_share'], '.1%') if r['variant'] == 'now' and r['kernel_share'] else '':>23}")
    for size in dict.fromkeys(r["size"] for r in rows if r["kernel_share"]):
        r = next(r for r in rows if r["size"] == size)
        print(f"{size}: with every op but the matmuls and attention free, a step would be "
              f"{r['ceiling_vs_before']:.2f}x before's (the ceiling of removing small ops)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"peak_gflops": peak, "peaks": peaks, "rows": rows, "device": args.device}, f, indent=1)


if __name__ == "__main__":
    main()
