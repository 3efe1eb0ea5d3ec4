"""Splits with fixed unseen tasks or fewer training tasks, and the transfer curve built on them."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_tdqc.data import build_dataset, save_dataset, split_by_task
from torchrl_tdqc.experiment.transfer import TRANSFER_METRICS, transfer_markdown, transfer_table
from torchrl_tdqc.experiment.inputs import resolve_split
from torchrl_tdqc.experiment.methods import resolve_methods
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.report import build_report, plain
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)


def _dataset(num_tasks=12, per_task=20, seed=0):
    gen = torch.Generator().manual_seed(seed)
    episodes, labels, task_ids = [], [], []
    # a level that transfers: task k's episodes sit around z_k, and its success rate is sigmoid(3 z_k)
    levels = torch.randn(num_tasks, generator=gen)
    for task in range(num_tasks):
        for _ in range(per_task):
            x = levels[task] + 0.3 * torch.randn(3, 2, generator=gen)
            episodes.append(TensorDict({"features": x}, [3]))
            labels.append(float(torch.rand(1, generator=gen) < torch.sigmoid(3 * levels[task])))
            task_ids.append(task)
    return build_dataset(episodes, labels=labels, task_ids=task_ids)


def _episodes(part):
    return sorted(set(part.get("episode").reshape(-1).tolist()))


def test_all_seen_tasks_is_the_default_split_bit_for_bit():
    td = _dataset()
    for seed in range(4):
        default = split_by_task(td, seed)
        every = split_by_task(td, seed, num_seen_tasks=len(default.seen_tasks))
        assert every.seen_tasks == default.seen_tasks and every.unseen_tasks == default.unseen_tasks
        for part in ("train", "val_seen", "unseen"):
            assert (getattr(every, part) == getattr(default, part)).all()


def test_fewer_training_tasks_nest_and_keep_the_unseen_tasks_and_each_tasks_episodes():
    td = _dataset()
    for seed in range(4):
        splits = {n: split_by_task(td, seed, num_seen_tasks=n) for n in (1, 3, 5, 8)}  # 4 of 12 unseen
        for small, large in ((1, 3), (3, 5), (5, 8)):
            a, b = splits[small], splits[large]
            assert set(a.seen_tasks) < set(b.seen_tasks) and len(a.seen_tasks) == small
            assert a.unseen_tasks == b.unseen_tasks and _episodes(a.unseen) == _episodes(b.unseen)
            # each kept task's train and val-seen episodes are the same at every n
            assert set(_episodes(a.train)) <= set(_episodes(b.train))
            assert set(_episodes(a.val_seen)) <= set(_episodes(b.val_seen))
        left_out = set(range(12)) - set(splits[1].seen_tasks) - set(splits[1].unseen_tasks)
        parts = torch.cat([splits[1].train.get("task_id"), splits[1].val_seen.get("task_id")])
        assert left_out and not set(parts.tolist()) & left_out


def test_fixed_unseen_tasks_are_held_out_on_every_seed():
    td = _dataset()
    for seed in range(3):
        split = split_by_task(td, seed, unseen_tasks=[2, 7, 11])
        assert split.unseen_tasks == [2, 7, 11] and split.seen_tasks == [t for t in range(12) if t not in (2, 7, 11)]
        assert set(split.unseen.get("task_id").tolist()) == {2, 7, 11}
    assert _episodes(split_by_task(td, 0, unseen_tasks=[2]).train) != _episodes(split_by_task(td, 1, unseen_tasks=[2]).train)


@pytest.mark.parametrize("kwargs, match", [
    ({"num_seen_tasks": 0}, "num_seen_tasks=0"), ({"num_seen_tasks": 9}, r"in \[1, 8\]"),
    ({"num_seen_tasks": 2.0}, "num_seen_tasks=2.0"), ({"unseen_tasks": [3, 3]}, "distinct int"),
    ({"unseen_tasks": [40]}, r"\[40\] are not among them"), ({"unseen_tasks": list(range(12))}, "fewer than all"),
])
def test_a_bad_split_names_the_setting(kwargs, match):
    with pytest.raises(ValueError, match=match):
        split_by_task(_dataset(), 0, **kwargs)


def test_resolve_split_maps_task_names_to_ids_and_names_an_unknown_one():
    meta = {"tasks": ["reach-v3", "push-v3", "door-lock-v3"]}
    assert resolve_split({"train_fraction": 0.6, "unseen_tasks": ["door-lock-v3"], "num_seen_tasks": None}, meta,
                         path="ds") == {"train_fraction": 0.6, "unseen_tasks": [2]}
    with pytest.raises(ValueError, match=r"split.unseen_tasks: \['box-close-v3'\] are not tasks of the dataset at ds"):
        resolve_split({"unseen_tasks": ["box-close-v3"]}, meta, path="ds")


def _point(dataset, n, methods, seeds=(1, 2, 3)):
    split = {"unseen_fraction": 0.25, "train_fraction": 0.6, "num_seen_tasks": n}
    outcome = run_protocol(resolve_methods(methods), dataset, tuning_seeds=[], eval_seeds=list(seeds), split=split,
                           train={"lr": 3e-3}, evaluation={"quantiles": [0.0, 1.0], "alphas": []}, grid=None)
    _, summary, _ = build_report(outcome.eval_results, methods=methods, splits=["val_seen", "unseen"], pairs=[])
    return plain({"jobs": {"eval": outcome.eval_results}, "summary": summary})


def test_a_signal_that_transfers_gives_a_rising_curve(tmp_path):
    """Each task's rate follows its episodes' level through one shared link: more training tasks teach it."""
    dataset = str(save_dataset(_dataset(per_task=30), tmp_path / "ds", {"tasks": [f"t{k}" for k in range(12)]}))
    methods = ["constant", "first_step_pooled_forest_features"]
    points = {n: _point(dataset, n, methods) for n in (1, 9)}
    rows = {(r["num_seen_tasks"], r["method"]): r for r in transfer_table(points, methods)}
    forest = "first_step_pooled_forest_features"
    assert rows[(9, forest)]["roc_auc"][0] > rows[(1, forest)]["roc_auc"][0] + 15
    assert rows[(9, forest)]["brier"][0] < rows[(1, forest)]["brier"][0] - 0.03
    assert rows[(9, forest)]["brier"][0] < rows[(9, "constant")]["brier"][0]
    assert rows[(1, "constant")]["roc_auc"][0] == rows[(9, "constant")]["roc_auc"][0] == 50.0
    table = transfer_markdown(list(rows.values()))
    assert table.count("\n") == 2 + 4 and "| 9 | Step-0 features, one forest across seen tasks |" in table


def _fake_run(unseen, brier):
    tables = {t: [{"method": "m", "display": "M", "unseen": [brier, 0.01, 2]}] for t, _, _ in TRANSFER_METRICS.values()}
    return {"jobs": {"eval": [{"seed": 1, "unseen_tasks": unseen}, {"seed": 2, "unseen_tasks": [0]}]},
            "summary": tables}


def test_the_curve_refuses_points_that_hold_out_other_tasks():
    with pytest.raises(ValueError, match="hold out different unseen tasks"):
        transfer_table({2: _fake_run([3, 4], 0.2), 5: _fake_run([3, 5], 0.2)}, ["m"])
    rows = transfer_table({5: _fake_run([4, 3], 0.1), 2: _fake_run([3, 4], 0.2)}, ["m", "not-run"])
    assert [(r["num_seen_tasks"], r["brier"][0]) for r in rows] == [(2, 0.2), (5, 0.1)]
    assert not any(math.isnan(v) for r in rows for m in TRANSFER_METRICS for v in r[m][:2])


def _compose_transfer(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir

    from trainer_scripts import TRAINERS

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose("transfer_curve", overrides=[
            f"run_dir={tmp_path / 'run'}", "dataset=synthetic", "dataset.num_episodes=160", "logger=csv",
            "launcher.num_workers=1", "progress=false", "seeds.tuning=[]", "seeds.eval=[1,2]", "tuning.enabled=false",
            "evaluation.alphas=[0.3]", *overrides])


def test_the_transfer_trainer_runs_each_point_on_the_same_unseen_tasks(tmp_path, monkeypatch):
    from trainer_scripts import load_trainer

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "cache"))
    load_trainer("offline_calibrate")  # the sibling script transfer_curve imports
    trainer = load_trainer("transfer_curve")
    cfg = _compose_transfer(tmp_path, "transfer.num_seen_tasks=[7,2]", "methods=[constant,task_rate_entropy]")
    out = trainer.run(cfg)
    assert out["points"] == [2, 7] and sorted(out["unseen_tasks"]) == ["1", "2"]
    for n in (2, 7):
        point = json.loads((tmp_path / "run" / f"n{n}" / "results.json").read_text())
        assert {len(job["seen_tasks"]) for job in point["jobs"]["eval"]} == {n}
        assert point["config"]["split"]["num_seen_tasks"] == n
        rows = {r["method"]: r for r in out["transfer"] if r["num_seen_tasks"] == n}
        for table_row in point["summary"]["brier_table"]:
            assert rows[table_row["method"]]["brier"][0] == pytest.approx(table_row["unseen"][0])
    assert (tmp_path / "run" / "transfer_curve.png").stat().st_size > 0
    assert (tmp_path / "run" / "transfer.md").read_text().count("\n") == 2 + 2 * 2


def test_the_transfer_trainer_refuses_a_point_that_cannot_run_before_any_training(tmp_path, monkeypatch):
    from trainer_scripts import load_trainer

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "cache"))
    load_trainer("offline_calibrate")  # the sibling script transfer_curve imports
    trainer = load_trainer("transfer_curve")
    # 10 synthetic tasks, 3 unseen per seed: 7 can train
    with pytest.raises(ValueError, match=r"the point n=8 cannot run: .*num_seen_tasks=8"):
        trainer.run(_compose_transfer(tmp_path, "transfer.num_seen_tasks=[2,8]", "methods=[constant]"))
    assert not (tmp_path / "run" / "n2").exists()
    with pytest.raises(ValueError, match="distinct ints >= 1"):
        trainer.run(_compose_transfer(tmp_path, "transfer.num_seen_tasks=[2,2]", "methods=[constant]"))
