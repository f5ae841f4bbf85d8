"""Network building blocks shared by the bases and the policies: orthogonally initialized MLPs, running
statistics and the network that carries a Gaussian. Below both `unn.bases` and `unn.policy`; imports
nothing from unn."""

from unn.nets.networks import GaussianNet, NetworkConfig, layer, mlp
from unn.nets.normalization import RunningNorm, RunningReturnScale

__all__ = ["GaussianNet", "NetworkConfig", "RunningNorm", "RunningReturnScale", "layer", "mlp"]
