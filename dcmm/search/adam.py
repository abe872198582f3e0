"""Adam for the searches' few small tensors, step for step the arithmetic of ``torch.optim.Adam``.

Why not ``torch.optim.Adam`` itself: its first construction in a process imports ``torch._dynamo``
(its methods are wrapped to disable the compiler), 1.5-3 s on this project's CPUs, which is most of a
``dcmm keypose`` process; and each ``step`` goes through the profiler hooks and parameter-group loops
written for models with thousands of tensors, where the search updates one (B, N) latent or one
detail code about a hundred times. The update below is torch's single-tensor path (the one it takes
for CPU tensors: no foreach, no fused kernel, no weight decay, no amsgrad), with the same in-place
operations in the same order, so results are bit-identical (``tests/test_search_adam.py`` compares
them with ``torch.optim.Adam``). Training keeps ``torch.optim``.
"""
from __future__ import annotations

import torch


class Adam:
    """``torch.optim.Adam(params, lr, betas, eps)`` for a few tensors: ``zero_grad()`` and ``step()``."""

    def __init__(self, params: list[torch.Tensor], lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        self.lr, (self.beta1, self.beta2), self.eps = float(lr), betas, eps
        self.steps = [0] * len(self.params)  # per tensor, as torch counts them (a tensor without a grad waits)
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for i, (p, m, v) in enumerate(zip(self.params, self.exp_avg, self.exp_avg_sq)):
            if p.grad is None:
                continue
            self.steps[i] += 1
            step = float(self.steps[i])  # torch's float32 step count, read back: exact below 2**24
            bias_correction1 = 1 - self.beta1 ** step
            bias_correction2_sqrt = (1 - self.beta2 ** step) ** 0.5
            step_size = self.lr / bias_correction1
            m.lerp_(p.grad, 1 - self.beta1)
            v.mul_(self.beta2).addcmul_(p.grad, p.grad, value=1 - self.beta2)
            p.addcdiv_(m, (v.sqrt() / bias_correction2_sqrt).add_(self.eps), value=-step_size)
