"""The types behind the selection metric's direction, the split names and the ablation's variant names."""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_tdqc.data import to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.jobs import JobResult, SplitName, failed_fraction_variant
from torchrl_tdqc.experiment.methods import METHODS, selection_metric
from torchrl_tdqc.metrics import SELECTION_METRICS, Metric, resolve_metric
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.experiment.protocol import eval_jobs, select_hparams
from torchrl_tdqc.experiment.report import failed_fraction_table, paired_tests, split_title
from torchrl_tdqc.training import fit_predictor

#: One val-seen value per epoch (epoch 0: the untrained network): lowest at epoch 1, highest at epoch 2.
EPOCH_VALUES = [0.5, 0.3, 0.7, 0.6]
#: The epoch each metric must keep, by hand: the Brier the lowest value, the ROC-AUCs the highest.
BEST_EPOCH = {"brier": 1, "roc_auc": 2, "roc_auc_task_mean": 2}


def _result(method: str, seed: int, value: float, *, hparams=None, key: str = "brier_stop", split: str = "val_seen",
            phase: str = "tune", variant: str | None = None) -> JobResult:
    return JobResult(phase=phase, seed=seed, method=method, hparams=dict(hparams or {}), variant=variant,
                     failed_fraction=1.0, seen_tasks=[0], unseen_tasks=[1], num_train_episodes=1,
                     train_success_rate=0.5, splits={split: {key: value}}, training={})


def test_every_metric_has_a_case_here():
    assert set(SELECTION_METRICS) == set(BEST_EPOCH)
    assert all(name == metric.name for name, metric in SELECTION_METRICS.items())


@pytest.mark.parametrize("name", sorted(BEST_EPOCH))
def test_direction_picks_the_right_epoch(name):
    metric = SELECTION_METRICS[name]
    assert metric.best(EPOCH_VALUES) == BEST_EPOCH[name]
    # early stopping itself: fit_predictor minimises the metric's loss, scripted epoch by epoch
    task = HiddenProgressTask()
    train, val = (to_padded_episodes(task.sample(32, seed=s)) for s in (0, 1))
    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("features", (8,), hidden_size=8)
    values = iter(EPOCH_VALUES)
    result = fit_predictor(net, TDQCLoss(net, class_weights=None), train, val, epochs=len(EPOCH_VALUES) - 1,
                           batch_size=32, patience=None, val_score=lambda _net, _val: metric.loss(next(values)))
    assert result.best_epoch == BEST_EPOCH[name]
    assert metric.from_loss(result.best_val) == EPOCH_VALUES[BEST_EPOCH[name]]


def test_better_and_best_follow_the_direction_and_skip_nan():
    brier, auc = SELECTION_METRICS["brier"], SELECTION_METRICS["roc_auc"]
    assert brier.better(0.1, 0.2) and not brier.better(0.2, 0.1) and not brier.better(0.2, 0.2)
    assert auc.better(0.9, 0.8) and not auc.better(0.8, 0.9)
    assert not auc.better(math.nan, 0.5) and not auc.better(0.5, math.nan)
    assert (brier.alternative, auc.alternative) == ("less", "greater")
    assert auc.best([math.nan, 0.7, 0.7]) == 1  # the first of equals, NaN never
    assert brier.best([math.nan, math.nan]) is None and brier.best([]) is None


def test_loss_round_trips_to_the_last_bit():
    for metric in SELECTION_METRICS.values():
        for value in (0.1 + 0.2, 1 / 3, 0.0, math.inf):
            assert metric.from_loss(metric.loss(value)) == value
        assert math.isnan(metric.loss(math.nan))


def test_tuning_grid_keeps_the_best_point_in_each_metric_direction():
    # one tuning seed, two grid points: lr=0.1 has the lower Brier and the lower ROC-AUC
    results = [
        _result("RNN-TDQC", 0, 0.20, hparams={"lr": 0.1}), _result("RNN-TDQC", 0, 0.25, hparams={"lr": 0.01}),
        _result("SAFE-MLP", 0, 0.60, hparams={"lr": 0.1}, key="roc_auc"),
        _result("SAFE-MLP", 0, 0.80, hparams={"lr": 0.01}, key="roc_auc"),
    ]
    specs = [METHODS["RNN-TDQC"], METHODS["SAFE-MLP"]]
    chosen, table = select_hparams(specs, results, default={"lr": 1.0})
    assert chosen == {"RNN-TDQC": {"lr": 0.1}, "SAFE-MLP": {"lr": 0.01}}
    assert {row["metric"] for row in table} == {"val_seen brier_stop", "val_seen roc_auc"}


def test_paired_test_counts_wins_in_each_metric_direction():
    # TDQC has the lower Brier and the lower ROC-AUC on every seed: it wins the Brier, loses the ROC-AUC
    results = []
    for seed in (1, 2, 3):
        for method, brier, auc in (("RNN-TDQC", 0.1, 0.6), ("RNN-BCE", 0.2, 0.7)):
            row = _result(method, seed, brier, split="unseen", phase="eval")
            row.splits["unseen"]["roc_auc"] = auc
            results.append(row)
    tests = {t["metric"]: t for t in paired_tests(results, [("RNN-TDQC", "RNN-BCE")], ["unseen"])}
    assert (tests["brier_stop"]["wins"], tests["roc_auc"]["wins"]) == (3, 0)
    assert (tests["brier_stop"]["alternative"], tests["roc_auc"]["alternative"]) == ("TDQC < twin", "TDQC > twin")


def test_method_metric_and_override():
    assert selection_metric(METHODS["RNN-TDQC"]) is SELECTION_METRICS["brier"]
    assert selection_metric(METHODS["RNN-TDQC"], "roc_auc_task_mean") is SELECTION_METRICS["roc_auc_task_mean"]
    # SAFE-MLP has no probability: the Brier cannot judge it, it keeps its ROC-AUC
    assert selection_metric(METHODS["SAFE-MLP"], "brier") is SELECTION_METRICS["roc_auc"]


@pytest.mark.parametrize("bad", ["ece", "Brier", "brier_stop", "", 3])
def test_bad_metric_name_is_refused_with_the_valid_ones(bad):
    valid = "one of ('brier', 'roc_auc', 'roc_auc_task_mean')"
    with pytest.raises(ValueError) as error:
        resolve_metric(bad, where="train.select_by")
    assert str(error.value) == f"train.select_by={bad!r}; expected {valid}"
    given = bad or "ece"  # an empty override is no override: the method's own metric
    with pytest.raises(ValueError) as error:
        selection_metric(METHODS["RNN-TDQC"], given)
    assert str(error.value) == f"train.select_by={given!r}; expected null (the method's own) or {valid}"
    assert resolve_metric(SELECTION_METRICS["brier"]) is SELECTION_METRICS["brier"]
    assert isinstance(resolve_metric("roc_auc"), Metric)


#: Every split name results.json and the tables use (cross_suite: mt5x in the configs; ml45 as another suite).
SPLIT_NAMES = ["val_seen", "unseen", "cross:mt5x", "cross:ml45"]


@pytest.mark.parametrize("name", SPLIT_NAMES)
def test_split_name_round_trips(name):
    split = SplitName.parse(name)
    assert str(split) == name and SplitName.parse(str(split)) == split
    assert split.other_suite == name.startswith("cross:")


def test_split_name_builds_todays_strings():
    assert [str(SplitName(kind=k)) for k in ("val_seen", "unseen")] == ["val_seen", "unseen"]
    assert str(SplitName(kind="cross", suite="mt5x")) == "cross:mt5x"
    assert SplitName.parse("cross:mt5x") == SplitName(kind="cross", suite="mt5x")
    assert [split_title(n) for n in SPLIT_NAMES] == ["Seen", "Unseen", "Cross-suite mt5x", "Cross-suite ml45"]
    assert split_title("train") == "train"  # a name of the user's own reads as it is


@pytest.mark.parametrize("bad", ["cross", "cross:", "seen", "Unseen", "unseen:mt5x", "val-seen", "", None])
def test_bad_split_name_is_refused_with_the_valid_ones(bad):
    with pytest.raises(ValueError) as error:
        SplitName.parse(bad)
    assert str(error.value) == f"split name {bad!r}; expected 'val_seen', 'unseen' or 'cross:<suite>'"


@pytest.mark.parametrize("kind,suite", [("seen", None), ("cross", None), ("cross", ""), ("unseen", "mt5x")])
def test_inconsistent_split_name_is_refused(kind, suite):
    with pytest.raises(ValueError, match=rf"SplitName: kind={kind!r}"):
        SplitName(kind=kind, suite=suite)


def test_failed_fraction_variant_names_the_jobs_and_finds_their_results():
    fractions = [1.0, 0.6, 0.3, 0.1]
    assert [failed_fraction_variant(f) for f in fractions] == [
        None, "failed_fraction=0.6", "failed_fraction=0.3", "failed_fraction=0.1"]
    assert failed_fraction_variant(1) is None and failed_fraction_variant(0.25) == "failed_fraction=0.25"
    jobs = eval_jobs([METHODS["RNN-TDQC"]], [1], {"RNN-TDQC": {"lr": 0.1}}, failed_fractions=fractions,
                     failed_methods=["RNN-TDQC"], dataset="unused", split={}, train={}, evaluation={})
    assert [(j.variant, j.failed_fraction) for j in jobs] == [
        (None, 1.0), ("failed_fraction=0.6", 0.6), ("failed_fraction=0.3", 0.3), ("failed_fraction=0.1", 0.1)]
    # the report finds each fraction's results by the variant its jobs carry: Brier = the fraction here
    results = [_result("RNN-TDQC", 1, j.failed_fraction, split="unseen", phase="eval", variant=j.variant) for j in jobs]
    _, rows = failed_fraction_table(results, ["RNN-TDQC"], fractions)
    assert [(row["fraction"], row["brier"][0]) for row in rows] == [(f, f) for f in fractions]
