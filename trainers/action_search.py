"""Value-guided test-time action search on unseen MetaWorld tasks: success against compute.

    python trainers/action_search.py                                  # default (~16 min, 2 cores)
    python trainers/action_search.py --config-name action_search_ci   # CI (< 3 min)
    python trainers/action_search.py task_group=seen seeds=[0]        # tuning, on the seen tasks
    python trainers/action_search.py predictors_from=<run> workers=2  # reuse a run's guides

The paper's Algorithm 3 and its success-versus-compute figure, on the MetaWorld stand-in:

1. build or load the cached token policy and labelled ``mt10`` dataset (the calibration
   experiment's; ``envs``), split its tasks seen/unseen with ``split_by_task``;
2. for each seed, train the guiding predictors (RNN-TDQC, RNN-BCE on ``"token_probs"``) on
   the seen tasks' training episodes, early-stopped on val-seen Brier (``fit_predictor``);
3. on every unseen task (``task_group=seen``: every seen task, for tuning), play the same
   seeded task variations with each method: greedy; temperature sampling without search;
   "probs entropy" selection; RNN-BCE- and RNN-TDQC-guided search (M candidates at
   temperature tau, one exact simulator step of lookahead each, ``search.*``); RNN-TDQC
   searching only when its predicted failure exceeds a threshold; a method's own lookahead
   depth (``RNN-TDQC/H1``); and the simulator-free ``Q-TDQC`` (``@threshold``): an
   action-conditioned Q-guide, trained per seed on the seen tasks of an off-greedy collection
   (``q_guide.*``), scores the candidates with zero simulator steps;
4. report success per task and on average (mean +- standard error over seeds) against the
   mean extra simulator steps per episode and the wall clock per decision, and an exact McNemar test of each method
   against greedy (and guide against guide, threshold against full search) on the matched
   episodes: ``results.md``, ``summary.csv``, ``episodes.csv``, ``results.json`` and
   ``success_vs_compute.png`` in the run folder.

Everything is fixed by the seeds: the split (``split.seed``), each seed's predictor
initialisation and training order, its task variations and its candidate sampling;
``workers`` only spreads the seeds' training and the (seed, task) blocks over processes.
"""
from __future__ import annotations

import json
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf
import torch
from torchrl.record.loggers import generate_exp_name

from envs.cache import cache_home
from envs.configs import validate
from envs.experiment_data import prepare_dataset
from envs.search_experiment import (
    Q_GUIDE,
    evaluate_task,
    load_inputs,
    parse_methods,
    q_guide_dataset_config,
    run_jobs,
    save_predictors,
    save_q_guide,
    seed_predictors,
)
from envs.search_report import (
    comparison_pairs,
    paired_differences,
    plot_success_vs_compute,
    results_markdown,
    summarise,
    table_markdown,
    write_csv,
)
from envs.suites import suite_tasks
from torchrl_tdqc.data import split_by_task
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.loggers import make_logger
from torchrl_tdqc.experiment.methods import METHODS


@hydra_cli(config_name="action_search")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    started = time.perf_counter()
    validate(cfg)
    methods = parse_methods(cfg.methods)
    group, workers = cfg.get("task_group", "unseen"), cfg.get("workers", 1)
    if group not in ("seen", "unseen"):
        raise ValueError(f"task_group={group!r}: expected 'unseen' (the reported tasks) or 'seen' (tuning)")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers={workers!r}: expected an int >= 1 (parallel processes)")
    seeds = [int(s) for s in cfg.seeds]
    if cfg.predictors_from is not None and not Path(str(cfg.predictors_from)).expanduser().is_dir():
        raise FileNotFoundError(f"predictors_from={cfg.predictors_from}: no such run folder")
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(cfg.logger, run_dir, exp_name=generate_exp_name("action_search", run_dir.name))

    policy, dataset, metadata, dataset_path = load_inputs(cfg)
    timings = {"inputs": round(time.perf_counter() - started, 1), "training": 0.0, "evaluation": 0.0}
    split = split_by_task(
        dataset, seed=int(cfg.split.seed), unseen_fraction=float(cfg.split.unseen_fraction),
        train_fraction=float(cfg.split.train_fraction),
    )
    suite = str(metadata.get("suite") or cfg.dataset.get("suite"))
    # The MetaWorld datasets store the suite index as "task_id" (metadata "tasks" may be a subset).
    names = list(suite_tasks(suite))
    tasks = [names[k] for k in (split.unseen_tasks if group == "unseen" else split.seen_tasks)]
    if cfg.tasks is not None:
        tasks = [t for t in tasks if t in set(cfg.tasks)] or list(cfg.tasks)
    predictor_names = sorted({m.predictor for m in methods if m.kind == "value"})
    uses_q = any(m.kind == "q" for m in methods)
    if uses_q and cfg.predictors_from is None:
        # the Q-guide's off-greedy rollouts (same policy, tasks and variations), built here once if missing
        print(f"Q-guide rollouts: {prepare_dataset(q_guide_dataset_config(cfg), offline=bool(cfg.offline), cache_root=cache_home())}")
    print(f"run folder: {run_dir}\n{group} tasks (split seed {cfg.split.seed}): {tasks}\nmethods: {[m.name for m in methods]}")

    rows: list[dict] = []
    training: dict[str, Any] = {}
    tick = time.perf_counter()
    # Every seed's guides first, then every (seed, task) block: both sets of jobs are independent.
    jobs = [(predictor_names, seed, cfg, split if workers == 1 else None, uses_q, int(policy.vocab_size)) for seed in seeds]
    trained = list(run_jobs(seed_predictors, jobs, workers))
    predictors = {}
    for seed, (nets, report) in zip(seeds, trained):
        predictors[seed], training[str(seed)] = nets, report
        if cfg.predictors_from is None:
            shapes = {n: split.train.get(METHODS[n].in_key).shape[1:] for n in predictor_names}
            save_predictors({n: nets[n] for n in predictor_names}, shapes, seed, cfg, run_dir)
            if uses_q:
                save_q_guide(nets[Q_GUIDE], report[Q_GUIDE]["shapes"], seed, cfg, run_dir)
    timings["training"] = time.perf_counter() - tick
    tick = time.perf_counter()
    blocks = [(task, suite, methods, policy, predictors[seed], seed, cfg) for seed in seeds for task in tasks]
    partial = run_dir / "episodes.partial.csv"
    for block in run_jobs(evaluate_task, blocks, workers):
        rows += block
        write_csv(partial, rows)  # the finished (seed, task) blocks survive an interrupted run
    timings["evaluation"] = time.perf_counter() - tick
    if logger is not None:
        for s_index, seed in enumerate(seeds):
            for method in methods:
                ep = [r for r in rows if r["seed"] == seed and r["method"] == method.name]
                logger.log_scalar(f"{method.name}/success", float(np.mean([r["success"] for r in ep])), step=s_index)
                logger.log_scalar(f"{method.name}/extra_sim_steps", float(np.mean([r["extra_sim_steps"] for r in ep])), step=s_index)

    temperature = float(cfg.search.temperature)
    summary = summarise(rows, methods, tasks, seeds)
    table = table_markdown(summary, methods, tasks, temperature)
    comparisons = [paired_differences(rows, a, b, seeds) for a, b in comparison_pairs(methods)]

    markdown = results_markdown(cfg, group, tasks, seeds, table, comparisons)
    (run_dir / "results.md").write_text(markdown)
    write_csv(run_dir / "episodes.csv", rows)
    partial.unlink(missing_ok=True)
    flat = []
    for entry in summary:
        row = {"method": entry["method"]}
        for key, value in entry.items():
            if isinstance(value, tuple):
                row[f"{key}/mean"], row[f"{key}/se"] = value
        flat.append(row)
    write_csv(run_dir / "summary.csv", flat)
    title = (f"{group} {', '.join(t.removesuffix('-v3') for t in tasks)}; {len(seeds)} seeds x "
             f"{cfg.episodes_per_task} episodes/task; M = {cfg.search.num_candidates}, tau = {temperature:g}")
    plot_success_vs_compute(run_dir / "success_vs_compute.png", summary, methods, temperature, title, group)
    results = dict(
        config=OmegaConf.to_container(cfg, resolve=True), dataset=str(dataset_path), task_group=group, tasks=tasks, summary=summary,
        comparisons=comparisons, predictor_training=training, seconds=round(time.perf_counter() - started, 1),
        timings={k: round(v, 1) for k, v in timings.items()},
        command=" ".join(sys.argv),
    )
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=float))
    print(markdown)
    print(f"results in {run_dir} ({results['seconds']} s; {results['timings']})")


if __name__ == "__main__":
    main()
