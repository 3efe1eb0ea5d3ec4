"""The trajectory contract: building, validation, storage, padding and splits."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict

from torchrl_tdqc.data import (
    build_dataset,
    episode_index,
    episode_replay_buffer,
    episodes_from_rollout,
    keep_failed_fraction,
    load_dataset,
    save_dataset,
    split_by_task,
    to_padded_episodes,
    validate_trajectories,
)

LENGTHS = (5, 3, 7, 2, 4, 6, 3, 5)


def make_episodes(lengths=LENGTHS, num_tasks=4, seed=0):
    generator = torch.Generator().manual_seed(seed)
    episodes = []
    for i, length in enumerate(lengths):
        episodes.append(
            TensorDict(
                {
                    "features": torch.randn(length, 3, generator=generator),
                    "token_probs": torch.rand(length, 4, 10, generator=generator),
                    "task_id": torch.full((length,), i % num_tasks),
                    ("next", "success"): torch.zeros(length, 1),
                },
                [length],
            )
        )
        episodes[-1]["next", "success"][-1] = float(i % 3 == 0)
    return episodes


@pytest.fixture
def dataset():
    return build_dataset(make_episodes())


class TestBuild:
    def test_contract_entries(self, dataset):
        index = validate_trajectories(dataset)
        assert index.length.tolist() == list(LENGTHS)
        assert index.success.tolist() == [float(i % 3 == 0) for i in range(len(LENGTHS))]
        first = dataset[: LENGTHS[0]]
        assert first["step_count"].tolist() == list(range(LENGTHS[0]))
        assert first["is_init"].squeeze(-1).tolist() == [True] + [False] * (LENGTHS[0] - 1)
        assert first["next", "reward"].squeeze(-1).tolist() == [0, 0, 0, 0, 1]
        assert first["next", "done"].squeeze(-1).tolist() == [False] * 4 + [True]
        assert not dataset["next", "truncated"].any()
        # signals ride along untouched
        torch.testing.assert_close(first["features"], make_episodes()[0]["features"])

    def test_labels_and_task_ids_arguments(self):
        td = build_dataset(make_episodes(), labels=[1] * len(LENGTHS), task_ids=[7] * len(LENGTHS))
        assert (td["success"] == 1).all() and (td["task_id"] == 7).all()

    def test_from_collector_output_keeps_complete_episodes(self):
        episodes = make_episodes()
        flat = torch.cat([ep.exclude("next") for ep in episodes], 0)
        flat["collector", "traj_ids"] = torch.repeat_interleave(
            torch.arange(len(LENGTHS)), torch.tensor(LENGTHS)
        )
        done = torch.zeros(flat.shape[0], 1, dtype=torch.bool)
        ends = torch.cumsum(torch.tensor(LENGTHS), 0) - 1
        done[ends[:-1]] = True  # the last trajectory is cut off mid-episode
        flat["next", "done"] = done
        flat["next", "success"] = torch.cat([ep["next", "success"] for ep in episodes])
        assert len(episodes_from_rollout(flat)) == len(LENGTHS) - 1
        td = build_dataset(flat)
        assert episode_index(td).length.tolist() == list(LENGTHS[:-1])

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"labels": [0.5] * len(LENGTHS)}, "label 0.5"),
            ({"labels": [1.0]}, "labels has 1 entries"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            build_dataset(make_episodes(), **kwargs)

    def test_empty_episode(self):
        episodes = make_episodes()
        episodes[2] = episodes[2][:0]
        with pytest.raises(ValueError, match="episode 2 is empty"):
            build_dataset(episodes)

    def test_no_episodes(self):
        with pytest.raises(ValueError, match="no episodes"):
            build_dataset([])


def corrupt(dataset, key, rows, value):
    td = dataset.clone()
    tensor = td.get(key).clone()
    tensor[rows] = value
    td.set(key, tensor)
    return td


class TestValidate:
    # Episode 2 starts at row 8 (lengths 5, 3, 7, ...).
    @pytest.mark.parametrize(
        "key, rows, value, match",
        [
            ("features", 9, float("nan"), r"'features': NaN or inf in episode 2"),
            ("token_probs", 9, float("inf"), r"'token_probs': NaN or inf in episode 2"),
            ("success", slice(8, 15), 0.5, r"'success': label not in \{0, 1\} in episode 2"),
            ("success", 10, 1.0, r"'success': label changes within the episode in episode 2"),
            ("task_id", 10, 3, r"'task_id': task id changes within the episode in episode 2"),
            (("next", "done"), 9, True, r"'done'\): done not exactly on the last step in episode 2"),
            (("next", "done"), 14, False, r"done not exactly on the last step in episode 2"),
            (("next", "terminated"), 14, False, r"terminated not exactly on the last step in episode 2"),
            (("next", "truncated"), 14, True, r"truncated step .* in episode 2"),
            (("next", "reward"), 10, 1.0, r"reward is not the label .* in episode 2"),
            ("is_init", 10, True, r"is_init not exactly on step 0 in episode 2"),
            ("step_count", 10, 0, r"step_count does not count .* in episode 2"),
        ],
    )
    def test_violations_name_key_and_episode(self, dataset, key, rows, value, match):
        with pytest.raises(ValueError, match=match):
            validate_trajectories(corrupt(dataset, key, rows, value))

    def test_missing_key(self, dataset):
        with pytest.raises(ValueError, match=r"key 'task_id': missing"):
            validate_trajectories(dataset.exclude("task_id"))
        with pytest.raises(ValueError, match=r"key 'features': missing"):
            validate_trajectories(dataset.exclude("features"), required_keys=["features"])

    def test_not_contiguous(self, dataset):
        # move the first step of episode 0 to the end
        order = torch.cat([torch.arange(1, dataset.shape[0]), torch.tensor([0])])
        with pytest.raises(ValueError, match=r"'episode': episodes are not contiguous .* in episode 0"):
            validate_trajectories(dataset[order])

    def test_shapes_that_disagree(self, dataset):
        td = dataset.clone()
        td.set("success", td["success"].squeeze(-1))
        with pytest.raises(ValueError, match=r"'success': shape \(35,\); expected \(35, 1\)"):
            validate_trajectories(td)
        td = dataset.clone()
        td.set("is_init", td["is_init"].float())
        with pytest.raises(ValueError, match=r"'is_init': dtype torch.float32"):
            validate_trajectories(td)

    def test_empty_and_not_flat(self, dataset):
        with pytest.raises(ValueError, match="empty"):
            validate_trajectories(dataset[:0])
        with pytest.raises(ValueError, match="flat"):
            validate_trajectories(dataset[:34].reshape(2, 17))
        with pytest.raises(TypeError, match="expected a TensorDict"):
            validate_trajectories({"episode": torch.zeros(3)})


class TestStorage:
    def test_roundtrip(self, dataset, tmp_path):
        path = save_dataset(dataset, tmp_path / "ds", {"tasks": ["a", "b", "c", "d"]})
        loaded, metadata = load_dataset(path)
        assert metadata["tasks"] == ["a", "b", "c", "d"]
        assert metadata["num_episodes"] == len(LENGTHS) and metadata["num_steps"] == sum(LENGTHS)
        assert (loaded == dataset).all()
        loaded.get("features")[0, 0] = 123.0  # mapped copy-on-write: the file keeps the saved value
        assert (load_dataset(path)[0].get("features") == dataset.get("features")).all()

    def test_invalid_dataset_is_not_written(self, dataset, tmp_path):
        save_dataset(dataset, tmp_path / "ds", {"v": 1})
        bad = corrupt(dataset, "features", 0, float("nan"))
        with pytest.raises(ValueError, match="NaN"):
            save_dataset(bad, tmp_path / "ds", {"v": 2})
        _, metadata = load_dataset(tmp_path / "ds")
        assert metadata["v"] == 1
        assert sorted(os.listdir(tmp_path)) == ["ds"]

    def test_unserialisable_metadata(self, dataset, tmp_path):
        with pytest.raises(TypeError, match="JSON"):
            save_dataset(dataset, tmp_path / "ds", {"tensor": torch.zeros(1)})
        assert not (tmp_path / "ds").exists()

    def test_interrupted_save_leaves_previous_dataset(self, dataset, tmp_path):
        """A process killed in the middle of a save must not damage the dataset in place."""
        save_dataset(dataset, tmp_path / "ds", {"v": 1})
        script = textwrap.dedent(
            f"""
            import os, json
            from tensordict import TensorDict
            import torchrl_tdqc.data.storage as S
            import torchrl_tdqc.data.trajectories as T
            from torchrl_tdqc.data import load_dataset
            td, _ = load_dataset({str(tmp_path / 'ds')!r})
            td = td.clone()
            def die(step):
                if step == "written":
                    os._exit(3)   # killed after the data is written, before the swap
            S._step = die
            T.save_dataset(td, {str(tmp_path / 'ds')!r}, {{"v": 2}})
            """
        )
        result = subprocess.run([sys.executable, "-c", script], capture_output=True)
        assert result.returncode == 3, result.stderr.decode()
        loaded, metadata = load_dataset(tmp_path / "ds")
        assert metadata["v"] == 1 and (loaded == dataset).all()

    def test_missing_and_wrong_version(self, dataset, tmp_path):
        with pytest.raises(FileNotFoundError, match="no dataset"):
            load_dataset(tmp_path / "nothing")
        save_dataset(dataset, tmp_path / "ds")
        meta = json.loads((tmp_path / "ds" / "metadata.json").read_text())
        meta["format_version"] = 99
        (tmp_path / "ds" / "metadata.json").write_text(json.dumps(meta))
        (tmp_path / "ds" / "manifest.json").unlink()  # else the edit itself is reported as damage
        with pytest.raises(ValueError, match="format_version 99"):
            load_dataset(tmp_path / "ds")


class TestPadding:
    def test_matches_split_trajectories_layout(self, dataset):
        padded = to_padded_episodes(dataset)
        assert padded.batch_size == torch.Size([len(LENGTHS), max(LENGTHS)])
        assert padded["mask"].sum(-1).tolist() == list(LENGTHS)
        for i, length in enumerate(LENGTHS):
            row = padded[i]
            assert row["mask"][:length].all() and not row["mask"][length:].any()
            assert not row["is_init"][length:].any() and not row["next", "done"][length:].any()
            assert row["next", "done"][length - 1].item()
        # values of real steps are the flat dataset's, episode by episode
        torch.testing.assert_close(padded["features"][padded["mask"]], dataset["features"])

    @pytest.mark.parametrize("lengths", [LENGTHS, (4,), (3, 3, 3), (1, 6, 1)])
    def test_equals_torchrl_split_trajectories(self, lengths):
        # the one-scatter padding must give TorchRL's padded layout exactly: same entries,
        # dtypes, values (bit for bit), zero padding and mask
        from torchrl.collectors.utils import split_trajectories

        dataset = build_dataset(make_episodes(lengths=lengths))
        ours, theirs = to_padded_episodes(dataset), split_trajectories(dataset, trajectory_key="episode")
        assert ours.batch_size == theirs.batch_size
        assert list(ours.keys(True, True)) == list(theirs.keys(True, True))
        for key in theirs.keys(True, True):
            assert ours.get(key).dtype == theirs.get(key).dtype, key
            assert torch.equal(ours.get(key), theirs.get(key)), key

    def test_mask_key(self, dataset):
        assert "valid" in to_padded_episodes(dataset, mask_key="valid").keys()

    def test_replay_buffer_samples_whole_episodes(self, dataset):
        padded = to_padded_episodes(dataset)
        buffer = episode_replay_buffer(padded, batch_size=5, generator=torch.Generator().manual_seed(0))
        batch = buffer.sample()
        assert batch.batch_size == torch.Size([5, max(LENGTHS)])
        assert batch["is_init"][:, 0].all()
        with pytest.raises(ValueError, match=r"expected \[B, T\]"):
            episode_replay_buffer(dataset, batch_size=2)


class TestSplits:
    @pytest.fixture
    def big(self):
        return build_dataset(make_episodes(lengths=[3] * 60, num_tasks=10))

    def test_split_by_task(self, big):
        split = split_by_task(big, seed=3)
        assert len(split.unseen_tasks) == 3 and len(split.seen_tasks) == 7
        assert not set(split.unseen_tasks) & set(split.seen_tasks)
        train, val, unseen = (episode_index(x) for x in (split.train, split.val_seen, split.unseen))
        assert set(unseen.task_id.tolist()) == set(split.unseen_tasks)
        assert set(train.task_id.tolist()) == set(val.task_id.tolist()) == set(split.seen_tasks)
        assert not set(train.episode.tolist()) & set(val.episode.tolist())
        assert len(train) + len(val) + len(unseen) == 60
        # 6 episodes per task: 60% train -> 4 (round(3.6)), 2 val
        assert len(train) == 7 * 4 and len(val) == 7 * 2
        for part in (split.train, split.val_seen, split.unseen):
            validate_trajectories(part)

    def test_deterministic_and_seed_dependent(self, big):
        a, b = split_by_task(big, seed=1), split_by_task(big, seed=1)
        assert a.unseen_tasks == b.unseen_tasks and (a.train["episode"] == b.train["episode"]).all()
        unseen = {tuple(split_by_task(big, seed=s).unseen_tasks) for s in range(10)}
        assert len(unseen) > 1

    def test_split_errors(self, big):
        one_task = build_dataset(make_episodes(num_tasks=1))
        with pytest.raises(ValueError, match="1 task"):
            split_by_task(one_task, seed=0)
        few = build_dataset(make_episodes(lengths=[2] * 4, num_tasks=4))
        with pytest.raises(ValueError, match="seen task .* has 1 episode"):
            split_by_task(few, seed=0)
        with pytest.raises(ValueError, match="unseen_fraction"):
            split_by_task(big, seed=0, unseen_fraction=1.0)

    def test_keep_failed_fraction(self, big):
        index = episode_index(big)
        n_fail = int((index.success == 0).sum())
        for fraction in (1.0, 0.6, 0.3, 0.1, 0.0):
            kept = episode_index(keep_failed_fraction(big, fraction, seed=0))
            assert int((kept.success == 0).sum()) == round(fraction * n_fail)
            assert int((kept.success == 1).sum()) == int((index.success == 1).sum())
        with pytest.raises(ValueError, match="fraction"):
            keep_failed_fraction(big, 1.5, seed=0)
