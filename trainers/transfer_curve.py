"""The transfer curve: unseen-task calibration against the number of tasks the predictors trained on.

    python trainers/transfer_curve.py dataset=mt50                        # 5, 10, 20, 35 of mt50's tasks
    python trainers/transfer_curve.py dataset=mt50 'transfer.num_seen_tasks=[5,35]' launcher=ray
    python trainers/transfer_curve.py --config-name transfer_curve_ci    # CI's: the synthetic task, seconds

Every point is ``offline_calibrate.py``'s protocol with ``split.num_seen_tasks = n`` (its whole config
applies: seeds, methods, tuning, launcher). For a seed the unseen tasks, and each kept task's train
and val-seen episodes, do not depend on ``n`` (:func:`torchrl_tdqc.data.split_by_task`): a larger
point adds tasks and changes nothing else, so the curve shows what more training tasks buy. Every
point's settings are checked, and its split tried on every seed, before the first point trains.
"""
from __future__ import annotations

import csv
import io
import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from envs.cache import cache_home
from envs.configs import validate
from envs.experiment_data import prepare_dataset
from offline_calibrate import run as calibrate
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.configs import OfflineCalibrateConfig
from torchrl_tdqc.experiment.transfer import (TRANSFER_METRICS, plot_transfer_curve, transfer_markdown, transfer_table,
                                              unseen_tasks_by_seed)
from torchrl_tdqc.experiment.inputs import check_dataset, check_protocol, resolve_split
from torchrl_tdqc.experiment.launchers import make_launcher
from torchrl_tdqc.experiment.methods import resolve_methods
from torchrl_tdqc.experiment.report import write_json


def point_config(cfg: DictConfig, n: int, run_dir: Path) -> DictConfig:
    """``cfg`` as the ``offline_calibrate`` config of the point with ``n`` training tasks."""
    point = OmegaConf.to_container(cfg, resolve=False)
    point.pop("transfer")
    point["split"]["num_seen_tasks"] = int(n)
    point["run_dir"] = str(run_dir / f"n{n}")
    return OmegaConf.merge(OmegaConf.structured(OfflineCalibrateConfig), point)


def run(cfg: DictConfig) -> dict:
    """Runs every point of ``cfg.transfer.num_seen_tasks``; returns the ``results.json`` content."""
    started = time.perf_counter()
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir).expanduser().resolve()
    validate(cfg)  # the protocol's rules and the points' (distinct ints >= 1) before any work
    points = sorted(int(n) for n in cfg.transfer.num_seen_tasks)
    configs = {n: point_config(cfg, n, run_dir) for n in points}
    specs = resolve_methods(cfg.methods)
    # the data first (what the first point would build anyway), then every point's split on every seed
    dataset = _dataset(cfg)
    index, metadata, _ = check_dataset(dataset, specs)
    for n, point in configs.items():
        try:
            check_protocol(index, tuning_seeds=point.seeds.tuning, eval_seeds=point.seeds.eval, path=dataset,
                           split=resolve_split(OmegaConf.to_container(point.split), metadata, path=dataset))
        except ValueError as err:
            raise ValueError(f"transfer.num_seen_tasks: the point n={n} cannot run: {err}") from None
    print(f"[transfer_curve] {len(points)} points {points} on {dataset}; run folder {run_dir}", flush=True)
    results = {}
    for n, point in configs.items():
        print(f"[transfer_curve] point n={n} ({point.run_dir})", flush=True)
        results[n] = calibrate(point)
    names = [s.name for s in specs]
    rows = transfer_table(results, names)
    markdown = transfer_markdown(rows)
    (run_dir / "transfer.md").write_text(markdown)
    (run_dir / "transfer.csv").write_text(_csv(rows))
    figure = plot_transfer_curve(rows, run_dir / "transfer_curve.png")
    first = results[points[0]]
    output = {
        "command": " ".join(sys.argv),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "dataset": first["dataset"],
        "points": points,
        "unseen_tasks": {str(seed): [metadata["tasks"][t] if "tasks" in metadata else t for t in tasks]
                         for seed, tasks in unseen_tasks_by_seed(first).items()},
        "transfer": rows,
        "runs": {str(n): str(configs[n].run_dir) for n in points},
        "figure": str(figure),
        "seconds": time.perf_counter() - started,
    }
    write_json(run_dir / "results.json", output)
    print(markdown, flush=True)
    print(f"[transfer_curve] wrote {run_dir}/results.json, transfer.md, transfer.csv and {figure.name} "
          f"({output['seconds']:.0f} s)", flush=True)
    return output


def _dataset(cfg: DictConfig) -> Path:
    """The dataset; with ``launcher=ray`` a missing MetaWorld collection (mt50's) runs on the cluster.

    The Ray instance is started only for a collection that is missing (a cached dataset costs no
    start) and closed before the points start their own launchers; otherwise the collector's own
    workers collect, as they always did.
    """
    collect_on = None
    if cfg.launcher.get("name") == "ray" and cfg.dataset.get("kind") == "metaworld" and not bool(cfg.offline):
        try:
            return prepare_dataset(cfg.dataset, offline=True, cache_root=cache_home())
        except FileNotFoundError:
            collect_on = make_launcher(OmegaConf.to_container(cfg.launcher, resolve=True), progress=bool(cfg.progress))
    try:
        return prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home(), launcher=collect_on)
    finally:
        if collect_on is not None:
            collect_on.close()


def _csv(rows) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["num_seen_tasks", "method"] + [f"unseen_{m}_{s}" for m in TRANSFER_METRICS for s in ("mean", "std")])
    for row in rows:
        writer.writerow([row["num_seen_tasks"], row["method"]] + [v for m in TRANSFER_METRICS for v in row[m][:2]])
    return out.getvalue()


@hydra_cli(config_name="transfer_curve")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
