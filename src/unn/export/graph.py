"""A run's deployed policy as one ONNX graph: ``unn export RUN --robot ARM --onnx FILE``.

The graph is the deterministic policy that `unn evaluate` runs (the Gaussian's mean): every
robot's input base, the notice and every robot's output base (the paper's eq. 6); for a baseline
run, whose bases pass observations and actions through (`unn.bases.identity`), its network. Its
inputs are the env's observation entries by name (``robot`` and ``task``, or ``robot_0``,
``robot_1`` and ``task``), float32 with a batch dimension; its output ``action`` is the env's
action, float32 in [-1, 1]. The numbers follow the Python pipeline's dtypes: the A bases in
float64, the networks in float32.

Every part is a torch module of ONNX-exportable operations: the networks as they are; the type
A input base through its mirror in `unn.export.torch_bases`; the type B input base as it is (its twist, the
network's own derivative, is the tangent carried through the network layer by layer). A type A
output base has no ONNX form (an SVD per solve and a data-dependent loop: see
`unn.export.torch_bases`), so a notice with one is refused (`check_exportable`), as is one with a
B output base of `B_OUTPUT_VERSION` 2 or 3 or an S one (a learned Jacobian inverted by A's solver); the
baseline and notices with C or D output bases, or B ones of version 1, export. ``torch.onnx.export``
(the torch.export-based exporter, torch's default since 2.9, which needs onnxscript) writes the
graph. Before anything is written, onnxruntime runs the graph on observations of the policy's
own rollouts and its actions must match the Python policy's within ``TOLERANCE``.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase, default_smoothing
from unn.bases.identity import DirectOutput, RawObservation
from unn.bases.interface import episode_memory
from unn.bases.learned import JacobianOutputBase, LearnedInputBase, LearnedOutputBase, RLOutputBase, saturate_tensor
from unn.evaluation import Policy
from unn.experiments.artifacts import load_policy
from unn.experiments.train import TrainConfig
from unn.export.torch_bases import TorchAnalyticalInputBase, smooth
from unn.files import atomic_write
from unn.policy.agents import ModularPolicy, robot_keys
from unn.robots.spec import resolve_arm

TOLERANCE = 1e-5
"""Largest difference allowed between the graph's actions (onnxruntime) and the Python policy's."""
CHECK_OBSERVATIONS = 1000
"""Observations the export is checked on before it is written."""
OPSET = 18


def _require_onnx() -> None:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError:
        raise ValueError('ONNX export needs onnx, onnxruntime and onnxscript: pip install "unn[onnx]"') from None


# ---------------------------------------------------------------------- torch forms of the learned bases
class _LearnedInput(nn.Module):
    """`LearnedInputBase.features` in torch: its twist is already the tangent carried layer by layer
    (`LearnedInputBase.pose_and_rate`), which the exporter traces, unlike ``torch.func.jvp``."""

    def __init__(self, base: LearnedInputBase) -> None:
        super().__init__()
        self.base = base

    def forward(self, robot_obs: torch.Tensor) -> torch.Tensor:
        return self.base(robot_obs).to(torch.float64)


class _LearnedOutput(nn.Module):
    """`LearnedOutputBase.joint_actions`: the instruction saturated (float64), the network (float32),
    then the smoothing with the measured joint speeds (float64)."""

    def __init__(self, base: LearnedOutputBase) -> None:
        super().__init__()
        self.base = base

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        arm = self.base.arm
        instruction = saturate_tensor(instruction.to(torch.float64)).to(torch.float32)
        action = self.base(instruction, robot_obs).to(torch.float64)
        return smooth(arm, action, robot_obs[..., arm.n_joints :].to(torch.float64), default_smoothing(arm))


class _RLOutput(nn.Module):
    """`RLOutputBase.joint_actions`: the Gaussian's mean, clipped."""

    def __init__(self, base: RLOutputBase) -> None:
        super().__init__()
        self.base = base

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        x = self.base.inputs(instruction, robot_obs)
        return torch.clamp(self.base.mean(self.base.norm(x)).to(torch.float64), -1.0, 1.0)


class _RawObservation(nn.Module):
    """`RawObservation.features`: the robot observation as it is."""

    def __init__(self, base: RawObservation) -> None:
        super().__init__()

    def forward(self, robot_obs: torch.Tensor) -> torch.Tensor:
        return robot_obs


class _DirectOutput(nn.Module):
    """`DirectOutput.joint_actions`: the network's output for the joints, clipped."""

    def __init__(self, base: DirectOutput) -> None:
        super().__init__()

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp(instruction, -1.0, 1.0)


INPUT_FORMS: dict[type, type[nn.Module]] = {
    AnalyticalInputBase: TorchAnalyticalInputBase,
    LearnedInputBase: _LearnedInput,
    RawObservation: _RawObservation,
}
"""The torch form of each input base class (the class itself: a changed subclass has none)."""
OUTPUT_FORMS: dict[type, type[nn.Module]] = {
    LearnedOutputBase: _LearnedOutput,
    RLOutputBase: _RLOutput,
    DirectOutput: _DirectOutput,
}
"""The torch form of each output base class; the A output base has none (`A_OUTPUT_REFUSED`)."""


def torch_input_base(base: object) -> nn.Module:
    if type(base) not in INPUT_FORMS:
        raise ValueError(f"no ONNX form for an input base of type {type(base).__name__}")
    return INPUT_FORMS[type(base)](base)


A_OUTPUT_REFUSED = (
    "has no ONNX form: its inverse kinematics takes an SVD per solve and holds joints at full speed one "
    "by one in a loop, and ONNX has neither; the baseline and notices with C or D output bases (or B ones "
    "saved before B_OUTPUT_VERSION 2) export (A input bases do)"
)
"""Why a type A output base is refused (see `unn.export.torch_bases`)."""


JACOBIAN_REFUSED = (
    "inverts its learned Jacobian with the A output base's inverse kinematics, which "
    + A_OUTPUT_REFUSED.removeprefix("has no ONNX form: its inverse kinematics ")
)
"""Why a B output base of version 2 or 3 (and an S one) is refused: its solver is A's."""


STATEFUL_REFUSED = (
    "remembers each world's commands in flight from one step to the next (it compensates an actuation "
    "delay); an ONNX graph of one step is stateless and would act as if the robot had no delay"
)
"""Why a base with an `unn.bases.interface.EpisodeMemory` is refused."""


def check_exportable(policy: ModularPolicy, robots: list[str] | tuple[str, ...]) -> None:
    """Refuse (ValueError) a policy with a part that has no ONNX form, before the export's work."""
    for robot, base in zip(robots, policy.outputs, strict=True):
        if episode_memory(base) is not None:
            raise ValueError(f"the type {base.kind} output base of {robot} {STATEFUL_REFUSED}")
        if type(base) is AnalyticalOutputBase:
            raise ValueError(f"the type A output base of {robot} {A_OUTPUT_REFUSED}")
        if isinstance(base, JacobianOutputBase):
            raise ValueError(f"the type {base.kind} output base of {robot} {JACOBIAN_REFUSED}")
    for input_base in policy.inputs:
        torch_input_base(input_base)
    for base in policy.outputs:
        torch_output_base(base)


def torch_output_base(base: object) -> nn.Module:
    if type(base) is AnalyticalOutputBase:
        raise ValueError(f"a type A output base {A_OUTPUT_REFUSED}")
    if isinstance(base, JacobianOutputBase):
        raise ValueError(f"a type {base.kind} output base {JACOBIAN_REFUSED}")
    if type(base) not in OUTPUT_FORMS:
        raise ValueError(f"no ONNX form for an output base of type {type(base).__name__}")
    return OUTPUT_FORMS[type(base)](base)


# ---------------------------------------------------------------------- the deployed policy
class DeployedPolicy(nn.Module):
    """`ModularPolicy.act` as a module: ``a = B_out(UNN(concat[B_in(s_i), s_t]), s_i)`` per robot.
    Inputs: the robot observations in robot order, then the task observation."""

    def __init__(self, policy: ModularPolicy) -> None:
        super().__init__()
        self.notice = policy.notice
        self.inputs = nn.ModuleList(torch_input_base(b) for b in policy.inputs)
        self.outputs = nn.ModuleList(torch_output_base(b) for b in policy.outputs)

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        robots, task = obs[:-1], obs[-1]
        features = [base(robot) for base, robot in zip(self.inputs, robots, strict=True)]
        # As the Python pipeline: the features (float64 from the A and B bases) beside the float32 task,
        # then float32 for the notice.
        s_prime = torch.cat([*features, task.to(torch.float64)], dim=-1).to(torch.float32)
        instructions = self.notice(s_prime).split(self.notice.output_widths, dim=-1)
        actions = [base(u, robot) for base, u, robot in zip(self.outputs, instructions, robots, strict=True)]
        return torch.cat(actions, dim=-1).to(torch.float32)


def deployed_module(policy: ModularPolicy) -> nn.Module:
    return DeployedPolicy(policy).eval()


# ---------------------------------------------------------------------- ONNX
def to_onnx(module: nn.Module, example: dict[str, np.ndarray], metadata: dict[str, str]) -> bytes:
    """The module as a serialized ONNX model with a dynamic batch size; inputs named as ``example``'s keys."""
    import onnx

    names = list(example)
    args = tuple(torch.as_tensor(example[k]) for k in names)
    batch = torch.export.Dim("batch", min=1)
    quiet = logging.getLogger("torch.onnx._internal.exporter._registration")  # torchvision-not-installed notes
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation and axis-naming chatter
            program = torch.onnx.export(
                module,
                args,
                input_names=names,
                output_names=["action"],
                dynamic_shapes=(tuple({0: batch} for _ in names),),  # forward(*obs): one varargs entry
                opset_version=OPSET,
                dynamo=True,
                verbose=False,
            )
    finally:
        quiet.setLevel(level)
    if program is None:  # only the legacy exporter (dynamo=False) returns none
        raise RuntimeError("torch.onnx.export returned no ONNX program")
    model = program.model_proto
    # set_model_props replaces the exporter's own properties: keep them beside ours.
    onnx.helper.set_model_props(model, {**{p.key: p.value for p in model.metadata_props}, **metadata})
    onnx.checker.check_model(model)
    return model.SerializeToString()


class OnnxPolicy:
    """An exported graph run by onnxruntime, with the ``act(obs)`` of every unn policy."""

    def __init__(self, model: bytes | str | Path) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1  # as torch in unn: the cores are shared
        source = str(model) if isinstance(model, Path) else model
        self.session = ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        feed = {name: np.ascontiguousarray(obs[name], dtype=np.float32) for name in self.inputs}
        return self.session.run(["action"], feed)[0]


def rollout_observations(policy: Policy, config: TrainConfig, count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``count`` observations of the policy's own episodes (every 4th step of 40 envs, restarting
    finished ones), batched as the env returns them."""
    num_envs, every = 40, 4
    vec = gym.make_vec(config.env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **config.env_kwargs())
    obs, _ = vec.reset(seed=seed)
    kept: list[dict[str, np.ndarray]] = []
    step = 0
    while len(kept) * num_envs < count:
        if step % every == 0:
            kept.append(obs)
        obs, *_ = vec.step(policy.act(obs))
        step += 1
    vec.close()
    return {key: np.concatenate([o[key] for o in kept])[:count] for key in kept[0]}


# ---------------------------------------------------------------------- the command
@dataclass(frozen=True)
class ExportResult:
    path: Path
    kind: str
    """notice (with each robot's base types) or baseline."""
    inputs: dict[str, int]
    """Input name -> width."""
    n_actions: int
    max_difference: float
    """Largest |action difference| of onnxruntime vs the Python policy on the check observations."""
    checked: int


def check_robots(run_dir: str | Path, config: TrainConfig, robots: list[str]) -> None:
    """The robots named for the export must be the run's own, in its order."""
    trained_robots = config.env.robots
    if len(robots) != len(trained_robots):
        raise ValueError(f"run {run_dir} drives {len(trained_robots)} robot(s) {list(trained_robots)}; got {robots}")
    for given, trained in zip(robots, trained_robots, strict=True):
        arm, own = resolve_arm(given), resolve_arm(trained)
        if arm.n_joints != own.n_joints:
            raise ValueError(
                f"robot {given} has {arm.n_joints} joints, but run {run_dir}'s policy drives "
                f"{trained} ({own.n_joints} joints)"
            )
        if dataclasses.replace(arm, name=own.name) != own:  # the name is a label: the same arm may be named twice
            raise ValueError(
                f"run {run_dir} was trained on {trained}, not {given} (same joint count, another arm); "
                "move a notice to another arm with `unn transfer`"
            )


def check_output_path(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--onnx {path} is a folder; give a file name")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--onnx {path}: {parent} is a file, not a folder")
            try:  # before the export's work, not after it
                with tempfile.TemporaryFile(dir=parent):
                    pass
            except OSError as e:
                raise ValueError(f"--onnx {path}: cannot write in {parent} ({e.strerror or e})") from None
            break
    return path


def export_run(run_dir: str | Path, robots: list[str], path: str | Path) -> ExportResult:
    """Write run ``run_dir``'s deployed policy for ``robots`` as one ONNX graph at ``path``.

    Everything is checked first (the run, the robots, the output path, then the exported graph
    against the Python policy); a refused export writes nothing.
    """
    _require_onnx()
    path = check_output_path(path)
    policy, config = load_policy(run_dir)
    check_robots(run_dir, config, robots)
    check_exportable(policy, config.env.robots)
    observations = rollout_observations(policy, config, CHECK_OBSERVATIONS)
    keys = robot_keys(observations) + ["task"]
    observations = {k: observations[k] for k in keys}
    kind = "baseline" if config.agent == "baseline" else f"notice ({'/'.join(config.bases.types)} bases)"
    metadata = {
        "unn.env_id": config.env_id,
        "unn.robots": ",".join(config.env.robots),
        "unn.policy": kind,
        "unn.inputs": ",".join(keys),
    }
    model = to_onnx(deployed_module(policy), {k: v[:2] for k, v in observations.items()}, metadata)
    expected = policy.act(observations)
    got = OnnxPolicy(model).act(observations)
    difference = float(np.abs(got.astype(np.float64) - expected).max())
    if not difference <= TOLERANCE:  # also refuses NaN
        raise ValueError(
            f"the exported graph differs from the Python policy by {difference:.3g} (> {TOLERANCE:g}) on "
            f"{CHECK_OBSERVATIONS} observations: nothing written (have the bases changed? see unn.export.torch_bases)"
        )
    try:
        atomic_write(path, model)  # all or nothing: a failed write leaves no file
    except OSError as e:
        raise ValueError(f"--onnx {path}: cannot write it ({e.strerror or e})") from None
    inputs = {k: int(v.shape[1]) for k, v in observations.items()}
    return ExportResult(path, kind, inputs, int(expected.shape[1]), difference, len(expected))
