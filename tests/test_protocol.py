"""The paper's protocol from plain Python on a synthetic dataset: no trainer script, no simulator."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sklearn.metrics import brier_score_loss

from torchrl_tdqc.data import load_dataset, save_dataset, split_by_task
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.inputs import check_dataset, check_protocol
from torchrl_tdqc.experiment.methods import METHODS, resolve_methods, selection_metric
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.report import build_report

SPLIT = {"unseen_fraction": 0.25, "train_fraction": 0.6}
TRAIN = {"epochs": 2, "patience": 2, "batch_episodes": 16, "lr": 3e-3, "weight_decay": 0.01,
         "target_update_interval": 2, "grad_clip": 1.0, "class_weights": None,
         "model": {"rnn_hidden": 8, "safe_hidden": 8, "mlp_hidden": 8, "head_hidden": 8}}
EVALUATION = {"quantiles": [0.0, 0.5, 1.0], "ece_bins": 5, "alphas": [0.3], "fit_fraction": 0.5, "example_alpha": 0.3}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    td = HiddenProgressTask(num_tasks=4).sample(120, seed=0)
    return str(save_dataset(td, tmp_path_factory.mktemp("protocol") / "ds", {"tasks": ["a", "b", "c", "d"]}))


def test_protocol_library_imports_no_trainer_and_no_simulator():
    code = ("import sys, torchrl_tdqc.experiment.protocol, torchrl_tdqc.experiment.report, torchrl_tdqc.experiment.figures, torchrl_tdqc.experiment.inputs, "
            "torchrl_tdqc.experiment.launchers, torchrl_tdqc.experiment.loggers; "
            "files = [getattr(m, '__file__', None) or '' for m in list(sys.modules.values())]; "
            "print(any('/trainers/' in f for f in files), 'metaworld' in sys.modules, 'envs' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.split() == ["False", "False", "False"]


def test_protocol_tunes_on_tuning_seeds_and_evaluates_on_eval_seeds(dataset):
    specs = resolve_methods(["constant", "max_prob", "RNN-BCE", "RNN-TDQC", "RNN-TDQC-lambda0.5"])
    index, _, _ = check_dataset(dataset, specs)
    check_protocol(index, tuning_seeds=[0], eval_seeds=[1, 2], split=SPLIT, path=dataset, alphas=[0.3])
    out = run_protocol(specs, dataset, tuning_seeds=[0], eval_seeds=[1, 2], split=SPLIT, train=TRAIN,
                       evaluation=EVALUATION, grid={"lr": [1e-3, 3e-3]})

    # tuning: learned methods only, on the tuning seed, val-seen only; the ablation reuses RNN-TDQC's choice
    assert {(r.seed, r.method) for r in out.tune_results} == {(0, "RNN-BCE"), (0, "RNN-TDQC")}
    assert all(set(r.splits) == {"val_seen"} for r in out.tune_results)
    for name in ("RNN-BCE", "RNN-TDQC"):
        rows = [r for r in out.tune_results if r.method == name]
        best = min(rows, key=lambda r: r.splits["val_seen"]["brier_stop"])
        assert out.hparams[name] == best.hparams
    assert out.hparams["RNN-TDQC-lambda0.5"] == out.hparams["RNN-TDQC"]
    assert out.hparams["constant"] == {} and out.hparams["max_prob"] == {}

    # evaluation: every method on every evaluation seed, the split of split_by_task
    assert [(r.seed, r.method) for r in out.eval_results] == [(s, m.name) for s in (1, 2) for m in specs]
    td, _ = load_dataset(dataset)
    for res in out.eval_results:
        split = split_by_task(td, res.seed, **SPLIT)
        assert res.unseen_tasks == list(split.unseen_tasks)
        assert res.splits["val_seen"]["num_episodes"] == split.val_seen.get("episode").unique().numel()
        if res.method == "constant":
            # a constant prediction has the same Brier at every step: scikit-learn's over the val-seen episodes
            labels = split.val_seen.get("success")[split.val_seen.get("is_init").reshape(-1)].reshape(-1).numpy()
            rate = np.full(len(labels), res.train_success_rate)
            assert res.splits["val_seen"]["brier_stop"] == pytest.approx(brier_score_loss(labels, rate), abs=1e-12)
        if METHODS[res.method].trained:
            history = res.training["history"]
            assert 1 <= len(history) <= TRAIN["epochs"] and res.training["selected_by"] == "val_seen brier_stop"

    markdown, summary, _ = build_report(out.eval_results, methods=[s.name for s in specs],
                                        splits=["val_seen", "unseen"], pairs=[("RNN-TDQC", "RNN-BCE")])
    row = next(r for r in summary["brier_table"] if r["method"] == "RNN-TDQC")
    seeds = [r.splits["val_seen"]["brier_stop"] for r in out.eval_results if r.method == "RNN-TDQC"]
    assert row["val_seen"][0] == pytest.approx(np.mean(seeds)) and row["val_seen"][2] == 2
    assert "RNN-TDQC" in markdown


@pytest.mark.parametrize("extra, match", [
    (dict(online_level_std=1.0), "online_level_std needs level_anchor=True"),
    (dict(level_anchor=True, level_folds=5), "level_folds=5 needs online_level_std"),
    (dict(level_anchor=True, online_slope_std=1.0), "online_slope_std needs online_level_std"),
    (dict(level_anchor=True, online_level_std=1.0, level_folds=1), "level_folds=1 needs .* at least 2 folds"),
])
def test_a_level_method_spec_names_the_setting_it_lacks(extra, match):
    from dataclasses import replace

    with pytest.raises(ValueError, match=match):
        replace(METHODS["RNN-TDQC"], name="mine", **extra)


@pytest.mark.parametrize("base", ["RNN-TDQC", "task_rate_entropy"])
def test_only_a_first_step_classifier_can_be_pooled(base):
    from dataclasses import replace

    with pytest.raises(ValueError, match="'mine': reference_pooled needs a first-step reference"):
        replace(METHODS[base], name="mine", reference_pooled=True)
    assert replace(METHODS["first_step_forest"], name="mine", reference_pooled=True).reference_pooled


def test_selection_metric_rule():
    assert selection_metric(METHODS["SAFE-MLP"]).name == "roc_auc"
    assert selection_metric(METHODS["SAFE-MLP"], "brier").name == "roc_auc"  # no probability: keeps its ROC-AUC
    assert selection_metric(METHODS["RNN-BCE"], "roc_auc_task_mean").name == "roc_auc_task_mean"
    with pytest.raises(ValueError, match="select_by"):
        selection_metric(METHODS["RNN-BCE"], "ece")


@pytest.mark.parametrize("metric,has_brier", [("brier", True), ("roc_auc", True), ("roc_auc_task_mean", True),
                                              ("roc_auc", False), ("roc_auc_task_mean", False)])
def test_selection_score_is_split_metrics_number_to_the_last_digit(metric, has_brier):
    """Early stopping reads one number; it must be exactly the one the full split metrics report."""
    import torch

    from torchrl_tdqc.data import to_padded_episodes
    from torchrl_tdqc.experiment.evaluation import SelectionScore, cumulative_score, split_arrays, split_metrics

    val = to_padded_episodes(HiddenProgressTask(num_tasks=3).sample(60, seed=3))
    arrays = split_arrays(val)
    value = torch.rand(val.batch_size, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    score = SelectionScore(metric=metric, has_brier=has_brier, arrays=arrays)(value, val)
    if has_brier:
        full = split_metrics(value.numpy(), 1.0 - value.numpy(), arrays, quantiles=[0.0, 0.5, 1.0])
    else:
        full = split_metrics(None, cumulative_score(value, val).numpy(), arrays, quantiles=[0.0, 0.5, 1.0])
    expected = full["brier_stop"] if metric == "brier" else -full[metric]
    assert score == expected


def test_evaluation_conventions_reach_every_job(dataset):
    """SAFE's conventions as config values: T_k over all of a task's rollouts, its quantile step."""
    from torchrl_tdqc.data import to_padded_episodes
    from torchrl_tdqc.experiment.evaluation import evaluation_conventions
    from torchrl_tdqc.metrics import task_min_lengths

    td, _ = load_dataset(dataset)
    padded = to_padded_episodes(td)
    every = task_min_lengths(padded.get("mask").numpy(), padded.get("task_id")[:, 0].numpy())
    specs = resolve_methods(["max_prob"])
    runs = {}
    for name, conventions in {"project": None, "safe": {"task_min_length": "dataset", "time_index": "safe",
                                                          "detection_horizon": "stop"}}.items():
        evaluation = dict(EVALUATION, conventions=conventions)
        runs[name] = run_protocol(specs, dataset, tuning_seeds=[0], eval_seeds=[1], split=SPLIT, train=TRAIN,
                                  evaluation=evaluation, grid={"lr": [1e-3]}).eval_results[0]
    split = split_by_task(td, 1, **SPLIT)
    val = to_padded_episodes(split.val_seen)
    own = task_min_lengths(val.get("mask").numpy(), val.get("task_id")[:, 0].numpy())
    # the project's T_k: the evaluated split's shortest episode; SAFE's: the task's shortest over the dataset
    assert runs["project"].splits["val_seen"]["task_min_length"] == own
    safe = runs["safe"].splits["val_seen"]["task_min_length"]
    assert {k: safe[k] for k in own} == {k: every[k] for k in own}
    assert any(own[k] != every[k] for k in own), "the fixture must have a split whose minimum differs"
    assert runs["safe"].splits["val_seen"]["brier_q"] != runs["project"].splits["val_seen"]["brier_q"]

    assert evaluation_conventions(None) == {"task_min_length": "split", "time_index": "project",
                                            "detection_horizon": "episode", "within_task_readout": "at_time"}
    with pytest.raises(ValueError, match="evaluation.conventions.time_index='SAFE'"):
        evaluation_conventions({"time_index": "SAFE"})
    with pytest.raises(ValueError, match="unknown keys"):
        evaluation_conventions({"min_length": "dataset"})


def _worker_pid(_: int) -> int:
    import os
    import time

    time.sleep(0.05)  # long enough that both workers take jobs
    return os.getpid()


def test_local_pool_serves_every_map_until_closed():
    """The tuning and the evaluation phase run on one pool: no second start, no reloaded datasets."""
    import os

    from torchrl_tdqc.experiment.launchers import LocalLauncher

    launcher = LocalLauncher(num_workers=2, progress=False)
    try:
        first = launcher.map(_worker_pid, range(8), desc="first")
        second = launcher.map(_worker_pid, range(8), desc="second")
    finally:
        launcher.close()
    pids = set(first) | set(second)
    assert os.getpid() not in pids and len(pids) <= 2  # a second pool would bring new processes
    for pid in pids:  # close() stopped them
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_local_pool_starts_before_the_first_map_and_serves_it():
    """``start()`` brings the workers up at once (the trainer starts them before building data); the jobs run on them."""
    import multiprocessing
    import os

    from torchrl_tdqc.experiment.launchers import LocalLauncher

    before = {p.pid for p in multiprocessing.active_children()}
    in_process = LocalLauncher(num_workers=1, progress=False)
    in_process.start()
    assert {p.pid for p in multiprocessing.active_children()} <= before  # nothing new (a leftover may have ended)
    assert in_process.map(_worker_pid, range(2), desc="one") == [os.getpid()] * 2
    launcher = LocalLauncher(num_workers=2, progress=False)
    try:
        launcher.start()
        started = {p.pid for p in multiprocessing.active_children()} - before
        launcher.start()  # a second call starts nothing more
        assert len(started) == 2 and {p.pid for p in multiprocessing.active_children()} - before == started
        assert set(launcher.map(_worker_pid, range(8), desc="jobs")) <= started
    finally:
        launcher.close()


def test_longest_first_starts_gru_jobs_before_cheap_ones_and_keeps_ties_in_order():
    from torchrl_tdqc.experiment.jobs import Job
    from torchrl_tdqc.experiment.protocol import longest_first

    methods = ["constant", "RNN-BCE", "SAFE-MLP", "first_step_forest", "SAFE-RNN", "RNN-TDQC", "max_prob"]
    jobs = [Job(phase="eval", seed=1, method=m, hparams={}, dataset="d", split={}, train={}, evaluation={})
            for m in methods]
    order = [methods[i] for i in longest_first(jobs)]
    assert order == ["RNN-BCE", "RNN-TDQC", "SAFE-RNN", "SAFE-MLP", "constant", "first_step_forest", "max_prob"]
    assert sorted(longest_first(jobs)) == list(range(len(jobs)))


def test_the_reference_folds_reach_every_job_and_cut_only_the_tasks_without_training_episodes(dataset):
    """``evaluation.reference_folds``: the unseen tasks' folds, checked against scikit-learn's own KFold."""
    from sklearn.model_selection import KFold

    from torchrl_tdqc.data import to_padded_episodes
    from torchrl_tdqc.experiment.reference import first_step_inputs, make_classifier

    specs = resolve_methods(["first_step_forest_tokens"])
    runs = {folds: run_protocol(specs, dataset, tuning_seeds=[0], eval_seeds=[1], split=SPLIT, train=TRAIN,
                                evaluation=dict(EVALUATION, reference_folds=folds), grid=None).eval_results[0]
            for folds in ("stratified", "unstratified")}
    # a seen task's forest is fitted on its training episodes whatever the folds
    assert runs["stratified"].splits["val_seen"] == runs["unstratified"].splits["val_seen"]
    assert runs["stratified"].splits["unseen"]["brier_stop"] != runs["unstratified"].splits["unseen"]["brier_stop"]

    td, _ = load_dataset(dataset)
    unseen = to_padded_episodes(split_by_task(td, 1, **SPLIT).unseen)
    x, y = first_step_inputs(unseen, "token_probs"), unseen.get("success")[:, 0].reshape(-1).numpy().astype(int)
    tasks = unseen.get("task_id")[:, 0].reshape(-1).numpy()
    prob = np.empty(len(y))
    for k in np.unique(tasks):
        rows = np.flatnonzero(tasks == k)
        for fit, held in KFold(n_splits=5, shuffle=True, random_state=1).split(rows):
            fit, held = rows[fit], rows[held]
            if y[fit].min() == y[fit].max():  # one outcome in the fit part: its rate
                prob[held] = y[fit][0]
            else:
                prob[held] = make_classifier("forest", 1).fit(x[fit], y[fit]).predict_proba(x[held])[:, 1]
    # the reference holds its step-0 prediction over the episode: the stop-time Brier is the episodes' Brier
    assert runs["unstratified"].splits["unseen"]["brier_stop"] == pytest.approx(brier_score_loss(y, prob), abs=1e-12)


@pytest.mark.parametrize("base", ["SAFE-MLP-TDQC", "SAFE-RNN-TDQC"])
def test_a_white_box_online_level_method_keeps_its_networks_ranking_and_moves_its_probabilities(dataset, base):
    """``SAFE-*-TDQC-online``: the white-box TD network, trained once, read at a level learned online."""
    online = f"{base}-online"
    out = run_protocol(resolve_methods([base, online]), dataset, tuning_seeds=[0], eval_seeds=[1], split=SPLIT,
                       train=TRAIN, evaluation=EVALUATION, grid={"lr": [1e-3, 3e-3]})
    assert out.hparams[online] == out.hparams[base]
    assert [r.method for r in out.tune_results].count(online) == 0  # not tuned: it reuses the base's choice
    runs = {r.method: r.splits for r in out.eval_results}
    for name in ("val_seen", "unseen"):
        # a per-task logit shift of the same network keeps every task's ranking
        assert runs[online][name]["roc_auc_task_mean_at_time"] == runs[base][name]["roc_auc_task_mean_at_time"]
        assert runs[online][name]["brier_stop"] != runs[base][name]["brier_stop"]


def test_the_pooled_reference_job_is_one_forest_fitted_on_the_seeds_training_episodes(dataset):
    """The pooled first-step reference through ``run_protocol``, against a forest fitted here."""
    from torchrl_tdqc.data import to_padded_episodes
    from torchrl_tdqc.experiment.reference import first_step_inputs, make_classifier

    result = run_protocol(resolve_methods(["first_step_pooled_forest_features"]), dataset, tuning_seeds=[0],
                          eval_seeds=[2], split=SPLIT, train=TRAIN, evaluation=EVALUATION, grid=None).eval_results[0]
    assert result.training["reference"] == "forest on step-0 features, one classifier across the training tasks"
    split = split_by_task(load_dataset(dataset)[0], 2, **SPLIT)
    train, val, unseen = (to_padded_episodes(part) for part in (split.train, split.val_seen, split.unseen))
    forest = make_classifier("forest", 2).fit(first_step_inputs(train, "features"),
                                              train.get("success")[:, 0].reshape(-1).numpy().astype(int))
    for name, padded in (("val_seen", val), ("unseen", unseen)):
        prob = forest.predict_proba(first_step_inputs(padded, "features"))[:, 1]
        labels = padded.get("success")[:, 0].reshape(-1).numpy()
        assert result.splits[name]["brier_stop"] == pytest.approx(brier_score_loss(labels, prob), abs=1e-12)
