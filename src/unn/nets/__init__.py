"""Network building blocks shared by the bases and the policies: orthogonally initialized MLPs and
running statistics. Below both `unn.bases` and `unn.policy`; imports nothing from unn."""

from unn.nets.networks import NetworkConfig, layer, mlp
from unn.nets.normalization import RunningNorm, RunningReturnScale

__all__ = ["NetworkConfig", "RunningNorm", "RunningReturnScale", "layer", "mlp"]
