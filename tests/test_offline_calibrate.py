"""The calibration experiment (``trainers/offline_calibrate.py``) end to end, on the synthetic task.

The experiment is composed with hydra's compose API and run in-process; MetaWorld itself
is exercised by the ``experiment=ci`` run of ``.ci/run``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from sklearn.metrics import brier_score_loss, roc_auc_score

from trainer_scripts import TRAINERS, load_trainer

from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.jobs import JobResult
from torchrl_tdqc.experiment.methods import METHODS, resolve_methods
from torchrl_tdqc.experiment.report import READOUT_WORDS, build_report
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

offline_calibrate = load_trainer("offline_calibrate")

SYNTHETIC = ["dataset=synthetic", "dataset.num_episodes=160"]
SMALL = [
    "logger=csv",
    "launcher.num_workers=1",
    "progress=false",
    "train.epochs=2",
    "train.patience=2",
    "train.batch_episodes=32",
    "train.model.rnn_hidden=8",
    "train.model.safe_hidden=8",
    "train.model.mlp_hidden=8",
    "train.model.head_hidden=8",
]


def compose_cfg(tmp_path: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose("offline_calibrate", overrides=[f"run_dir={tmp_path / 'run'}", *overrides])


@pytest.fixture(autouse=True)
def _home(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("WANDB_MODE", "offline")


@pytest.fixture
def no_training(monkeypatch):
    def fail(job):
        raise AssertionError(f"a job started: {job.label}")

    import torchrl_tdqc.experiment.protocol

    monkeypatch.setattr(torchrl_tdqc.experiment.protocol, "run_job", fail)


def _episode_arrays(padded):
    return (
        padded["mask"].numpy(),
        padded["success"][:, 0, 0].numpy(),
        padded["task_id"][:, 0].numpy(),
    )


def test_synthetic_run_writes_tables_results_and_figures(tmp_path):
    methods = ["constant", "max_prob", "running_avg_entropy", "SAFE-MLP", "SAFE-RNN", "RNN-BCE", "RNN-TDQC"]
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, f"methods=[{','.join(methods)}]", "seeds.tuning=[0]",
                      "seeds.eval=[1,2,3]", "tuning.grid.lr=[0.001,0.01]")
    out = offline_calibrate.run(cfg)
    run = tmp_path / "run"
    for name in ("brier_table.md", "brier_table.csv", "roc_auc_table.md", "roc_auc_table.csv", "paired_tests.md",
                 "brier_ece_by_quantile.md", "report.md", "results.json"):
        assert (run / name).is_file(), name
    figures = sorted(p.name for p in (run / "figures").glob("*.png"))
    assert {"brier_by_quantile_unseen.png", "brier_by_quantile_val_seen.png", "roc_auc_vs_brier.png",
            "tpr_fpr_vs_alpha_unseen.png", "episode_band.png", "ece_vs_brier.png"} <= set(figures)
    results = json.loads((run / "results.json").read_text())
    evals = results["jobs"]["eval"]
    assert {(r["seed"], r["method"]) for r in evals} == {(s, m) for s in (1, 2, 3) for m in methods}
    assert all(r["phase"] == "tune" and r["seed"] == 0 for r in results["jobs"]["tune"])
    # the tuning phase trains the learned methods only, at every grid point
    assert {(r["method"], r["hparams"]["lr"]) for r in results["jobs"]["tune"]} == {
        (m, lr) for m in methods if METHODS[m].trained for lr in (0.001, 0.01)
    }

    # hyperparameters: the grid point with the best tuning-seed val-seen metric, frozen for every eval seed
    for m in methods:
        if not METHODS[m].trained:
            continue
        rows = [r for r in results["jobs"]["tune"] if r["method"] == m]
        key = "brier_stop" if METHODS[m].has_brier else "roc_auc"
        pick = (min if METHODS[m].has_brier else max)(rows, key=lambda r: r["splits"]["val_seen"][key])
        assert results["hparams"][m] == pick["hparams"]
        assert all(r["hparams"] == pick["hparams"] for r in evals if r["method"] == m)

    # one split per seed, shared by every method
    for seed in (1, 2, 3):
        splits = {(tuple(r["seen_tasks"]), tuple(r["unseen_tasks"])) for r in evals if r["seed"] == seed}
        assert len(splits) == 1

    td, _ = load_dataset(results["dataset"]["path"])
    for seed in (1, 2, 3):
        split = split_by_task(td, seed)
        # the constant predictor, recomputed from the split with sklearn
        rate = float(to_padded_episodes(split.train)["success"][:, 0].mean())
        unseen = to_padded_episodes(split.unseen)
        mask, labels, tasks = _episode_arrays(unseen)
        job = next(r for r in evals if r["seed"] == seed and r["method"] == "constant")
        assert job["splits"]["unseen"]["brier_stop"] == pytest.approx(
            brier_score_loss(labels, np.full(len(labels), rate)), abs=1e-9)
        # max prob's ROC-AUC: max over t < T_k of max_i -log p_t^i, failure = positive (sklearn)
        surprise = (-torch.log(unseen["chosen_token_probs"].clamp_min(1e-6))).amax(-1).numpy()
        lengths = mask.sum(1)
        t_k = {k: lengths[tasks == k].min() for k in np.unique(tasks)}
        per_episode = [surprise[i, : t_k[tasks[i]]].max() for i in range(len(labels))]
        job = next(r for r in evals if r["seed"] == seed and r["method"] == "max_prob")
        expected = roc_auc_score(1 - labels, per_episode) if 0 < labels.mean() < 1 else math.nan
        got = job["splits"]["unseen"]["roc_auc"]
        assert (math.isnan(expected) and got is None) or got == pytest.approx(expected, abs=1e-9)

    # the tables are the mean +- sample std of the per-seed numbers
    brier_rows = {row["method"]: row for row in results["summary"]["brier_table"]}
    for m in methods:
        values = [r["splits"]["unseen"].get("brier_stop") for r in evals if r["method"] == m]
        if not METHODS[m].has_brier:
            assert brier_rows[m]["unseen"] is None
            continue
        mean, std, n = brier_rows[m]["unseen"]
        assert mean == pytest.approx(np.mean(values)) and std == pytest.approx(np.std(values, ddof=1)) and n == 3
    csv_lines = (run / "brier_table.csv").read_text().splitlines()
    assert csv_lines[0].startswith("metric,method,display,group,val_seen_mean")
    assert len(csv_lines) == 1 + len(methods)
    # the Wilcoxon test pairs RNN-TDQC with RNN-BCE over the three evaluation seeds
    tests = [t for t in results["summary"]["paired_tests"] if t["metric"] == "brier_stop" and t["split"] == "unseen"]
    assert [(t["method"], t["twin"], t["n"]) for t in tests] == [("RNN-TDQC", "RNN-BCE", 3)]
    assert "Wilcoxon" in (run / "report.md").read_text()
    assert out["hparams"] == results["hparams"]


def test_failed_fraction_ablation_trains_on_fewer_failures(tmp_path):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "experiment=failed_fraction", "methods=[constant,RNN-TDQC]",
                      "ablation.failed_methods=[RNN-TDQC]", "ablation.failed_fractions=[1.0,0.3]",
                      "seeds.tuning=[]", "seeds.eval=[1,2]")
    out = offline_calibrate.run(cfg)
    jobs = out["jobs"]["eval"]
    full = {r["seed"]: r for r in jobs if r["method"] == "RNN-TDQC" and r["variant"] is None}
    cut = {r["seed"]: r for r in jobs if r["variant"] == "failed_fraction=0.3"}
    assert sorted(cut) == [1, 2] and all(r["method"] == "RNN-TDQC" for r in cut.values())
    for seed in (1, 2):
        n_full, rate_full = full[seed]["num_train_episodes"], full[seed]["train_success_rate"]
        n_fail = round(n_full * (1 - rate_full))
        assert cut[seed]["num_train_episodes"] == n_full - n_fail + round(0.3 * n_fail)
    assert "Failed-episode ablation" in (tmp_path / "run" / "report.md").read_text()
    assert [row["fraction"] for row in out["summary"]["failed_fraction_table"]] == [1.0, 0.3]


def test_unknown_method_stops_before_training(tmp_path, no_training):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "methods=[RNN-TDQC,RNN-TQDC]")
    with pytest.raises(ValueError, match=r"unknown method name\(s\) \['RNN-TQDC'\]; known methods are"):
        offline_calibrate.run(cfg)
    assert resolve_methods(["Max prob.", "rnn-tdqc"])[0].name == "max_prob"


def test_invalid_dataset_stops_before_training(tmp_path, no_training):
    td = HiddenProgressTask(num_tasks=3).sample(30, seed=0)
    td["features"][5, 0] = float("nan")
    folder = tmp_path / "broken"
    td.memmap(folder / "data")
    (folder / "metadata.json").write_text(json.dumps({"format_version": 1}))
    cfg = compose_cfg(tmp_path, *SMALL, "dataset=path", f"dataset.path={folder}")
    with pytest.raises(ValueError, match=r"fails the trajectory contract: .*'features': NaN or inf in episode .*rebuild"):
        offline_calibrate.run(cfg)


def test_missing_signal_names_the_methods_key(tmp_path, no_training):
    td = HiddenProgressTask(num_tasks=3).sample(30, seed=0).exclude("token_entropy")
    from torchrl_tdqc.data import save_dataset

    folder = save_dataset(td, tmp_path / "ds")
    cfg = compose_cfg(tmp_path, *SMALL, "dataset=path", f"dataset.path={folder}", "methods=[avg_entropy]")
    with pytest.raises(ValueError, match=r"'token_entropy': missing"):
        offline_calibrate.run(cfg)


def test_too_few_tasks_stops_before_training(tmp_path, no_training):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "dataset.num_tasks=1")
    with pytest.raises(ValueError, match=r"has 1 task\(s\) .*needs at least 2"):
        offline_calibrate.run(cfg)


def test_overlapping_seeds_stop_before_training(tmp_path, no_training):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "seeds.tuning=[0,1]", "seeds.eval=[1,2]")
    with pytest.raises(ValueError, match=r"seeds \[1\] are both tuning and evaluation seeds"):
        offline_calibrate.run(cfg)


def test_offline_without_cache_stops_before_building(tmp_path, no_training):
    cfg = compose_cfg(tmp_path, "logger=none", "offline=true")
    with pytest.raises(FileNotFoundError, match=r"offline=true and there is no cached mt10 dataset .*collect_rollouts"):
        offline_calibrate.run(cfg)
    home = tmp_path / "home"
    assert not (home / "policies").exists() and not (home / "demos").exists()


def test_ci_experiment_uses_two_tasks():
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        cfg = compose("offline_calibrate", overrides=["experiment=ci", "run_dir=/tmp/unused"])
    assert cfg.dataset.kind == "metaworld" and len(cfg.dataset.tasks) == 2
    assert not set(cfg.seeds.tuning) & set(cfg.seeds.eval)
    resolve_methods(cfg.methods)


@pytest.mark.slow
def test_ray_launcher_gives_the_local_numbers(tmp_path):
    pytest.importorskip("ray")
    common = [*SYNTHETIC, *[o for o in SMALL if not o.startswith("launcher.")], "logger=none",
              "methods=[constant,avg_prob,SAFE-MLP,RNN-TDQC]", "seeds.tuning=[0]", "seeds.eval=[1,2]",
              "tuning.grid.lr=[0.001,0.01]"]
    local = offline_calibrate.run(compose_cfg(tmp_path / "local", *common, "launcher=local", "launcher.num_workers=1"))
    ray_run = offline_calibrate.run(compose_cfg(tmp_path / "ray", *common, "launcher=ray", "launcher.num_cpus=2"))
    import ray

    assert not ray.is_initialized()  # the launcher shut down the instance it started

    def strip(job):
        return {k: v for k, v in job.items() if k != "seconds"}

    for phase in ("tune", "eval"):
        assert [strip(j) for j in local["jobs"][phase]] == [strip(j) for j in ray_run["jobs"][phase]]
    assert local["hparams"] == ray_run["hparams"]
    assert local["summary"]["brier_table"] == ray_run["summary"]["brier_table"]


@pytest.mark.slow
def test_ray_launcher_runs_the_paper_width_config_with_the_local_numbers(tmp_path):
    """experiment=paper_widths as a cluster runs it, cut to one epoch, two seeds and three methods."""
    pytest.importorskip("ray")
    common = [*SYNTHETIC, "experiment=paper_widths", "logger=none", "progress=false",
              "methods=[constant,SAFE-MLP-TDQC,RNN-TDQC]", "seeds.tuning=[0]", "seeds.eval=[1]",
              "tuning.grid.lr=[0.001,0.003]", "train.epochs=1", "train.patience=1"]
    local = offline_calibrate.run(compose_cfg(tmp_path / "local", *common, "launcher=local", "launcher.num_workers=1"))
    ray_run = offline_calibrate.run(compose_cfg(tmp_path / "ray", *common, "launcher=ray", "launcher.num_cpus=2"))
    # the paper's widths, batch and class weights reached the jobs
    train = ray_run["config"]["train"]
    assert train["model"] == {"rnn_hidden": 256, "safe_hidden": 256, "mlp_hidden": 256, "head_hidden": 512}
    assert (train["batch_episodes"], train["class_weights"]) == (64, "balanced")
    assert len(ray_run["jobs"]["tune"]) == 4 and len(ray_run["jobs"]["eval"]) == 3

    def strip(job):
        return {k: v for k, v in job.items() if k != "seconds"}

    for phase in ("tune", "eval"):
        assert [strip(j) for j in local["jobs"][phase]] == [strip(j) for j in ray_run["jobs"][phase]]
    assert local["summary"]["brier_table"] == ray_run["summary"]["brier_table"]


def test_local_worker_processes_give_the_in_process_numbers(tmp_path):
    common = [*SYNTHETIC, *[o for o in SMALL if not o.startswith("launcher.")], "logger=none",
              "methods=[running_avg_prob,SAFE-MLP-TDQC,RNN-BCE]", "seeds.tuning=[]", "seeds.eval=[1,2]"]
    single = offline_calibrate.run(compose_cfg(tmp_path / "one", *common, "launcher.num_workers=1"))
    pool = offline_calibrate.run(compose_cfg(tmp_path / "two", *common, "launcher.num_workers=2"))
    strip = lambda job: {k: v for k, v in job.items() if k != "seconds"}  # noqa: E731
    assert [strip(j) for j in single["jobs"]["eval"]] == [strip(j) for j in pool["jobs"]["eval"]]


def test_monte_carlo_target_is_torchrl_td1(tmp_path):
    """The BCE baselines' TD(lambda = 1) recursion gives TorchRL's TD1 loss exactly."""
    from torchrl.objectives.utils import ValueEstimators

    from torchrl_tdqc.experiment.methods import build_loss, build_predictor
    from torchrl_tdqc.objectives import TDQCLoss

    padded = to_padded_episodes(HiddenProgressTask(num_tasks=3, top_k=5).sample(24, seed=3))
    for name in ("RNN-BCE", "SAFE-RNN", "SAFE-MLP-BCE"):
        spec = METHODS[name]
        torch.manual_seed(0)
        net = build_predictor(spec, padded[spec.in_key].shape[2:], {"rnn_hidden": 8, "safe_hidden": 8,
                                                                    "mlp_hidden": 8, "head_hidden": 8})
        ours = build_loss(spec, net, class_weights="balanced")
        reference = TDQCLoss(net, loss_function="bce", class_weights="balanced", delay_value=False)
        reference.make_value_estimator(ValueEstimators.TD1, gamma=1.0)
        a, b = ours(padded.clone()), reference(padded.clone())
        assert float(a["loss_value"].detach()) == pytest.approx(float(b["loss_value"].detach()), rel=1e-6)
        assert float(a["target_mean"]) == pytest.approx(float(b["target_mean"]), rel=1e-6)


def test_cross_suite_adds_a_column_evaluated_on_the_whole_second_set(tmp_path):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "experiment=cross_suite", "methods=[constant,RNN-BCE,RNN-TDQC]",
                      "seeds.tuning=[]", "seeds.eval=[1,2]")
    out = offline_calibrate.run(cfg)
    cross = out["dataset"]["cross"]["mt5x"]
    assert cross != out["dataset"]["path"]
    td, _ = load_dataset(cross)
    n_cross = len(td["episode"].unique())
    for job in out["jobs"]["eval"]:
        assert job["splits"]["cross:mt5x"]["num_episodes"] == n_cross
    row = next(r for r in out["summary"]["brier_table"] if r["method"] == "RNN-TDQC")
    assert row["cross:mt5x"][2] == 2
    assert "Cross-suite mt5x" in (tmp_path / "run" / "brier_table.md").read_text()


def test_cross_suite_of_a_dataset_folder_stops_before_training(tmp_path, no_training):
    from torchrl_tdqc.data import save_dataset

    folder = save_dataset(HiddenProgressTask(num_tasks=3).sample(30, seed=0), tmp_path / "ds")
    cfg = compose_cfg(tmp_path, *SMALL, "dataset=path", f"dataset.path={folder}", "cross_suite=mt5x")
    with pytest.raises(ValueError, match=r"cross_suite='mt5x' needs dataset=mt10 .* or dataset=synthetic"):
        offline_calibrate.run(cfg)


def _record_anchored(monkeypatch) -> dict:
    """Wraps ``jobs._score_sets`` for the level-anchored methods; returns ``{method: {"raw", "prob",
    "fail", "arrays"}}``, each ``{set name: array}``: what the anchor was given (the network's own
    P(success), its scorer's ``inner``), what the anchored scorer returned, and the sets' episode
    arrays, from the last call per method."""
    import torchrl_tdqc.experiment.jobs as jobs

    calls = {}
    real = jobs._score_sets

    def spy(method, scorer, sets):
        out = real(method, scorer, sets)
        if getattr(method, "post_steps", ()):
            raw = {k: scorer.inner(padded, other_suite=k.startswith("cross:")).success_prob
                   for k, (padded, _) in sets.items()}
            calls[method.name] = {"raw": raw,
                                  "prob": {k: v.success_prob for k, v in out.items()},
                                  "fail": {k: v.failure_score for k, v in out.items()},
                                  "arrays": {k: arrays for k, (_, arrays) in sets.items()}}
        return out

    monkeypatch.setattr(jobs, "_score_sets", spy)
    return calls


def test_a_cross_suite_run_reads_the_second_suites_tasks_as_tasks_not_trained_on(tmp_path, monkeypatch):
    from torchrl_tdqc.experiment.reference import fit_first_step_reference, fit_task_rate_reference

    calls = _record_anchored(monkeypatch)
    methods = "[first_step_logistic,task_rate_entropy,RNN-TDQC-anchored]"
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "experiment=cross_suite", f"methods={methods}",
                      "seeds.tuning=[]", "seeds.eval=[1]")
    out = offline_calibrate.run(cfg)
    cross_td, _ = load_dataset(out["dataset"]["cross"]["mt5x"])
    main_td, _ = load_dataset(out["dataset"]["path"])
    split = split_by_task(main_td, 1, **cfg.split)
    train, cross = to_padded_episodes(split.train), to_padded_episodes(cross_td)
    y, tasks = cross["success"][:, 0, 0].numpy(), cross["task_id"][:, 0].numpy()
    assert set(tasks.tolist()) & set(split.seen_tasks)   # the ids collide: the case this is about
    evals = {r["method"]: r["splits"]["cross:mt5x"] for r in out["jobs"]["eval"]}
    # the references: every task of the other suite is one they were not fitted on
    for method, predict in (("first_step_logistic", fit_first_step_reference("logistic", "features", train, seed=1)),
                            ("task_rate_entropy", fit_task_rate_reference("token_entropy", train))):
        as_unseen, as_seen = (predict(cross, other_suite=flag)[:, 0] for flag in (True, False))
        assert np.abs(as_seen - as_unseen).max() > 0.1, method   # read as this suite's tasks, they differ
        assert evals[method]["brier_stop"] == pytest.approx(brier_score_loss(y, as_unseen), abs=1e-7), method
        assert evals[method]["brier_stop"] != pytest.approx(brier_score_loss(y, as_seen), abs=1e-5), method
    # the anchored predictor: each cross task's mean at its own stop time is the line's guess
    guess = fit_task_rate_reference("token_entropy", train)(cross, other_suite=True)[:, 0]
    prob, arrays = (calls["RNN-TDQC-anchored"][key]["cross:mt5x"] for key in ("prob", "arrays"))
    assert (arrays["task_id"] == tasks).all()
    lengths = arrays["mask"].sum(1)
    for k in np.unique(tasks):
        rows = np.flatnonzero(tasks == k)
        at_stop = prob[rows, lengths[rows].min() - 1]
        assert float(at_stop.mean()) == pytest.approx(float(guess[rows[0]]), abs=1e-4), k


@pytest.fixture(scope="module")
def level_run(tmp_path_factory):
    """One small protocol run of RNN-TDQC and its four level variants, with what the level anchor saw
    and returned per method: ``(out, calls)`` (see :func:`_record_anchored`). Shared because each
    run trains the network again (tuning grid and eval seed)."""
    tmp = tmp_path_factory.mktemp("level_run")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TORCHRL_TDQC_HOME", str(tmp / "home"))
        mp.setenv("WANDB_MODE", "offline")
        calls = _record_anchored(mp)
        cfg = compose_cfg(tmp, *SYNTHETIC, *SMALL, "methods=[RNN-TDQC,RNN-TDQC-anchored,RNN-TDQC-online,RNN-TDQC-online-slope,RNN-TDQC-crossfit]",
                          "seeds.tuning=[0]", "seeds.eval=[1]")
        out = offline_calibrate.run(cfg)
    return out, calls


def test_the_level_anchored_predictor_is_rnn_tdqc_with_each_task_at_its_level(level_run):
    out, _ = level_run
    assert out["hparams"]["RNN-TDQC-anchored"] == out["hparams"]["RNN-TDQC"]
    jobs = {r["method"]: r for r in out["jobs"]["eval"]}
    plain, anchored = (jobs[m]["splits"] for m in ("RNN-TDQC", "RNN-TDQC-anchored"))
    for name in ("val_seen", "unseen"):
        # the same network (same job seed), moved by one monotone map per task: the same order within a task
        assert anchored[name]["roc_auc_task_mean_at_time"] == pytest.approx(plain[name]["roc_auc_task_mean_at_time"],
                                                                            abs=1e-12)
    # the level moved (each task's mean at stop time is set by tests/test_reference.py's shift)
    assert anchored["val_seen"]["brier_stop"] != plain["val_seen"]["brier_stop"]


def _assert_ranks_at_the_anchored_level(out: dict, calls: dict, method: str) -> None:
    """A level variant of RNN-TDQC-anchored: its hyperparameters, its network's raw output, its failure
    score, and so its ROC-AUC (within tasks and pooled) and conformal bands, on every split."""
    assert out["hparams"][method] == out["hparams"]["RNN-TDQC-anchored"]
    mine, anchored = calls[method], calls["RNN-TDQC-anchored"]
    evals = {r["method"]: r["splits"] for r in out["jobs"]["eval"]}
    for name in ("val_seen", "unseen"):
        np.testing.assert_array_equal(mine["raw"][name], anchored["raw"][name])   # one network, RNN-TDQC's
        np.testing.assert_array_equal(mine["fail"][name], anchored["fail"][name])
        for key in ("roc_auc_task_mean_at_time", "roc_auc"):
            assert evals[method][name][key] == evals["RNN-TDQC-anchored"][name][key], (method, name, key)
    bands = {r["method"]: r["conformal"] for r in out["jobs"]["eval"]}
    assert bands[method] == bands["RNN-TDQC-anchored"]


def test_the_online_level_predictor_moves_its_probability_with_the_outcomes_and_ranks_at_the_anchored_level(level_run):
    out, calls = level_run
    _assert_ranks_at_the_anchored_level(out, calls, "RNN-TDQC-online")
    (anchored, sets, fail_a), (raw_o, online) = (
        [calls["RNN-TDQC-anchored"][key] for key in ("prob", "arrays", "fail")],
        [calls["RNN-TDQC-online"][key] for key in ("raw", "prob")])
    for name in ("val_seen", "unseen"):
        # the failure score both share is the anchored level's (one minus the anchored probability)
        np.testing.assert_allclose(fail_a[name], 1.0 - anchored[name], atol=0)
        z_raw, z_on = (np.log(p / (1 - p)) for p in (np.clip(raw_o[name], 1e-6, 1 - 1e-6), online[name]))
        offset = (z_on - z_raw)[sets[name]["mask"]]
        tasks = sets[name]["task_id"]
        for k in np.unique(tasks):
            rows = np.flatnonzero(tasks == k)
            # the first episode played gets the anchored level's offset (the prior centre) ...
            np.testing.assert_allclose(online[name][rows[0]], anchored[name][rows[0]], atol=1e-9)
            # ... and one offset a step-constant episode; later episodes move with the outcomes before them
            per_episode = (z_on - z_raw)[rows]
            np.testing.assert_allclose(per_episode, per_episode[:, :1].repeat(per_episode.shape[1], 1), atol=1e-6)
            assert np.ptp(per_episode[:, 0]) > 1e-3
        assert np.isfinite(offset).all()
    brier = {m: r["splits"]["unseen"]["brier_stop"] for m, r in
             ((r["method"], r) for r in out["jobs"]["eval"])}
    assert brier["RNN-TDQC-online"] != brier["RNN-TDQC-anchored"]


def test_the_online_slope_predictor_is_the_online_level_learner_with_a_slope_and_ranks_at_the_anchored_level(
        level_run):
    from torchrl_tdqc.metrics.indexing import time_indices
    from torchrl_tdqc.task_level import online_task_levels

    out, calls = level_run
    _assert_ranks_at_the_anchored_level(out, calls, "RNN-TDQC-online-slope")
    mine, offset_only, anchored = calls["RNN-TDQC-online-slope"], calls["RNN-TDQC-online"], calls["RNN-TDQC-anchored"]
    for name in ("val_seen", "unseen"):
        arrays, raw = mine["arrays"][name], mine["raw"][name]
        tasks = arrays["task_id"]
        # the prior centre both learners start from is the anchored offset, which the first episode
        # of each task gets; recovered from the anchored output at each task's first step
        rows0 = [np.flatnonzero(tasks == k)[0] for k in np.unique(tasks)]
        np.testing.assert_allclose(mine["prob"][name][rows0], anchored["prob"][name][rows0], atol=1e-9)
        z = np.log(np.clip(raw, 1e-6, 1 - 1e-6) / (1 - np.clip(raw, 1e-6, 1 - 1e-6)))
        za = np.log(anchored["prob"][name] / (1 - anchored["prob"][name]))
        centres = {int(k): float((za - z)[np.flatnonzero(tasks == k)[0], 0]) for k in np.unique(tasks)}
        # replaying the learners on the job's arrays gives the job's outputs, at the spec's priors
        read = time_indices(arrays["mask"].sum(1), tasks, "stop", None, "test: ", "project")
        np.testing.assert_allclose(online_task_levels(raw, tasks, read, arrays["success"], prior_std=1.0,
                                                      prior_shift=centres), offset_only["prob"][name], atol=1e-7)
        np.testing.assert_allclose(online_task_levels(raw, tasks, read, arrays["success"], prior_std=1.0,
                                                      prior_shift=centres, slope_std=1.0), mine["prob"][name], atol=1e-7)
        # and the slope moved: the probabilities are not the offset-only learner's
        assert not np.allclose(mine["prob"][name], offset_only["prob"][name], atol=1e-4)


def test_the_cross_fitted_level_predictor_gives_each_fold_of_a_task_its_own_level_and_ranks_at_the_anchored_one(
        level_run):
    out, calls = level_run
    _assert_ranks_at_the_anchored_level(out, calls, "RNN-TDQC-crossfit")
    anchored, crossfit = calls["RNN-TDQC-anchored"], calls["RNN-TDQC-crossfit"]
    evals = {r["method"]: r["splits"] for r in out["jobs"]["eval"]}
    for name in ("val_seen", "unseen"):
        raw = np.clip(crossfit["raw"][name], 1e-6, 1 - 1e-6)
        offset = np.log(crossfit["prob"][name] / (1 - crossfit["prob"][name])) - np.log(raw / (1 - raw))
        tasks = anchored["arrays"][name]["task_id"]
        for k in np.unique(tasks):
            rows = np.flatnonzero(tasks == k)
            np.testing.assert_allclose(offset[rows], offset[rows, :1].repeat(offset.shape[1], 1), atol=1e-6)
            # one fitted level per fold (5 folds), and not the anchored level for all of them
            levels = np.unique(offset[rows, 0].round(9))
            assert 1 < len(levels) <= 5, (name, k, levels)
    assert evals["RNN-TDQC-crossfit"]["unseen"]["brier_stop"] not in (
        evals["RNN-TDQC-anchored"]["unseen"]["brier_stop"], evals["RNN-TDQC-online"]["unseen"]["brier_stop"])


def test_conformal_example_is_a_failure_the_band_stops():
    from torchrl_tdqc.experiment.evaluation import conformal_metrics

    rng = np.random.default_rng(0)
    T = 30
    mask = np.ones((80, T), dtype=bool)
    calibration = {"mask": mask, "success": np.ones(80, dtype=np.int64)}
    calibration_score = rng.uniform(0.0, 0.4, (80, T))
    # test episode 0 fails below every band; episode 1 fails and crosses it at step 12
    test_score = rng.uniform(0.0, 0.3, (4, T))
    test_score[1, 12:] = 0.95
    test = {"mask": np.ones((4, T), dtype=bool), "success": np.array([0, 0, 1, 1]),
            "episode": np.array([10, 11, 12, 13]), "task_id": np.zeros(4, dtype=np.int64)}
    out = conformal_metrics(calibration_score, calibration, test_score, test, alphas=[0.2], fit_fraction=0.5,
                            seed=0, example_alpha=0.2)
    example = out.example
    assert example.episode == 11 and example.success == 0
    assert example.stopped_at == 12
    assert example.failure_score[example.stopped_at] > example.band[example.stopped_at]

    # no failure crosses: the first failed episode, marked as never stopped
    test_score[1, 12:] = 0.0
    out = conformal_metrics(calibration_score, calibration, test_score, test, alphas=[0.2], fit_fraction=0.5,
                            seed=0, example_alpha=0.2)
    assert out.example.episode == 10 and out.example.stopped_at is None


def _informed_dataset(tmp_path: Path) -> Path:
    """Synthetic episodes whose ``"features"`` carry the outcome (plus noise) at every step."""
    from torchrl_tdqc.data import save_dataset

    td = HiddenProgressTask(num_tasks=4).sample(240, seed=0)
    generator = torch.Generator().manual_seed(0)
    label = td["success"].reshape(-1, 1)
    noise = torch.randn(td["features"].shape, generator=generator)
    td.set("features", noise + 4.0 * label * torch.ones_like(td["features"][:1]))
    return save_dataset(td, tmp_path / "informed")


def test_within_task_metrics_see_signal_and_the_reference_matches_sklearn(tmp_path):
    folder = _informed_dataset(tmp_path)
    methods = ["constant", "first_step_logistic", "task_rate_entropy", "SAFE-MLP-BCE"]
    cfg = compose_cfg(tmp_path, *SMALL, "dataset=path", f"dataset.path={folder}", f"methods=[{','.join(methods)}]",
                      "seeds.tuning=[]", "seeds.eval=[1,2]", "train.epochs=6", "train.model.mlp_hidden=16")
    out = offline_calibrate.run(cfg)
    evals = {(r["seed"], r["method"]): r for r in out["jobs"]["eval"]}
    td, _ = load_dataset(folder)
    for seed in (1, 2):
        split = split_by_task(td, seed, **cfg.split)
        train, val = to_padded_episodes(split.train), to_padded_episodes(split.val_seen)
        # the reference, recomputed directly: one standardised logistic regression per seen task on step 0
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        aucs = []
        for k in split.seen_tasks:
            tr, va = train["task_id"][:, 0] == k, val["task_id"][:, 0] == k
            y_va = val["success"][va, 0, 0].numpy()
            if y_va.min() == y_va.max():
                continue
            clf = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=2000))
            clf.fit(train["features"][tr, 0].numpy(), train["success"][tr, 0, 0].numpy())
            aucs.append(roc_auc_score(1 - y_va, 1 - clf.predict_proba(val["features"][va, 0].numpy())[:, 1]))
        seen = evals[(seed, "first_step_logistic")]["splits"]["val_seen"]
        assert seen["roc_auc_task_mean"] == pytest.approx(np.mean(aucs), abs=1e-9)
        # given the outcome-relevant input, both the reference and a learned predictor find it within tasks
        assert seen["roc_auc_task_mean"] > 0.97
        assert evals[(seed, "SAFE-MLP-BCE")]["splits"]["val_seen"]["roc_auc_task_mean"] > 0.95
        for method in ("first_step_logistic", "SAFE-MLP-BCE"):
            for name in ("val_seen", "unseen"):
                assert evals[(seed, method)]["splits"][name]["brier_skill_task"] > 0.5, (method, name)
        # the constant predictor knows nothing within a task: chance ROC-AUC, no skill over the oracle rate
        constant = evals[(seed, "constant")]["splits"]
        assert constant["unseen"]["roc_auc_task_mean"] == pytest.approx(0.5)
        assert constant["unseen"]["brier_skill_task"] <= 0.0
        # the task-rate reference is a constant per task: chance within tasks, a seen task's training
        # rate exactly (skill 0), and on unseen tasks no better than their oracle rate
        level = evals[(seed, "task_rate_entropy")]["splits"]
        for name in ("val_seen", "unseen"):
            assert level[name]["roc_auc_task_mean_at_time"] == pytest.approx(0.5)
        assert level["val_seen"]["brier_skill_task"] == pytest.approx(0.0, abs=1e-6)  # float32 rates in the job
        assert level["unseen"]["brier_skill_task"] <= 0.0
    run = tmp_path / "run"
    for name in ("brier_skill_task_table.md", "pooled_vs_within_task.md", "roc_auc_task_mean_table.md"):
        assert (run / name).is_file(), name
    side = (run / "pooled_vs_within_task.md").read_text()
    assert "Step-0 features, logistic regression" in side and "Brier skill over task rate" in side
    assert "pooled_vs_within_task" in out["summary"] and "brier_skill_task_table" in out["summary"]
    # the within-task columns read the failure score at T_k (the project's readout); the other
    # readouts are beside them, and max_so_far gives back the running-max numbers
    summary = out["summary"]
    assert summary["within_task_readout"] == "at_time"
    # back from results.json's plain form (its quantile tables, keyed by strings there, left out)
    results = [JobResult(**{k: v for k, v in job.items() if k not in ("conformal", "splits")},
                         splits={name: {k: v for k, v in split.items() if k not in ("brier_q", "ece_q")}
                                 for name, split in job["splits"].items()})
               for job in out["jobs"]["eval"]]
    names = [row["method"] for row in summary["roc_auc_task_mean_table"]]
    for readout, key in (("at_time", "roc_auc_task_mean_at_time"), ("max_so_far", "roc_auc_task_mean"),
                         ("smoothed", "roc_auc_task_mean_smoothed")):
        _, other, files = build_report(results, methods=names, splits=["val_seen", "unseen"], pairs=[],
                                       within_task_readout=readout)
        for row, side in zip(other["roc_auc_task_mean_table"], other["pooled_vs_within_task"]):
            per_seed = [job["splits"]["val_seen"][key] * 100 for job in out["jobs"]["eval"] if job["method"] == row["method"]]
            assert row["val_seen"][0] == pytest.approx(np.mean(per_seed)), (readout, row["method"])
            assert side["val_seen:roc_auc_task_mean"] == row["val_seen"]
        assert other["roc_auc_task_mean_by_readout"][readout] == other["roc_auc_task_mean_table"]
        assert READOUT_WORDS[readout] in files["roc_auc_task_mean_table.md"]
    with pytest.raises(ValueError, match=r"within_task_readout='last'; expected one of"):
        build_report(results, methods=names, splits=["val_seen"], pairs=[], within_task_readout="last")


def test_early_stopping_can_select_on_the_within_task_roc_auc(tmp_path):
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "logger=none", "methods=[RNN-TDQC,SAFE-MLP]", "seeds.tuning=[]",
                      "seeds.eval=[1]", "train.select_by=roc_auc_task_mean")
    out = offline_calibrate.run(cfg)
    for job in out["jobs"]["eval"]:
        training = job["training"]
        assert training["selected_by"] == "val_seen roc_auc_task_mean"
        # the restored weights are the best epoch's: their val-seen within-task ROC-AUC is the recorded best
        assert training["best_val"] == pytest.approx(job["splits"]["val_seen"]["roc_auc_task_mean"])
    bad = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "logger=none", "methods=[RNN-TDQC]", "seeds.tuning=[]",
                      "seeds.eval=[1]", "train.select_by=accuracy")
    with pytest.raises(ValueError, match=r"train.select_by='accuracy'; expected null"):
        offline_calibrate.run(bad)


def test_graded_suite_knobs_reach_the_dataset_key(tmp_path, no_training):
    cfg = compose_cfg(tmp_path, "logger=none", "dataset=mt10_graded", "offline=true")
    with pytest.raises(FileNotFoundError) as err:
        offline_calibrate.run(cfg)
    # the deployment noise and the per-task demonstration counts are in the cache key
    assert "-obsnoise0.01-by-mt10-n5-" in str(err.value) and "door-open1" in str(err.value)


def test_task_input_appends_the_task_one_hot(tmp_path):
    from torchrl_tdqc.experiment.jobs import _padded
    from torchrl_tdqc.experiment.methods import task_onehot

    td = HiddenProgressTask(num_tasks=3).sample(12, seed=0)
    spec = METHODS["RNN-TDQC"]
    plain = _padded(td, spec)
    x = plain["token_probs"].clone()
    informed = task_onehot(plain, spec.in_key, 3)
    assert informed["token_probs"].shape == (*x.shape[:2], x.shape[2] * x.shape[3] + 3)
    assert torch.equal(informed["token_probs"][..., :-3], x.flatten(2))
    assert torch.equal(informed["token_probs"][..., -3:].argmax(-1), plain["task_id"])
    assert torch.equal(plain["token_probs"], x)   # the job's episodes are left as they were
    assert (task_onehot(plain, spec.in_key, 3, other_suite=True)["token_probs"][..., -3:] == 0).all()
    assert task_onehot(plain, spec.in_key, 0) is plain
    cfg = compose_cfg(tmp_path, *SYNTHETIC, *SMALL, "logger=none", "methods=[RNN-TDQC,SAFE-MLP-BCE]",
                      "seeds.tuning=[]", "seeds.eval=[1]", "train.task_input=true")
    out = offline_calibrate.run(cfg)
    assert {j["method"] for j in out["jobs"]["eval"]} == {"RNN-TDQC", "SAFE-MLP-BCE"}
