"""The notice file (signature, round trip, refusals) and the running statistics it carries."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from unn.files import atomic_torch_save, read_torch_file
from unn.nets import RunningNorm, RunningReturnScale
from unn.policy.notice import Notice, NoticeSignature

CATCHER_OBS = ("ball_x", "ball_y", "ball_vx", "ball_vy", "contact")
SIGNATURE = NoticeSignature("unn/Catcher-v1", 0, 1, CATCHER_OBS)


def trained_looking_notice(signature: NoticeSignature = SIGNATURE, seed: int = 0) -> Notice:
    """A notice whose weights, log-std and statistics are all away from their initial values."""
    generator = torch.Generator().manual_seed(seed)
    notice = Notice(signature)
    with torch.no_grad():
        for p in notice.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=generator))
    notice.norm.update(3.0 * torch.randn(500, signature.n_inputs, generator=generator) + 1.5)
    return notice


# ---------------------------------------------------------------------- signature
def test_signature_sizes_and_differences():
    assert SIGNATURE.n_inputs == 7 + 5 and SIGNATURE.n_outputs == 3
    double = NoticeSignature("unn/DoubleCatcher-v1", 0, 2, tuple(f"t{k}" for k in range(13)))
    assert double.n_inputs == 2 * 7 + 13 and double.n_outputs == 6
    assert SIGNATURE.differences(SIGNATURE) == []
    diff = SIGNATURE.differences(replace(SIGNATURE, task_version=1))
    assert diff == ["task_version: notice has 0, here it is 1"]
    diff = SIGNATURE.differences(replace(SIGNATURE, n_robots=2, task_obs=CATCHER_OBS[:4]))
    assert [d.split(":")[0] for d in diff] == ["n_robots", "task_obs"]
    diff = SIGNATURE.differences(replace(SIGNATURE, instruction_scale=(1.0, 1.0, 1.0)))
    assert diff == ["instruction_scale: notice has (8.0, 8.0, 10.0), here it is (1.0, 1.0, 1.0)"]


# ---------------------------------------------------------------------- files
def test_notice_round_trip_keeps_outputs_and_statistics(tmp_path):
    notice = trained_looking_notice()
    path = notice.save(tmp_path / "notice.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notice.pt"]  # atomic: no temp file left
    loaded = Notice.load(path, expected=SIGNATURE)
    assert loaded.signature == SIGNATURE and loaded.hidden == (64, 64)
    for name in ("mean", "var", "count"):
        assert torch.equal(getattr(loaded.norm, name), getattr(notice.norm, name)), name
    assert float(loaded.norm.count) == pytest.approx(500 + 1e-4)
    assert torch.equal(loaded.log_std, notice.log_std)
    s_prime = 4.0 * torch.randn(256, SIGNATURE.n_inputs, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(loaded(s_prime), notice(s_prime))
    # Saving again over the file is atomic too.
    loaded.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notice.pt"]


def test_notice_with_other_hidden_sizes_round_trips(tmp_path):
    notice = Notice(SIGNATURE, hidden=(16,))
    loaded = Notice.load(notice.save(tmp_path / "small.pt"))
    assert loaded.hidden == (16,)
    x = torch.randn(8, SIGNATURE.n_inputs)
    with torch.no_grad():
        assert torch.equal(loaded(x), notice(x))


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"task_id": "unn/DoubleCatcher-v1"}, "task_id"),
        ({"task_version": 3}, "task_version"),
        ({"n_robots": 2}, "n_robots"),
        ({"task_obs": ("ball_x", "ball_y", "ball_vx", "ball_vy")}, "task_obs"),
    ],
)
def test_loading_into_another_interface_names_the_difference(tmp_path, change, field):
    path = trained_looking_notice().save(tmp_path / "notice.pt")
    with pytest.raises(ValueError, match=rf"does not fit this task/robot: {field}: notice has"):
        Notice.load(path, expected=replace(SIGNATURE, **change))


def test_a_notice_of_the_old_interface_is_refused_by_name(tmp_path):
    """Interface 1 (instructions of +-2 m/s through damped bases) cannot drive the new bases."""
    path = tmp_path / "old.pt"
    notice = Notice(SIGNATURE)
    payload = {"format": "unn-notice/1", "signature": {}, "hidden": [64, 64], "state": notice.state_dict()}
    atomic_torch_save(payload, path)
    with pytest.raises(ValueError, match=r"old interface unn-notice/1 .*reads unn-notice/3: retrain the notice"):
        Notice.load(path)


def test_damaged_or_foreign_files_give_a_clear_error(tmp_path):
    path = trained_looking_notice().save(tmp_path / "notice.pt")
    data = path.read_bytes()
    (tmp_path / "half.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"half.pt is not a readable notice file \(truncated or corrupt\?\)"):
        Notice.load(tmp_path / "half.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x00\xffnot a torch file" * 100)
    with pytest.raises(ValueError, match="not a readable notice file"):
        Notice.load(tmp_path / "garbage.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable notice file"):
        Notice.load(tmp_path / "empty.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other.pt is not a notice file \(format None"):
        Notice.load(tmp_path / "other.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(ValueError, match="tensor.pt is not a notice file"):
        Notice.load(tmp_path / "tensor.pt")
    with pytest.raises(ValueError, match="notice file .*missing.pt does not exist"):
        Notice.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="does not exist"):
        Notice.load(tmp_path)  # a folder is not a notice file
    # The right format and a valid checksum, but weights of another shape.
    payload = read_torch_file(path, "notice")
    payload["hidden"] = [32, 32]
    atomic_torch_save(payload, tmp_path / "shapes.pt")
    with pytest.raises(ValueError, match="shapes.pt is a damaged notice file: Error"):
        Notice.load(tmp_path / "shapes.pt")
    del payload["signature"]
    atomic_torch_save(payload, tmp_path / "nosig.pt")
    with pytest.raises(ValueError, match="nosig.pt is a damaged notice file: 'signature'"):
        Notice.load(tmp_path / "nosig.pt")


# ---------------------------------------------------------------------- statistics
def test_running_norm_on_two_batches_equals_the_concatenation():
    a = torch.tensor([[1.0, -2.0], [3.0, 0.0], [5.0, 2.0]])
    b = torch.tensor([[7.0, 10.0]])
    norm = RunningNorm(2)
    norm.update(a)
    norm.update(b)
    # By hand: column 0 is {1, 3, 5, 7}: mean 4, population variance (9 + 1 + 1 + 9) / 4 = 5;
    # column 1 is {-2, 0, 2, 10}: mean 2.5, variance (20.25 + 6.25 + 0.25 + 56.25) / 4 = 20.75.
    # The prior (mean 0, var 1, count 1e-4) moves these by about 1e-4.
    torch.testing.assert_close(norm.mean, torch.tensor([4.0, 2.5], dtype=torch.float64), rtol=0, atol=1e-3)
    torch.testing.assert_close(norm.var, torch.tensor([5.0, 20.75], dtype=torch.float64), rtol=0, atol=1e-2)
    assert float(norm.count) == pytest.approx(4.0001)
    # Exactly the same as one update on the concatenation.
    whole = RunningNorm(2)
    whole.update(torch.cat([a, b]))
    torch.testing.assert_close(norm.mean, whole.mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(norm.var, whole.var, rtol=1e-12, atol=1e-12)
    # Normalizing: (7 - 4) / sqrt(5) = 1.3416.
    z = norm(torch.tensor([[7.0, 2.5]]))
    torch.testing.assert_close(z, torch.tensor([[3 / np.sqrt(5), 0.0]], dtype=torch.float32), atol=1e-3, rtol=0)


def test_running_norm_of_many_batches_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, (n, 4)) for n in (1, 7, 100, 33)]
    norm = RunningNorm(4)
    for x in batches:
        norm.update(torch.as_tensor(x))
    whole = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), whole.mean(0), atol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), whole.var(0), rtol=1e-4)


def test_running_norm_clips_at_ten():
    norm = RunningNorm(3)  # mean 0, var 1 until updated
    z = norm(torch.tensor([[50.0, -50.0, 9.5]]))
    torch.testing.assert_close(z, torch.tensor([[10.0, -10.0, 9.5]]))
    assert RunningNorm(1, clip=2.0)(torch.tensor([[5.0]])).item() == 2.0


def test_running_return_scale_by_hand():
    scale = RunningReturnScale(num_envs=2, gamma=0.9)
    seen: list[float] = []

    def expected(reward, returns):
        seen.extend(returns)
        return np.asarray(reward) / np.sqrt(np.var(seen))

    # Step 1: discounted returns (1, 3); their variance is 1.
    out = scale(torch.tensor([1.0, 3.0]), torch.tensor([False, False]))
    torch.testing.assert_close(out, torch.tensor([1.0, 3.0]), atol=1e-3, rtol=0)
    assert out.dtype == torch.float32
    seen.extend([1.0, 3.0])
    # Step 2: returns (0.9 * 1 + 2, 0.9 * 3 + 0) = (2.9, 2.7); the variance of {1, 3, 2.9, 2.7} is 0.665.
    out = scale(torch.tensor([2.0, 0.0]), torch.tensor([True, False]))
    np.testing.assert_allclose(out.numpy(), expected([2.0, 0.0], [2.9, 2.7]), rtol=1e-3)
    assert out[0].item() == pytest.approx(2.0 / np.sqrt(0.665), rel=1e-3)
    # Step 3: env 0's episode ended, so its return restarts: (1, 0.9 * 2.7 + 1) = (1, 3.43).
    out = scale(torch.tensor([1.0, 1.0]), torch.tensor([False, False]))
    np.testing.assert_allclose(out.numpy(), expected([1.0, 1.0], [1.0, 3.43]), rtol=1e-3)
    assert out[0].item() == pytest.approx(1.0298, rel=1e-3)
    np.testing.assert_allclose(scale.returns, [1.0, 3.43], rtol=0, atol=1e-12)
