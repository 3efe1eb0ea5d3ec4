"""The transfer study of single signals: within-task ROC-AUC, directions chosen on seen tasks only."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score
from tensordict import TensorDict

from torchrl_tdqc.data import build_dataset, episode_index, split_by_task
from torchrl_tdqc.experiment.signals import (
    TOKEN_SIGNALS,
    EpisodeSignal,
    episode_signal_values,
    signal_transfer_table,
    within_task_auc,
)
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

_CHOSEN = next(s for s in TOKEN_SIGNALS if s.name == "chosen_prob")


def _dataset(num_tasks=10, per_task=16, *, flip_tasks=(), seed=0):
    """``chosen_token_probs`` is 0.8 on successes and 0.2 on failures for the first 3 steps of every episode
    (reversed on ``flip_tasks``), then the opposite; successes end after 3 steps, failures after 5."""
    gen = torch.Generator().manual_seed(seed)
    episodes, labels, task_ids = [], [], []
    for task in range(num_tasks):
        for i in range(per_task):
            success = i % 2 == 0
            length = 3 if success else 5
            high = success != (task in flip_tasks)
            early = torch.full((3, 2), 0.8 if high else 0.2)
            late = torch.full((length - 3, 2), 0.2 if high else 0.8)
            noise = 0.01 * torch.rand(length, 2, generator=gen)
            probs = torch.cat([early, late]) + noise
            episodes.append(TensorDict({"chosen_token_probs": probs, "noise": torch.rand(length, 1, generator=gen)},
                                       [length]))
            labels.append(float(success))
            task_ids.append(task)
    return build_dataset(episodes, labels=labels, task_ids=task_ids)


def test_within_task_auc_is_the_mean_of_sklearns_per_task_auc():
    rng = np.random.default_rng(0)
    value, success = rng.normal(size=60), rng.integers(0, 2, 60)
    task = np.repeat(np.arange(4), 15)
    success[task == 3] = 1  # one outcome only: left out
    expected = np.mean([roc_auc_score(success[task == k], value[task == k]) for k in range(3)])
    assert within_task_auc(value, success, task, [0, 1, 2, 3]) == pytest.approx(100 * expected)
    assert np.isnan(within_task_auc(value, success, task, [3]))
    assert within_task_auc(np.zeros(60), success, task, [0]) == 50.0


def test_the_window_is_each_tasks_shortest_episode():
    td = _dataset()
    values = episode_signal_values(td, [_CHOSEN])["chosen_prob"]
    success = episode_index(td).success.reshape(-1).numpy()
    # only the first 3 steps (the successes' length) are read: 0.8 on successes, 0.2 on failures
    assert np.allclose(values[success == 1], 0.8, atol=0.011) and np.allclose(values[success == 0], 0.2, atol=0.011)
    # five steps read the failures' late 0.8s too
    whole = episode_signal_values(td, [_CHOSEN], window=5)["chosen_prob"]
    assert np.allclose(whole[success == 0], (3 * 0.2 + 2 * 0.8) / 5, atol=0.011)


def test_directions_come_from_the_seen_tasks_and_unseen_labels_choose_nothing():
    split = {"unseen_fraction": 0.3}
    unseen_1 = split_by_task(_dataset(), 1, **split).unseen_tasks
    seen_0 = split_by_task(_dataset(), 0, **split).seen_tasks
    # the signal runs the other way on seed 1's unseen tasks only: most of seed 0's seen tasks still say
    # "higher means success", and that direction must be the one scored on seed 1's unseen tasks
    td = _dataset(flip_tasks=unseen_1)
    noise = EpisodeSignal("noise", "pure noise", ("noise",), lambda s: float(s["noise"].mean()), "tokens")
    rows = {r["signal"]: r for r in signal_transfer_table(td, [_CHOSEN, noise], tuning_seeds=[0], eval_seeds=[1],
                                                           split=split)}
    flipped_seen = [t for t in seen_0 if t in unseen_1]
    assert len(flipped_seen) < len(seen_0) / 2
    chosen = rows["chosen_prob"]
    assert chosen["direction"] == 1
    # on seed 1's unseen tasks the signal runs the other way: the table reports it, it does not re-orient it
    assert chosen["unseen_auc_by_seed"][1] == pytest.approx(0.0)
    assert chosen["unseen_auc"] == [pytest.approx(0.0), 0.0, 1]
    assert 20 < rows["noise"]["unseen_auc"][0] < 80
    # over all tasks: the flipped ones run against the chosen direction, the others with it
    per_task = chosen["per_task_auc"]
    assert sorted(per_task) == list(range(10))
    assert all(per_task[t] == pytest.approx(0.0 if t in unseen_1 else 100.0) for t in range(10))
    assert chosen["tasks_agreeing"] == [10 - len(unseen_1), 10]


def test_a_signal_that_carries_scores_100_on_every_seed():
    rows = signal_transfer_table(_dataset(), [_CHOSEN], tuning_seeds=[0], eval_seeds=[1, 2, 3])
    assert rows[0]["direction"] == 1 and rows[0]["seen_auc"] == pytest.approx(100.0)
    assert rows[0]["unseen_auc"] == [pytest.approx(100.0), pytest.approx(0.0), 3]


def test_bad_requests_are_named_before_any_work():
    td = _dataset()
    with pytest.raises(ValueError, match=r"seeds \[1\] are both"):
        signal_transfer_table(td, [_CHOSEN], tuning_seeds=[1], eval_seeds=[1])
    with pytest.raises(ValueError, match="must both be non-empty"):
        signal_transfer_table(td, [_CHOSEN], tuning_seeds=[], eval_seeds=[1])
    entropy = next(s for s in TOKEN_SIGNALS if s.name == "entropy")
    with pytest.raises(KeyError, match="'entropy' reads 'token_entropy', which the dataset does not have"):
        episode_signal_values(td, [entropy])
    with pytest.raises(ValueError, match="window=0"):
        episode_signal_values(td, [_CHOSEN], window=0)


def test_metaworld_state_signals_read_the_observation_layout():
    from envs.signals import STATE_SIGNALS

    obs = torch.zeros(4, 39)
    obs[:, 36:39] = torch.tensor([0.0, 1.0, 0.0])      # the goal
    obs[0, 4:7] = torch.tensor([0.0, 0.0, 0.0])        # the object starts 1 from the goal
    obs[-1, 4:7] = torch.tensor([0.0, 0.75, 0.0])      # and ends 0.25 from it
    obs[-1, 0:3] = torch.tensor([0.0, 0.75, 0.5])      # the hand ends 0.5 above the object
    td = build_dataset([TensorDict({"observation": obs}, [4])] * 2, labels=[1.0, 0.0], task_ids=[0, 0])
    values = episode_signal_values(td, STATE_SIGNALS)
    assert values["object_progress"][0] == pytest.approx(0.75)
    assert values["object_travel"][0] == pytest.approx(0.75)
    assert values["object_goal_distance"][0] == pytest.approx(0.25)
    assert values["hand_object_distance"][0] == pytest.approx(0.5)
    assert values["hand_travel"][0] == pytest.approx(float(np.hypot(0.75, 0.5)))
    other = build_dataset([TensorDict({"observation": torch.zeros(3, 4)}, [3])] * 2, labels=[1.0, 0.0],
                          task_ids=[0, 0])
    with pytest.raises(KeyError, match=r"per-step shape \(39,\); the dataset's is \(4,\)"):
        episode_signal_values(other, STATE_SIGNALS[:1])


def _compose(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir

    from trainer_scripts import TRAINERS

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose("transfer_signals_ci", overrides=[f"run_dir={tmp_path / 'run'}", "dataset.num_episodes=160",
                                                         *overrides])


def test_the_trainer_writes_the_table_and_skips_signals_without_inputs(tmp_path, monkeypatch, capsys):
    from trainer_scripts import load_trainer

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "cache"))
    out = load_trainer("transfer_signals").run(_compose(tmp_path))
    names = [row["signal"] for row in out["signals"]]
    assert "chosen_prob" in names and "object_progress" not in names  # the synthetic task has no MetaWorld state
    assert "skipping object_progress" in capsys.readouterr().out
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    assert [row["signal"] for row in saved["signals"]] == names
    assert all(set(row["unseen_auc_by_seed"]) == {"1", "2"} for row in saved["signals"])
    assert (tmp_path / "run" / "transfer_signals.md").read_text().count("\n") == 2 + len(names)


@pytest.mark.parametrize("override, says", [
    ("signals.names=[chosen_prob,nope]", r"unknown signal\(s\) \['nope'\]"),
    ("signals.window=-3", "signals.window=-3"),
    ("seeds.tuning=[1]", "overlap|both"),
])
def test_the_trainer_refuses_a_bad_config_before_any_data(tmp_path, monkeypatch, override, says):
    from trainer_scripts import load_trainer

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "cache"))
    with pytest.raises(ValueError, match=says):
        load_trainer("transfer_signals").run(_compose(tmp_path, override))
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run").exists()
