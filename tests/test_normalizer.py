import numpy as np
import pytest
import torch

from torchrl_hcg.modules import RunningNormalizer


def test_statistics_match_numpy_over_several_updates():
    torch.manual_seed(0)
    norm = RunningNormalizer(3)
    chunks = [torch.randn(50, 3) * torch.tensor([1.0, 5.0, 0.001]) + torch.tensor([2.0, -1.0, 0.5]) for _ in range(4)]
    for c in chunks:
        norm.update(c)
    x = torch.cat(chunks).numpy().astype(np.float64)
    assert np.allclose(norm.mean.numpy(), x.mean(0), atol=1e-5)
    std = np.sqrt(np.maximum(0.01**2, x.var(0)))  # baselines: std floored at eps
    assert np.allclose(norm.std.numpy(), std, rtol=1e-4)
    assert norm.std[2].item() == pytest.approx(0.01)  # the floor is active for the tiny feature
    assert norm.count.item() == 200


def test_clipping_of_inputs_and_outputs():
    norm = RunningNormalizer(1, clip_range=5.0, clip_input=200.0)
    norm.update(torch.tensor([[1e6], [-1e6]]))  # inputs clipped to ±200 before the statistics
    assert norm.mean.item() == pytest.approx(0.0)
    assert norm.std.item() == pytest.approx(200.0)
    norm2 = RunningNormalizer(1)
    norm2.update(torch.tensor([[0.0], [2.0]]))  # mean 1, std 1
    out = norm2(torch.tensor([[100.0], [-100.0], [3.0]]))
    assert out.squeeze(-1).tolist() == [5.0, -5.0, 2.0]


def test_bad_size():
    with pytest.raises(ValueError, match="size must be positive"):
        RunningNormalizer(0)
    with pytest.raises(ValueError, match="last dim 2"):
        RunningNormalizer(3).update(torch.zeros(4, 2))
