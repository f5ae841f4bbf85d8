"""The optimizer and the gradient clipping PPO uses are torch's, to the bit."""

import copy

import pytest
import torch
from torch import nn

from unn.algorithm.optim import Adam, clip_grad_norm_
from unn.nets import mlp


def _params(seed: int) -> list[nn.Parameter]:
    torch.manual_seed(seed)
    return [*mlp(7, (64, 64), 3).parameters(), *mlp(9, (64, 64), 1).parameters(), nn.Parameter(torch.zeros(3))]


def _set_grads(params: list[nn.Parameter], step: int, skip: int | None = None) -> None:
    g = torch.Generator().manual_seed(100 + step)
    for i, p in enumerate(params):
        p.grad = None if i == skip else torch.randn(p.shape, generator=g) * (0.1 + step % 3)


def _same(a: list[nn.Parameter], b: list[nn.Parameter]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_adam_is_torch_adam_bit_for_bit_with_an_annealed_learning_rate(monkeypatch):
    ours, theirs = _params(0), _params(0)
    opt_ours = Adam(ours, lr=3e-4, eps=1e-5)
    opt_theirs = torch.optim.Adam(theirs, lr=3e-4, eps=1e-5, foreach=True)
    torch_steps = []
    torch_step = torch.optim.Adam.step
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a: torch_steps.append(self) or torch_step(self, *a))
    for step in range(60):
        for opt in (opt_ours, opt_theirs):
            opt.param_groups[0]["lr"] = 3e-4 * (1 - step / 60)
        _set_grads(ours, step)
        _set_grads(theirs, step)
        opt_ours.step()
        opt_theirs.step()
        assert _same(ours, theirs), f"parameters differ after step {step + 1}"
    assert torch_steps.count(opt_ours) == 1  # only the first step (which creates the state) is torch's
    for p, q in zip(ours, theirs, strict=True):
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(opt_ours.state[p][key], opt_theirs.state[q][key])


def test_adam_checkpoints_are_interchangeable_with_torchs():
    # Train a few steps with torch's Adam, load its state into ours (and ours into torch's): the
    # runs continue identically.
    a, b = _params(1), _params(1)
    opt_a = torch.optim.Adam(a, lr=1e-3, eps=1e-5, foreach=True)
    for step in range(5):
        _set_grads(a, step)
        opt_a.step()
    with torch.no_grad():
        for p, q in zip(a, b, strict=True):
            q.copy_(p)
    opt_b = Adam(b, lr=1e-3, eps=1e-5)
    opt_b.load_state_dict(copy.deepcopy(opt_a.state_dict()))  # (a state_dict shares its tensors)
    for step in range(5, 15):
        _set_grads(a, step)
        _set_grads(b, step)
        opt_a.step()
        opt_b.step()
    assert _same(a, b)
    back = torch.optim.Adam(_params(2), lr=1e-3, eps=1e-5, foreach=True)
    back.load_state_dict(copy.deepcopy(opt_b.state_dict()))  # and the other way round
    assert back.state_dict()["state"][0]["step"].item() == 15


def test_adam_falls_back_to_torch_where_its_direct_step_does_not_apply():
    # A parameter without a gradient on some step: torch skips it (its step count stays behind).
    ours, theirs = _params(3), _params(3)
    opt_ours = Adam(ours, lr=1e-3)
    opt_theirs = torch.optim.Adam(theirs, lr=1e-3, foreach=True)
    for step in range(6):
        skip = 2 if step in (2, 3) else None
        _set_grads(ours, step, skip)
        _set_grads(theirs, step, skip)
        opt_ours.step()
        opt_theirs.step()
    assert _same(ours, theirs)
    assert opt_ours.state[ours[2]]["step"].item() == 4
    # A closure is torch's business too.
    opt_ours.step(closure=lambda: torch.tensor(0.0))


@pytest.mark.parametrize("scale", [1e-3, 1.0, 100.0])  # no clipping, some, a lot
def test_clip_grad_norm_is_torchs_bit_for_bit(scale):
    ours, theirs = _params(4), _params(4)
    for params in (ours, theirs):
        g = torch.Generator().manual_seed(7)
        for p in params:
            p.grad = torch.randn(p.shape, generator=g) * scale
    norm_ours = clip_grad_norm_(ours, 0.5)
    norm_theirs = torch.nn.utils.clip_grad_norm_(theirs, 0.5)
    assert torch.equal(norm_ours, norm_theirs)
    assert all(torch.equal(p.grad, q.grad) for p, q in zip(ours, theirs, strict=True))
    total = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in ours))
    assert float(total) == pytest.approx(min(float(norm_theirs), 0.5), rel=1e-5)
