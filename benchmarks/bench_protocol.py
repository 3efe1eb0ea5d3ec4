"""(seed, method) jobs per minute (selection-only early stopping against the full split metrics) and the
projected time of the protocol's configs.

    python benchmarks/bench_protocol.py                                   # synthetic, 500-step episodes
    python benchmarks/bench_protocol.py --dataset $TORCHRL_TDQC_HOME/datasets/<an mt10 dataset> \
        --epochs-from <a finished offline_calibrate run>/results.json

Part 1. Every epoch a learned method's job scores its val-seen episodes to decide when to stop.
The library computes only the metric it selects on (``torchrl_tdqc.experiment.evaluation.SelectionScore``:
the Brier at stop time, or a ROC-AUC, from indices built once per job); before, every epoch ran
the whole ``split_metrics`` (ECE at every quantile, the Brier decomposition, the Brier skill,
three ROC-AUC variants) to read that one number. Measured in one run, on the same jobs
(``run_job`` of the evaluation phase, one thread, CPU seconds):

- ``selection only``: the library's jobs as they are;
- ``full split metrics``: the same jobs with the early-stopping score replaced by the old one
  (``split_metrics`` every epoch, then its selection entry).

Both must stop at the same epoch with the same per-epoch validation numbers (checked and
printed); the ratio of jobs per minute is the speed-up of a job (its training is unchanged).

Part 2, the projection. The real Hydra configs are composed from ``trainers/config``
(``experiment=default``, ``seeds19``, ``paper_widths``) and their job lists built with the
protocol's own builders (``tuning_jobs``, ``select_hparams``, ``eval_jobs``), so the counts
follow the configs. One evaluation job of every method (the first evaluation seed) is timed
on ``--dataset``, in CPU seconds of one thread, with its fit's epochs timed separately:
``seconds = overhead + epochs x per-epoch`` (an epoch: its gradient steps and one val-seen
score; the overhead: split, padding, the untrained score, evaluation, the conformal band).

- default widths (``default``, ``seeds19``): the sample jobs run to completion and each job of
  a method is projected at its sample's epochs; with ``--epochs-from`` they run 2 epochs and
  every job is projected at the mean epochs run of its (phase, method) in that results.json;
- paper widths (``paper_widths``: GRU/LSTM 256, MLP 256, head 512, 64 episodes per step,
  balanced class weights, 4-point lr grid): the sample jobs run ``--paper-epochs`` epochs and
  the projection is a range, every learned job at ``patience + 1`` epochs (the earliest stop of
  a job that improves at all) up to the 300-epoch cap.

Projected wall time: the job-seconds of each phase (tuning, then evaluation) divided by the
workers, one core each, but at least the phase's longest job; for 2 cores (the local
launcher's 2 workers) and a 64-core Ray cluster (64 one-CPU tasks). Not counted: building the
dataset, the report, Ray's start-up and scheduling, two workers sharing a memory bus.

Data (default): ``HiddenProgressTask(horizons=(500,) * 4, abandon_lost=False)``: successes end
early, failures run the full 500 steps, as MetaWorld rollouts do.

Measured (2026-12-15, 2 cores shared with the lead's runs, one thread, CPU seconds; configs of
main at c521266: the default method list without the TD ablations), with the defaults
(synthetic data, ``python benchmarks/bench_protocol.py``): 121 s in all (1 min 56 s of CPU)::

    6 jobs (seeds 1,2 x RNN-TDQC,RNN-BCE,SAFE-MLP), 5 epochs each, one thread
          selection only:   16.76 jobs/min (21.5 s)
      full split metrics:   14.78 jobs/min (24.4 s)
    speed-up of a job: 1.13x; same stopping epochs and per-epoch validation numbers: True
    | config       | jobs (tune + eval) | epochs per learned job  | job-seconds | 2 cores | 64-core Ray |
    | default      | 89 (14 + 75)       | the sample's epochs run | 221         | 1.8 min | 0.5 min     |
    | seeds19      | 313 (28 + 285)     | the sample's epochs run | 734         | 6.1 min | 0.5 min     |
    | paper_widths | 341 (56 + 285)     | 31 (patience + 1)       | 17056       | 2.4 h   | 5.8 min     |
    | paper_widths | 341 (56 + 285)     | 300 (the cap)           | 161895      | 22.5 h  | 55.5 min    |

(the synthetic task's sample jobs stop early: 5-20 epochs, and it has fewer training episodes
than mt10). On the cached mt10 dataset, ``--dataset
$TORCHRL_TDQC_HOME/datasets/mt10-all-ep50-seed0-max500-... --skip-selection --epochs-from
<the seeds19 run's results.json>`` (85 s)::

    | method        | default: s/epoch | overhead s | epochs (projected) | paper: s/epoch | overhead s |
    | SAFE-RNN      | 0.82             | 0.49       | 17.5               | 6.09           | 2.97       |
    | SAFE-RNN-TDQC | 0.43             | 0.46       | 19.5               | 6.56           | 3.09       |
    | SAFE-MLP      | 0.14             | 0.40       | 10.5               | 0.90           | 0.99       |
    | SAFE-MLP-BCE  | 0.50             | 0.43       | 16.5               | 1.34           | 1.03       |
    | SAFE-MLP-TDQC | 0.25             | 0.41       | 18.4               | 1.21           | 1.22       |
    | RNN-BCE       | 1.81             | 0.51       | 9.7                | 8.54           | 4.14       |
    | RNN-TDQC      | 1.53             | 0.56       | 17.2               | 8.63           | 3.77       |
    (untrained methods: 0.3 s a job; first_step_logistic 3.6 s, first_step_forest 3.5 s)
    | config       | jobs (tune + eval) | epochs per learned job | job-seconds | 2 cores  | 64-core Ray |
    | default      | 89 (14 + 75)       | mean epochs run        | 665         | 5.5 min  | 1.0 min     |
    | seeds19      | 313 (28 + 285)     | mean epochs run        | 2168        | 18.1 min | 1.0 min     |
    | paper_widths | 341 (56 + 285)     | 31 (patience + 1)      | 28483       | 4.0 h    | 9.8 min     |
    | paper_widths | 341 (56 + 285)     | 300 (the cap)          | 270104      | 37.5 h   | 1.5 h       |

Against the run on the same machine: ``experiment=seeds19`` measured 2029 job-seconds, 17 min
19 s (the projection is 7% high: some samples shared the cores; an earlier run of this
script, with the TD ablations still in the list, projected 3426 job-seconds for the 3544
measured). A paper-width recurrent job costs 3-4.5 minutes at 31 epochs and 30-43 minutes at
300 on one core (LSTM-256 / GRU-256); on 64 cores the 300-epoch run is bound by the longest
job of each phase (tuning, then evaluation: 2 x ~43 min).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import envs.configs  # noqa: F401  (registers the trainer schemas hydra composes)
import torchrl_tdqc.experiment.methods as methods
from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.evaluation import SelectionScore, cumulative_score, split_metrics
from torchrl_tdqc.experiment.jobs import Job, dataset_cache_clear, run_job
from torchrl_tdqc.experiment.methods import resolve_methods
from torchrl_tdqc.experiment.protocol import eval_jobs, select_hparams, tuning_jobs

CONFIG_DIR = Path(__file__).resolve().parents[1] / "trainers" / "config"


class FullMetricsScore(SelectionScore):
    """The early-stopping score as it was: every number of ``split_metrics``, then the selected one."""

    def __init__(self, *, metric: str, has_brier: bool, arrays) -> None:
        super().__init__(metric=metric, has_brier=has_brier, arrays=arrays)
        self._arrays = arrays

    def __call__(self, state_value: torch.Tensor, val) -> float:
        value = state_value.reshape(val.batch_size)
        quantiles = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
        if self.has_brier:
            prob = value.double().numpy()
            metrics = split_metrics(prob, 1.0 - prob, self._arrays, quantiles=quantiles)
        else:
            metrics = split_metrics(None, cumulative_score(value, val).double().numpy(), self._arrays,
                                    quantiles=quantiles)
        chosen = self.metric.loss(self.metric.of(metrics))
        return math.inf if math.isnan(chosen) else float(chosen)


def selection_vs_full(path: str, args) -> None:
    """Part 1: early stopping on the selection metric alone against the full split metrics, same jobs."""
    # patience > epochs: every job runs every epoch, so both sides score the same number of epochs
    train = dict(epochs=args.epochs, patience=args.epochs + 1, batch_episodes=16, weight_decay=0.01,
                 target_update_interval=2, grad_clip=1.0, class_weights=None,
                 model=dict(rnn_hidden=32, safe_hidden=32, mlp_hidden=64, head_hidden=32))
    evaluation = dict(quantiles=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0], ece_bins=12, alphas=[0.3], fit_fraction=0.5)
    jobs = [Job(phase="tune", seed=int(seed), method=m, hparams={"lr": 3e-3}, dataset=path,
                split=dict(unseen_fraction=0.25, train_fraction=0.6), train=train, evaluation=evaluation)
            for seed in args.seeds.split(",") for m in args.methods.split(",")]
    run_job(jobs[0])  # load the dataset once, outside the timings

    timings, histories = {}, {}
    for name, score in (("selection only", SelectionScore), ("full split metrics", FullMetricsScore)):
        methods.SelectionScore = score  # what fit_learned builds its early-stopping score from
        start = time.process_time()
        results = [run_job(job) for job in jobs]
        timings[name] = time.process_time() - start
        histories[name] = [(r.training["best_epoch"], [h["val"] for h in r.training["history"]])
                           for r in results]
    methods.SelectionScore = SelectionScore

    same = histories["selection only"] == histories["full split metrics"]
    print(f"{len(jobs)} jobs (seeds {args.seeds} x {args.methods}), {args.epochs} epochs each, one thread")
    for name, seconds in timings.items():
        print(f"{name:>20}: {len(jobs) / seconds * 60:7.2f} jobs/min ({seconds:.1f} s)")
    print(f"speed-up of a job: {timings['full split metrics'] / timings['selection only']:.2f}x; "
          f"same stopping epochs and per-epoch validation numbers: {same}", flush=True)


def compose_experiment(name: str):
    """``trainers/config/offline_calibrate.yaml`` with ``experiment=<name>``, as the trainer composes it."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("offline_calibrate", overrides=[f"experiment={name}", "logger=none"])


def protocol_jobs(cfg, dataset: str) -> list[Job]:
    """Every job ``offline_calibrate.py`` would run for ``cfg``, from the protocol's own job builders."""
    specs = resolve_methods(list(cfg.methods))
    common = dict(dataset=dataset, split=OmegaConf.to_container(cfg.split), train=OmegaConf.to_container(cfg.train),
                  evaluation=OmegaConf.to_container(cfg.evaluation))
    grid = OmegaConf.to_container(cfg.tuning.grid) if cfg.tuning.enabled else None
    tune = tuning_jobs(specs, list(cfg.seeds.tuning), grid, **common) if grid is not None else []
    hparams, _ = select_hparams(specs, [], default={"lr": float(cfg.train.lr)})
    fractions = list(cfg.ablation.failed_fractions)
    failed = [s.name for s in resolve_methods(list(cfg.ablation.failed_methods))] if any(
        float(f) < 1.0 for f in fractions) else []
    return tune + eval_jobs(specs, list(cfg.seeds.eval), hparams, failed_fractions=fractions,
                            failed_methods=failed, **common)


@dataclass
class JobCost:
    """One sample job's cost: ``seconds = overhead + epochs * per_epoch`` (learned methods)."""

    seconds: float
    per_epoch: float = 0.0
    epochs_run: int = 0

    @property
    def overhead(self) -> float:
        return self.seconds - self.per_epoch * self.epochs_run

    def at(self, epochs: float) -> float:
        return self.overhead + epochs * self.per_epoch


def timed_job(job: Job) -> JobCost:
    """Runs ``job``; a learned method's per-epoch time is read from its fit (training + one validation).

    Times are this process's CPU seconds (one thread): on a shared machine, wall time would
    count the other processes' load.
    """
    # fit_learned (experiment.methods) calls the core's fit_predictor through its module global
    original = methods.fit_predictor
    marks: dict[str, list[float]] = {"val": [], "epoch": []}

    def fit(*args, val_score, callback, **kwargs):
        def score(net, padded):
            start = time.process_time()
            value = val_score(net, padded)
            marks["val"].append(time.process_time() - start)
            return value

        def on_epoch(record):
            marks["epoch"].append(time.process_time())
            callback(record)

        marks["start"] = [time.process_time()]
        return original(*args, val_score=score, callback=on_epoch, **kwargs)

    methods.fit_predictor = fit
    start = time.process_time()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # scikit-learn's isotonic fit on small samples
            run_job(job)
    finally:
        methods.fit_predictor = original
    seconds = time.process_time() - start
    if not marks["epoch"]:
        return JobCost(seconds=seconds)
    # the score of the untrained network, before epoch 1, is part of the overhead
    per_epoch = (marks["epoch"][-1] - marks["start"][0] - marks["val"][0]) / len(marks["epoch"])
    return JobCost(seconds=seconds, per_epoch=per_epoch, epochs_run=len(marks["epoch"]))


def sample_costs(jobs: list[Job], *, epochs: int | None) -> dict[str, JobCost]:
    """One evaluation job per method (the first evaluation seed); ``epochs`` caps a learned job's epochs."""
    costs = {}
    for job in jobs:
        if job.phase != "eval" or job.variant is not None or job.method.name in costs:
            continue
        if epochs is not None:
            train = dict(job.train, epochs=epochs, patience=epochs + 1)
            job = replace(job, train=train)
        start = time.perf_counter()
        cost = costs[job.method.name] = timed_job(job)
        print(f"  sample {job.method.name} seed {job.seed}: {cost.seconds:.1f} CPU s, {time.perf_counter() - start:.1f} s "
              f"wall ({cost.epochs_run} epochs, {cost.per_epoch:.2f} CPU s/epoch)", flush=True)
    return costs


def epochs_from(path: str) -> dict[tuple[str, str], float]:
    """Mean epochs run per (phase, method) of a finished run's ``results.json``."""
    jobs = json.loads(Path(path).read_text())["jobs"]
    runs: dict[tuple[str, str], list[int]] = {}
    for phase, rows in jobs.items():
        for row in rows:
            if row["training"].get("epochs_run") is not None:
                runs.setdefault((phase, row["method"]), []).append(int(row["training"]["epochs_run"]))
    return {key: statistics.mean(values) for key, values in runs.items()}


def project(jobs: list[Job], costs: dict[str, JobCost], epochs) -> dict[str, float]:
    """Job-seconds of ``jobs`` (``epochs(job)`` epochs each), per phase, and the longest job per phase."""
    out = {"tune": 0.0, "eval": 0.0, "longest_tune": 0.0, "longest_eval": 0.0}
    for job in jobs:
        cost = costs[job.method.name]
        seconds = cost.at(epochs(job)) if cost.epochs_run else cost.seconds
        out[job.phase] += seconds
        out[f"longest_{job.phase}"] = max(out[f"longest_{job.phase}"], seconds)
    return out


def wall(p: dict[str, float], workers: int) -> float:
    """Tuning then evaluation, each phase over ``workers`` (at least its longest job)."""
    return sum(max(p[phase] / workers, p[f"longest_{phase}"]) for phase in ("tune", "eval"))


def hms(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def projection(path: str, args) -> None:
    """Part 2: the projected time of the configs, from their own job lists and a timed sample."""
    configs = {name: compose_experiment(name) for name in ("default", "seeds19", "paper_widths")}
    jobs = {name: protocol_jobs(cfg, path) for name, cfg in configs.items()}
    measured = epochs_from(args.epochs_from) if args.epochs_from else {}
    run_job(replace(jobs["seeds19"][-1], method="constant"))  # load the dataset once, outside the timings
    print(f"\nsample jobs at the default widths ({'2 epochs' if measured else 'run to completion'}):", flush=True)
    default_costs = sample_costs(jobs["seeds19"], epochs=2 if measured else None)
    print(f"sample jobs at the paper widths ({args.paper_epochs} epoch(s), per-epoch cost):", flush=True)
    paper_costs = sample_costs(jobs["paper_widths"], epochs=args.paper_epochs)

    def default_epochs(job: Job) -> float:
        return measured.get((job.phase, job.method.name), measured.get(("eval", job.method.name),
                                                                    default_costs[job.method.name].epochs_run))

    cap, patience = int(configs["paper_widths"].train.epochs), int(configs["paper_widths"].train.patience)
    source = f"mean epochs run of {args.epochs_from}" if measured else "the sample's epochs run"
    rows = [("default", default_costs, default_epochs, source),
            ("seeds19", default_costs, default_epochs, source),
            ("paper_widths", paper_costs, lambda job: patience + 1, f"{patience + 1} (patience + 1: earliest stop)"),
            ("paper_widths", paper_costs, lambda job: cap, f"{cap} (the cap)")]
    print(f"\nper-method sample cost (one evaluation job, one thread, CPU seconds; dataset {path}):")
    print("| method | default widths: s/epoch | overhead s | epochs (projected) | paper widths: s/epoch | overhead s |")
    print("|---|---|---|---|---|---|")
    for method, cost in default_costs.items():
        paper = paper_costs[method]
        if cost.epochs_run:
            print(f"| {method} | {cost.per_epoch:.2f} | {cost.overhead:.2f} | "
                  f"{measured.get(('eval', method), cost.epochs_run):.1f} | "
                  f"{paper.per_epoch:.2f} | {paper.overhead:.2f} |")
        else:
            print(f"| {method} | - | {cost.seconds:.2f} | - | - | {paper.seconds:.2f} |")
    print("\nprojected time (CPU job-seconds over the workers, one core each; each phase at least its longest job):")
    print("| config | jobs (tune + eval) | epochs per learned job | job-seconds | 2 cores (2 workers) | "
          "64-core Ray (64 workers) |")
    print("|---|---|---|---|---|---|")
    for name, costs, epochs, label in rows:
        p = project(jobs[name], costs, epochs)
        tune = sum(j.phase == "tune" for j in jobs[name])
        print(f"| {name} | {len(jobs[name])} ({tune} + {len(jobs[name]) - tune}) | {label} | "
              f"{p['tune'] + p['eval']:.0f} | {hms(wall(p, 2))} | {hms(wall(p, 64))} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default=None, help="a dataset folder (default: a synthetic one)")
    parser.add_argument("--episodes", type=int, default=300, help="synthetic episodes")
    parser.add_argument("--methods", default="RNN-TDQC,RNN-BCE,SAFE-MLP", help="comma-separated registry names")
    parser.add_argument("--seeds", default="1,2", help="comma-separated evaluation seeds")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--epochs-from", default=None,
                        help="a results.json of offline_calibrate: its mean epochs run per method for the default "
                             "widths (the sample jobs then run 2 epochs; without it they run to completion)")
    parser.add_argument("--paper-epochs", type=int, default=1, help="epochs of each paper-width sample job")
    parser.add_argument("--skip-selection", action="store_true", help="only the projection")
    parser.add_argument("--skip-projection", action="store_true", help="only selection-only vs full split metrics")
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = args.dataset
    if path is None:
        task = HiddenProgressTask(num_tasks=4, horizons=(500,) * 4, abandon_lost=False)
        path = str(save_dataset(task.sample(args.episodes, seed=0), Path(tempfile.mkdtemp()) / "ds", {}))
    print(f"dataset: {path}", flush=True)
    started = time.perf_counter()
    if not args.skip_selection:
        selection_vs_full(path, args)
    if not args.skip_projection:
        projection(path, args)
    dataset_cache_clear()
    print(f"\nbenchmark time: {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
