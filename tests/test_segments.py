"""The one episode-segmentation rule: flat step sequences and [..., T] batches."""
from __future__ import annotations

import torch

from torchrl_tdqc._segments import id_changes, segment_bounds, segment_mean


def test_segment_bounds_of_id_changes_are_the_runs_of_unique_consecutive():
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 4, (200,), generator=gen)  # repeated ids in separate runs too
    first, length = segment_bounds(id_changes(ids))
    values, counts = torch.unique_consecutive(ids, return_counts=True)
    assert torch.equal(length, counts)
    assert torch.equal(ids[first], values)
    assert torch.equal(first, torch.cumsum(counts, 0) - counts)


def test_segment_bounds_from_is_init_start_at_row_zero_even_without_a_flag_there():
    is_init = torch.tensor([[False], [True], [False], [False], [True]])
    first, length = segment_bounds(is_init)
    assert first.tolist() == [0, 1, 4] and length.tolist() == [1, 3, 1]
    empty_first, empty_length = segment_bounds(torch.zeros(0, dtype=torch.bool))
    assert empty_first.numel() == 0 and empty_length.numel() == 0


def test_segment_mean_restarts_at_is_init_like_a_loop():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(3, 12, generator=gen, dtype=torch.float64)
    is_init = torch.rand(3, 12, generator=gen) < 0.25
    expected = torch.empty_like(x)
    for row in range(3):
        start = 0
        for t in range(12):
            start = t if is_init[row, t] else start
            expected[row, t] = x[row, start : t + 1].mean()
    torch.testing.assert_close(segment_mean(x, is_init), expected)


def test_episodes_from_rollout_drops_unfinished_and_interleaved_trajectories():
    from tensordict import TensorDict

    from torchrl_tdqc.data import episodes_from_rollout

    # trajectory 1 is interleaved with 2 (two runs), 3 ends without done
    traj = torch.tensor([0, 0, 1, 1, 2, 2, 1, 3, 3])
    done = torch.tensor([0, 1, 0, 0, 0, 1, 1, 0, 0], dtype=torch.bool).unsqueeze(-1)
    rollout = TensorDict({("collector", "traj_ids"): traj, ("next", "done"): done, "row": torch.arange(9)}, [9])
    kept = [ep["row"].tolist() for ep in episodes_from_rollout(rollout)]
    assert kept == [[0, 1], [4, 5]]
