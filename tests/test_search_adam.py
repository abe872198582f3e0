"""The searches' Adam (dcmm.search.adam) against torch.optim.Adam: the same numbers, bit for bit."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from dcmm.search.adam import Adam


@pytest.mark.parametrize("lr,betas,shape", [(0.05, (0.9, 0.999), (4, 32)), (1e-3, (0.5, 0.9), (1, 8, 30))])
def test_same_trajectory_as_torch_adam(lr, betas, shape):
    g = torch.Generator().manual_seed(0)
    start = torch.randn(shape, generator=g)
    mine, ref = start.clone().requires_grad_(True), start.clone().requires_grad_(True)
    a, b = Adam([mine], lr=lr, betas=betas), torch.optim.Adam([ref], lr=lr, betas=betas)
    target = torch.randn(shape, generator=g)
    for k in range(300):
        for x, opt in ((mine, a), (ref, b)):
            opt.zero_grad()
            # a loss whose gradient changes scale over the run (small and large second moments)
            (((x - target) ** 2).sum() * (1 + k % 7) + x.abs().sum() * 1e-3).backward()
            opt.step()
        assert torch.equal(mine, ref), f"differs at step {k + 1}"
    assert not torch.equal(mine, start)  # it moved


def test_a_tensor_without_a_gradient_is_left_alone_and_its_count_waits():
    x, y = torch.ones(3, requires_grad=True), torch.ones(3, requires_grad=True)
    rx, ry = x.detach().clone().requires_grad_(True), y.detach().clone().requires_grad_(True)
    a, b = Adam([x, y], lr=0.1), torch.optim.Adam([rx, ry], lr=0.1)
    for k in range(5):
        for p, q, opt in ((x, y, a), (rx, ry, b)):
            opt.zero_grad()
            (p.sum() if k < 2 else (p.sum() + (q ** 2).sum())).backward()
            opt.step()
    assert torch.equal(x, rx) and torch.equal(y, ry) and a.steps == [5, 3]


def test_the_search_does_not_import_the_compiler():
    """What the class is for: a search in a fresh process never imports torch._dynamo (seconds)."""
    code = ("import sys, numpy as np, torch\n"
            "from dcmm.modelfile import DEFAULT_MODEL, load_model\n"
            "from dcmm.search import Key, method_config, search_keys\n"
            "m = load_model(DEFAULT_MODEL)\n"
            "x = m.net(torch.zeros(1, m.net.latent_dim)).detach().numpy()[0]\n"
            "search_keys(m.net, m.spec, [Key(pose=x[f]) for f in (3, 20)], method_config('precise', gradient_steps=3,"
            " detail_steps=3))\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
