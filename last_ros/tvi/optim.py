"""AdamW (Loshchilov & Hutter, 2019) on one flat tensor.

torch.optim.AdamW on CPU runs each of its dozen ops once per parameter tensor (138 at the default size):
about 4,300 small ops a step, a seventh of a default-size training step. Here the parameters and their
gradients are views into two buffers, and a step is the same arithmetic on the buffers, element by
element (tests/test_tvi.py holds it equal to torch's AdamW to the bit); gradient clipping is one norm of
the flat gradient. The buffers are made at the first step (or clipping) from the parameters that have a
gradient then (a network the method never runs, as LISA's q heads, stays out and untouched, as torch
leaves a parameter whose gradient is None). State dicts are in torch.optim.AdamW's per-parameter form, so
checkpoints of either resume with the other.
"""

from __future__ import annotations

import torch

ALIGN = 16  # floats: every view starts 64-byte aligned, as a tensor of its own does
# A step goes through the buffers a chunk at a time, every op on one chunk before the next: one pass over a
# buffer per op was memory-bound at the paper's size (32.7 M parameters: 0.8x torch's per-tensor loop,
# whose tensors stay in cache through their ops); 2^18 floats is 1 MiB of each of the five arrays touched.
CHUNK = 2 ** 18


class FlatAdamW:
    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8, weight_decay: float = 1e-2):
        self.params = list(params)
        self.group = {"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": weight_decay}
        self.used: list[int] = []  # indices into params of the flat ones, in order
        self.outside: list[int] = []  # the others: none may have a gradient after the first step
        self.flat = self.grad = None
        self.steps, self.loaded = 0, None  # a state dict given before the first step

    def zero_grad(self) -> None:
        if self.flat is None:  # before the first step the gradients are autograd's own
            for p in self.params:
                p.grad = None
        else:  # accumulated in place into the views from here on (autograd adds into a defined grad)
            self.grad.zero_()

    def _flatten(self) -> None:
        self.used = [i for i, p in enumerate(self.params) if p.grad is not None]
        self.outside = [i for i, p in enumerate(self.params) if p.grad is None]
        if not self.used:
            raise RuntimeError("FlatAdamW.step: no parameter has a gradient")
        sizes = [self.params[i].numel() for i in self.used]
        starts = [0]
        for n in sizes:
            starts.append(starts[-1] + -(-n // ALIGN) * ALIGN)
        first = self.params[self.used[0]]
        self.flat = torch.zeros(starts[-1], dtype=first.dtype, device=first.device)
        self.grad = torch.zeros_like(self.flat)
        self.spans = list(zip(starts, sizes))
        for i, (a, n) in zip(self.used, self.spans):
            p = self.params[i]
            self.flat[a:a + n].copy_(p.detach().reshape(-1))
            self.grad[a:a + n].copy_(p.grad.reshape(-1))
            p.data, p.grad = self.flat[a:a + n].view_as(p), self.grad[a:a + n].view_as(p)
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(self.flat), torch.zeros_like(self.flat)
        if self.loaded is not None:
            self._load_moments(self.loaded)
            self.loaded = None

    @torch.no_grad()
    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """torch.nn.utils.clip_grad_norm_ of the parameters, on the flat gradient: one norm and one scaling
        instead of two ops per tensor (the norm of all gradients at once equals the norm of their norms
        within float rounding; the gaps between views are zeros). Returns the total norm."""
        if self.flat is None:
            self._flatten()
        norm = torch.linalg.vector_norm(self.grad)
        self.grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

    @torch.no_grad()
    def step(self) -> None:
        if self.flat is None:
            self._flatten()
        stray = [i for i in self.outside if self.params[i].grad is not None]
        if stray:  # a parameter that had no gradient at the first step has one now: the flat set is wrong
            raise RuntimeError(f"FlatAdamW.step: parameters {stray} have a gradient now but had none at the first step")
        lr, (beta1, beta2), eps, wd = (self.group[k] for k in ("lr", "betas", "eps", "weight_decay"))
        self.steps += 1
        step_size, bias2_sqrt = (lr / (1 - beta1 ** self.steps)) * -1, (1 - beta2 ** self.steps) ** 0.5
        for a in range(0, self.flat.numel(), CHUNK):
            p, g, m, v = (t[a:a + CHUNK] for t in (self.flat, self.grad, self.exp_avg, self.exp_avg_sq))
            # torch.optim.AdamW's multi-tensor step (decoupled weight decay, no amsgrad), op for op
            p.mul_(1 - lr * wd)
            m.lerp_(g, 1 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            p.addcdiv_(m, v.sqrt().div_(bias2_sqrt).add_(eps), value=step_size)

    def state_dict(self) -> dict:
        if self.flat is None:
            return self.loaded or {"state": {}, "param_groups": [self._group_dict()]}
        step = torch.tensor(float(self.steps))
        state = {i: {"step": step.clone(), "exp_avg": self.exp_avg[a:a + n].view_as(self.params[i]).clone(),
                     "exp_avg_sq": self.exp_avg_sq[a:a + n].view_as(self.params[i]).clone()}
                 for i, (a, n) in zip(self.used, self.spans)}
        return {"state": state, "param_groups": [self._group_dict()]}

    def _group_dict(self) -> dict:
        return {**self.group, "amsgrad": False, "maximize": False, "foreach": True, "capturable": False,
                "differentiable": False, "fused": None, "decoupled_weight_decay": True,
                "params": list(range(len(self.params)))}

    def load_state_dict(self, sd: dict) -> None:
        (group,) = sd["param_groups"]
        if len(group["params"]) != len(self.params):
            raise ValueError(f"optimizer state for {len(group['params'])} parameters, this model has {len(self.params)}")
        self.group = {k: (tuple(group[k]) if k == "betas" else group[k]) for k in self.group}
        steps = {int(s["step"]) for s in sd["state"].values()}
        if len(steps) > 1:
            raise ValueError(f"optimizer state with parameters at different steps ({sorted(steps)})")
        self.steps = steps.pop() if steps else 0
        if self.flat is None:
            self.loaded = sd
        else:
            self._load_moments(sd)

    def _load_moments(self, sd: dict) -> None:
        state = {int(k): v for k, v in sd["state"].items()}
        if state and set(state) != set(self.used):
            raise ValueError(f"optimizer state for parameters {sorted(set(state) ^ set(self.used))} that this run "
                             "does or does not train")
        for i, (a, n) in zip(self.used, self.spans):
            if i in state:
                self.exp_avg[a:a + n].copy_(state[i]["exp_avg"].reshape(-1))
                self.exp_avg_sq[a:a + n].copy_(state[i]["exp_avg_sq"].reshape(-1))
