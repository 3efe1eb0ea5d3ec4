"""(seed, method) jobs per minute: early stopping on the selection metric alone against the full split metrics.

    python benchmarks/bench_protocol.py                                   # synthetic, 500-step episodes
    python benchmarks/bench_protocol.py --dataset $TORCHRL_TDQC_HOME/datasets/<an mt10 dataset>

Every epoch a learned method's job scores its val-seen episodes to decide when to stop.
The library computes only the metric it selects on (``torchrl_tdqc.evaluation.SelectionScore``:
the Brier at stop time, or a ROC-AUC, from indices built once per job); before, every epoch ran
the whole ``split_metrics`` (ECE at every quantile, the Brier decomposition, the Brier skill,
three ROC-AUC variants) to read that one number. Measured in one run, on the same jobs
(``run_job`` of the evaluation phase, one thread):

- ``selection only``: the library's jobs as they are;
- ``full split metrics``: the same jobs with the early-stopping score replaced by the old one
  (``split_metrics`` every epoch, then its selection entry).

Both must stop at the same epoch with the same per-epoch validation numbers (checked and
printed); the ratio of jobs per minute is the speed-up of a job (its training is unchanged).

Data (default): ``HiddenProgressTask(horizons=(500,) * 4, abandon_lost=False)``: successes end
early, failures run the full 500 steps, as MetaWorld rollouts do.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import torch

import torchrl_tdqc.training as training
from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.evaluation import SelectionScore, cumulative_score, split_metrics
from torchrl_tdqc.jobs import Job, dataset_cache_clear, run_job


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
        chosen = metrics["brier_stop"] if self.metric == "brier" else -metrics[self.metric]
        return math.inf if math.isnan(chosen) else float(chosen)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default=None, help="a dataset folder (default: a synthetic one)")
    parser.add_argument("--episodes", type=int, default=300, help="synthetic episodes")
    parser.add_argument("--methods", default="RNN-TDQC,RNN-BCE,SAFE-MLP", help="comma-separated registry names")
    parser.add_argument("--seeds", default="1,2", help="comma-separated evaluation seeds")
    parser.add_argument("--epochs", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = args.dataset
    if path is None:
        task = HiddenProgressTask(num_tasks=4, horizons=(500,) * 4, abandon_lost=False)
        path = str(save_dataset(task.sample(args.episodes, seed=0), Path(tempfile.mkdtemp()) / "ds", {}))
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
        training.SelectionScore = score
        start = time.perf_counter()
        results = [run_job(job) for job in jobs]
        timings[name] = time.perf_counter() - start
        histories[name] = [(r.training["best_epoch"], [h["val"] for h in r.training["history"]])
                           for r in results]
    training.SelectionScore = SelectionScore
    dataset_cache_clear()

    same = histories["selection only"] == histories["full split metrics"]
    print(f"dataset: {path}\n{len(jobs)} jobs (seeds {args.seeds} x {args.methods}), {args.epochs} epochs each, "
          f"one thread")
    for name, seconds in timings.items():
        print(f"{name:>20}: {len(jobs) / seconds * 60:7.2f} jobs/min ({seconds:.1f} s)")
    print(f"speed-up of a job: {timings['full split metrics'] / timings['selection only']:.2f}x; "
          f"same stopping epochs and per-epoch validation numbers: {same}")


if __name__ == "__main__":
    main()
