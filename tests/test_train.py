"""train()'s hook for Python users: a callback after every iteration, evaluations every k steps, early stops."""

from __future__ import annotations

import csv
import json
import math
import time

import pytest
import torch

from unn.algorithm.ppo import PPOConfig
from unn.evaluation import evaluate
from unn.experiments.train import EVAL_KEYS, EnvConfig, TrainConfig, train
from unn.policy.agents import ModularPolicy

# 8 envs x 32 steps: 256 env steps per iteration, 8 iterations.
TINY = {"total_steps": 2048, "eval_presets": 3, "env": EnvConfig(num_envs=8), "ppo": PPOConfig(num_steps=32)}


def metrics_rows(run) -> list[dict[str, float]]:
    with (run / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def notice_state(run) -> dict[str, torch.Tensor]:
    return torch.load(run / "notice.pt", weights_only=True)["state"]


def test_evaluations_every_k_steps_reach_the_callback_and_leave_training_unchanged(tmp_path):
    seen: list[tuple[int, dict[str, float]]] = []
    agents = []

    def callback(step: int, agent, metrics: dict[str, float]) -> bool:
        seen.append((step, dict(metrics)))
        agents.append(agent)
        return False

    config = TrainConfig(eval_every=512, **TINY)
    result = train(config, tmp_path / "with", callback=callback)
    assert [s for s, _ in seen] == [256 * k for k in range(1, 9)]
    assert isinstance(agents[0], ModularPolicy) and all(a is agents[0] for a in agents)
    evaluated = [s for s, m in seen if not math.isnan(m["eval_successes"])]
    assert evaluated == [512, 1024, 1536]  # the budget's end is the final evaluation's, not evaluated twice
    for _, metrics in seen:
        assert set(EVAL_KEYS) <= set(metrics) and metrics["step"] == _
        if not math.isnan(metrics["eval_successes"]):
            assert 0 <= metrics["eval_successes"] <= 3
            assert metrics["eval_success_rate"] == metrics["eval_successes"] / 3
    # metrics.csv holds the same rows, evaluations included.
    rows = metrics_rows(tmp_path / "with")
    assert [r["step"] for r in rows] == [256.0 * k for k in range(1, 9)]
    assert [r["eval_mean_return"] for r in rows][1] == seen[1][1]["eval_mean_return"]
    assert not result.stopped_early and result.global_step == 2048

    # Evaluating the deterministic policy does not touch training's random streams: same weights,
    # same metrics as a run without evaluations.
    plain = train(TrainConfig(**TINY), tmp_path / "without")
    for key, value in notice_state(tmp_path / "without").items():
        assert torch.equal(value, notice_state(tmp_path / "with")[key]), key
    assert [r["policy_loss"] for r in metrics_rows(tmp_path / "without")] == [r["policy_loss"] for r in rows]
    assert plain.eval == {**result.eval, "train_seconds": plain.eval["train_seconds"]}
    assert "eval_successes" not in metrics_rows(tmp_path / "without")[0]  # no evaluation columns unless asked


def test_the_last_intermediate_evaluation_is_the_agent_evaluated_then(tmp_path):
    scores = {}

    def callback(step: int, agent, metrics: dict[str, float]) -> bool:
        if not math.isnan(metrics["eval_successes"]):
            again = evaluate(TINY_CONFIG.env_id, agent, 3, num_envs=8, **TINY_CONFIG.env_kwargs()).summary()
            scores[step] = (metrics["eval_mean_return"], again["mean_return"])
        return False

    TINY_CONFIG = TrainConfig(eval_every=1024, **TINY)
    train(TINY_CONFIG, tmp_path / "run", callback=callback)
    assert list(scores) == [1024]
    assert scores[1024][0] == scores[1024][1]


def test_a_callback_stops_training_early_and_the_run_is_finished_there(tmp_path):
    def stop_at_768(step: int, agent, metrics: dict[str, float]) -> bool:
        return step >= 768

    run = tmp_path / "run"
    result = train(TrainConfig(**TINY), run, callback=stop_at_768)
    assert result.stopped_early and result.global_step == 768
    assert json.loads((run / "train.json").read_text())["stopped_early"] is True
    assert [r["step"] for r in metrics_rows(run)] == [256.0, 512.0, 768.0]
    assert result.eval["episodes"] == 3 and result.eval["train_steps"] == 768
    assert (run / "notice.pt").is_file() and (run / "bases_0.pt").is_file()
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    assert checkpoint["ppo"]["global_step"] == 768  # saved where it stopped


def test_the_callbacks_own_time_is_not_the_trainings(tmp_path):
    """A study's judging runs in the callback: the run's seconds, its rows' and its checkpoint's leave it out."""

    def slow(step: int, agent, metrics: dict[str, float]) -> bool:
        time.sleep(2.0)  # 2 calls: 4 s, far more than the 2 iterations' own training
        return step >= 512

    run = tmp_path / "run"
    result = train(TrainConfig(eval_every=256, **TINY), run, callback=slow)
    assert result.global_step == 512
    assert result.seconds < 2.0, result.seconds
    assert json.loads((run / "train.json").read_text())["seconds"] == result.seconds == result.eval["train_seconds"]
    assert metrics_rows(run)[1]["seconds"] < 2.0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["seconds"] < 2.0


def test_a_callback_that_raises_leaves_a_resumable_run(tmp_path):
    def abort(step: int, agent, metrics: dict[str, float]) -> bool:
        if step == 1024:
            raise RuntimeError("stop here")
        return False

    run = tmp_path / "run"
    config = TrainConfig(checkpoint_every=2, **TINY)
    with pytest.raises(RuntimeError, match="stop here"):
        train(config, run, callback=abort)
    assert not (run / "train.json").exists()
    result = train(config, run, resume=True)
    assert result.global_step == 2048 and [r["step"] for r in metrics_rows(run)] == [256.0 * k for k in range(1, 9)]


def test_eval_every_needs_presets():
    with pytest.raises(ValueError, match="eval_every needs eval_presets >= 1"):
        TrainConfig(eval_every=100, eval_presets=0)


PRETRAINED = "pretrained/catcher_arm3_A_s0.pt"  # succeeds on presets 0 .. 2 from its first evaluation


def test_stop_successes_ends_the_run_at_the_first_evaluation_that_meets_it(tmp_path):
    config = TrainConfig(notice_path=PRETRAINED, eval_every=512, stop_successes=2, **TINY)
    run = tmp_path / "run"
    result = train(config, run)
    rows = metrics_rows(run)
    assert result.stopped_early and result.global_step == 512
    assert [r["step"] for r in rows] == [256.0, 512.0]
    assert math.isnan(rows[0]["eval_successes"]) and rows[1]["eval_successes"] >= 2
    assert json.loads((run / "train.json").read_text())["stopped_early"] is True
    assert torch.load(run / "checkpoint.pt", weights_only=True)["ppo"]["global_step"] == 512

    # Killed after its stop's checkpoint, before its end files: the resumed run stops where it was.
    for name in ("train.json", "eval.json", "notice.pt"):
        (run / name).unlink()
    again = train(config, run, resume=True)
    assert again.stopped_early and again.global_step == 512 and len(metrics_rows(run)) == 2


def test_stop_successes_out_of_reach_trains_the_whole_budget(tmp_path):
    result = train(TrainConfig(eval_every=512, stop_successes=1, **TINY), tmp_path / "run")  # a new notice
    evaluated = [r["eval_successes"] for r in metrics_rows(tmp_path / "run") if not math.isnan(r["eval_successes"])]
    assert evaluated == [0.0, 0.0, 0.0]  # at 512, 1024 and 1536 (2048 is the final evaluation's)
    assert not result.stopped_early and result.global_step == 2048


def test_stop_successes_needs_evaluations_during_training_and_fits_the_presets():
    with pytest.raises(ValueError, match="stop_successes is judged by the evaluations during training"):
        TrainConfig(stop_successes=2, eval_presets=3)
    with pytest.raises(ValueError, match=r"stop_successes must be in 0 .. 3 \(the presets\), got 4"):
        TrainConfig(stop_successes=4, eval_every=256, eval_presets=3)
