"""The paper's calibration experiment on the MetaWorld benchmark, end to end.

    python trainers/offline_calibrate.py                      # default: mt10_graded, 1 tuning + 5 eval seeds
    python trainers/offline_calibrate.py experiment=ci        # two tasks, a few minutes
    python trainers/offline_calibrate.py experiment=seeds19   # the paper's 2 tuning + 19 eval seeds (15-25 min)
    python trainers/offline_calibrate.py experiment=paper_widths launcher=ray launcher.address=auto
    python trainers/offline_calibrate.py experiment=failed_fraction | cross_suite | td_ablation
    python trainers/offline_calibrate.py dataset=synthetic    # no simulator: exact-value synthetic task

Protocol (the paper's section 6 and appendix; :mod:`torchrl_tdqc.experiment.protocol` runs steps 1-2):

0. build or load the token policy and its labelled rollouts (``trainers/collect_rollouts.py``'s
   cache) and check every input before any training;
1. tuning: on each tuning seed's split, train every learned method at every grid point and
   keep, per method, the point with the best mean val-seen Brier at stop time (ROC-AUC for
   SAFE-MLP, which outputs no probability);
2. evaluation: on each evaluation seed's split (the same split for every method), train
   with the frozen hyperparameters, early-stop on val-seen, and evaluate on val-seen and
   unseen tasks (and the cross-suite set); fit the functional conformal band on val-seen
   successes and measure TPR/FPR on unseen tasks;
3. report: Brier and ROC-AUC tables (mean +- std over evaluation seeds), Wilcoxon tests of
   each TDQC method against its BCE twin, Spearman correlations, figures, ``results.json``.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import generate_exp_name

from envs.cache import cache_home
from envs.configs import recorded_config, validate
from envs.experiment_data import prepare_dataset
from torchrl_tdqc.experiment.evaluation import evaluation_conventions
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.figures import draw_figures
from torchrl_tdqc.experiment.inputs import check_dataset, check_protocol, methods_with_inputs, resolve_split
from torchrl_tdqc.experiment.jobs import SplitName
from torchrl_tdqc.experiment.launchers import make_launcher
from torchrl_tdqc.experiment.loggers import log_results, log_text, make_logger
from torchrl_tdqc.experiment.methods import paired_methods, resolve_methods
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.report import build_report, plain, write_json


def run(cfg: DictConfig) -> dict:
    """Runs the experiment described by ``cfg``; returns the ``results.json`` content."""
    started = time.perf_counter()
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir).expanduser().resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"[offline_calibrate] run folder: {run_dir}", flush=True)

    # 0. the whole config first, then the inputs, all checked before any training
    validate(cfg)
    specs = resolve_methods(cfg.methods)
    # the job pool's workers start now, on the core that recording demonstrations and behaviour
    # cloning (one thread) leave idle, rather than when the first job waits for them
    launcher = make_launcher(OmegaConf.to_container(cfg.launcher, resolve=True), progress=bool(cfg.progress))
    launcher.start()
    # a missing MetaWorld collection runs on the Ray cluster too (the same dataset); locally the
    # collector's own workers collect, as they always did, and the pool waits for the jobs
    collect_on = launcher if launcher.name == "ray" else None
    try:
        dataset = prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home(), launcher=collect_on)
        specs, skipped = methods_with_inputs(specs, dataset, missing=str(cfg.dataset.get("missing_inputs", "error")))
        for name, why in skipped.items():
            print(f"[offline_calibrate] skipping {name}: {why}", flush=True)
        names = [s.name for s in specs]
        failed_methods = [s.name for s in resolve_methods(cfg.ablation.failed_methods)] if any(
            float(f) < 1.0 for f in cfg.ablation.failed_fractions) else []
        failed_methods = [m for m in failed_methods if m not in skipped]
        index, metadata, shapes = check_dataset(dataset, specs)
        split = resolve_split(OmegaConf.to_container(cfg.split), metadata, path=dataset)
        check_protocol(index, tuning_seeds=cfg.seeds.tuning, eval_seeds=cfg.seeds.eval, split=split, path=dataset,
                       alphas=list(cfg.evaluation.alphas), fit_fraction=float(cfg.evaluation.fit_fraction))
        cross = {}
        if cfg.cross_suite:
            cross_path = prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home(),
                                         suite=str(cfg.cross_suite), launcher=collect_on)
            _, _, cross_shapes = check_dataset(cross_path, specs)
            if cross_shapes != shapes:
                raise ValueError(f"cross_suite={cfg.cross_suite}: per-step shapes {cross_shapes} differ from the main "
                                 f"dataset's {shapes}; both suites need the same policy architecture")
            cross[str(cfg.cross_suite)] = str(cross_path)
        print(f"[offline_calibrate] dataset: {dataset} ({len(index)} episodes, "
              f"{len(set(index.task_id.tolist()))} tasks, success rate {float(index.success.mean()):.3f})", flush=True)

        # 1-2. tuning on the tuning seeds, frozen, then evaluation on the evaluation seeds
        logger = make_logger(cfg.logger, run_dir, exp_name=generate_exp_name("offline_calibrate", run_dir.name))
        if logger is not None:
            logger.log_hparams(OmegaConf.to_container(cfg, resolve=True))
        outcome = run_protocol(
            specs, str(dataset), tuning_seeds=cfg.seeds.tuning, eval_seeds=cfg.seeds.eval,
            grid=OmegaConf.to_container(cfg.tuning.grid) if cfg.tuning.enabled else None,
            split=split, train=OmegaConf.to_container(cfg.train),
            evaluation=OmegaConf.to_container(cfg.evaluation), cross_datasets=cross,
            failed_fractions=list(cfg.ablation.failed_fractions), failed_methods=failed_methods,
            launcher=launcher, progress=bool(cfg.progress),
        )
    finally:
        launcher.close()
    results = outcome.eval_results
    log_results(logger, outcome.tune_results, phase="tune")
    log_results(logger, results, phase="eval")

    # 3. report
    splits = ["val_seen", "unseen"] + [str(SplitName(kind="cross", suite=s)) for s in sorted(cross)]
    markdown, summary, files = build_report(
        results, methods=names, splits=splits, pairs=paired_methods(specs),
        failed_fractions=list(cfg.ablation.failed_fractions), failed_methods=failed_methods,
        within_task_readout=evaluation_conventions(cfg.evaluation.get("conventions"))["within_task_readout"],
    )
    for name, text in files.items():
        (run_dir / name).write_text(text)
        if name.endswith(".md"):
            log_text(logger, name, text)
    figures = draw_figures(results, names, splits, run_dir / "figures",
                           example_method=cfg.evaluation.get("example_method"))
    output = plain({
        "command": " ".join(sys.argv),
        "config": recorded_config(cfg),
        "dataset": {"path": str(dataset), "num_episodes": len(index), "metadata": metadata, "cross": cross},
        "seeds": {"tuning": list(cfg.seeds.tuning), "eval": list(cfg.seeds.eval)},
        "hparams": outcome.hparams,
        "skipped_methods": skipped,
        "tuning": outcome.tuning_table,
        "summary": summary,
        "figures": figures,
        "jobs": {"tune": outcome.tune_results, "eval": results},
        "seconds": time.perf_counter() - started,
    })
    write_json(run_dir / "results.json", output)
    (run_dir / "report.md").write_text(markdown)
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "finish"):
        logger.experiment.finish()
    print(markdown, flush=True)
    print(f"[offline_calibrate] chosen hyperparameters: {outcome.hparams}", flush=True)
    print(f"[offline_calibrate] wrote {run_dir}/results.json, report.md, tables (*.md, *.csv) and "
          f"{len(figures)} figures in {run_dir}/figures ({output['seconds']:.0f} s)", flush=True)
    return output


@hydra_cli(config_name="offline_calibrate")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
