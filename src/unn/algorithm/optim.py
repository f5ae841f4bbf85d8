"""torch's Adam and gradient-norm clipping, the same arithmetic with less bookkeeping per step.

A PPO minibatch step on networks of a few thousand parameters spends much of its optimizer time
in generic layers around the arithmetic: per-parameter state look-ups and checks, grouping the
tensors by device and dtype, per-tensor bias corrections, dispatch to the functional API. Both
functions here run torch's own multi-tensor (``_foreach``) operations in torch's order on
torch's state, so the results are identical to the bit (tested against
``torch.optim.Adam(foreach=True)`` and ``torch.nn.utils.clip_grad_norm_``) and optimizer
checkpoints are interchangeable with torch's. (torch still wraps `Adam.step` in its own
hook-and-profiler layer, so step hooks fire as usual.) Measured: 5.5 ms of a 133 ms PPO
iteration of ``benchmarks/train_speed.py``, in one process against torch's.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

_ONE = torch.tensor(1.0)


class Adam(torch.optim.Adam):
    """``torch.optim.Adam(params, lr, eps=eps, foreach=True)`` with a direct `step`.

    The direct step covers plain Adam on one parameter group whose every parameter has a
    gradient and a state (everything PPO does here after the first step); anything else
    (the first step, AMSGrad, weight decay, maximize, capturable or differentiable modes, a
    tensor learning rate, several groups, a closure, a missing gradient) is torch's own step.
    """

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, eps: float = 1e-8) -> None:
        super().__init__(params, lr=lr, eps=eps, foreach=True)

    @torch.no_grad()
    def step(self, closure=None):  # noqa: ANN001, ANN201  (torch's signature)
        group = self.param_groups[0]
        params = group["params"]
        if closure is not None or len(self.param_groups) != 1 or not _plain(group):
            return super().step(closure)
        states = [self.state.get(p) for p in params]
        if any(not state or p.grad is None for p, state in zip(params, states, strict=True)):
            return super().step()
        grads = [p.grad for p in params]
        exp_avgs = [state["exp_avg"] for state in states]
        exp_avg_sqs = [state["exp_avg_sq"] for state in states]
        steps = [state["step"] for state in states]
        beta1, beta2 = group["betas"]
        # torch.optim.adam._multi_tensor_adam, the branch for CPU steps and scalar hyperparameters.
        torch._foreach_add_(steps, _ONE, alpha=1.0)
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - beta2)
        counts = [step.item() for step in steps]
        step_sizes = [(group["lr"] / (1 - beta1**k)) * -1 for k in counts]
        denominators = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denominators, [(1 - beta2**k) ** 0.5 for k in counts])
        torch._foreach_add_(denominators, group["eps"])
        torch._foreach_addcdiv_(params, exp_avgs, denominators, step_sizes)
        return None


def _plain(group: dict) -> bool:
    """Whether a parameter group asks for nothing but Adam with float hyperparameters on CPU."""
    return (
        group["foreach"]
        and not (group["amsgrad"] or group["maximize"] or group["capturable"] or group["differentiable"])
        and not group["fused"]
        and group["weight_decay"] == 0
        and all(isinstance(group[k], float) for k in ("lr", "eps"))
        and all(isinstance(beta, float) for beta in group["betas"])
        and all(p.device.type == "cpu" and p.dtype == torch.float32 for p in group["params"])
    )


@torch.no_grad()
def clip_grad_norm_(params: list[torch.nn.Parameter], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_(params, max_norm)`` for float32 CPU gradients: scales
    them in place so that their global L2 norm is at most ``max_norm``; returns that norm."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads or any(g.device.type != "cpu" or g.dtype != torch.float32 for g in grads):
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(float(max_norm) / (total + 1e-6), max=1.0))
    return total
