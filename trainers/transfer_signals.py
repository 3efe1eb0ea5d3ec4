"""Which signals carry across tasks: each signal's within-task ROC-AUC on tasks no predictor saw.

    python trainers/transfer_signals.py                                   # mt50, tuning seed 0, eval seeds 1-5
    python trainers/transfer_signals.py dataset=mt10_graded
    python trainers/transfer_signals.py --config-name transfer_signals_ci # CI's: the synthetic task, seconds

No training: every signal (:mod:`torchrl_tdqc.experiment.signals`; MetaWorld's state signals in
:mod:`envs.signals`) reduces an episode's first ``T_k`` steps to one number, its direction is chosen
on the tuning seeds' seen tasks, and its within-task ROC-AUC is read on the evaluation seeds' unseen
tasks, the protocol's split (``offline_calibrate.yaml``'s ``seeds`` and ``split`` apply). A signal
whose keys the dataset lacks is skipped with a word. Writes ``transfer_signals.md`` and
``results.json`` in the run folder.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from envs.cache import cache_home
from envs.configs import recorded_config, validate
from envs.experiment_data import prepare_dataset
from envs.signals import ALL_SIGNALS
from torchrl_tdqc.data import episode_index, load_dataset
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.signals import signal_transfer_markdown, signal_transfer_table
from torchrl_tdqc.experiment.inputs import check_protocol, resolve_split
from torchrl_tdqc.experiment.report import plain, write_json

_BY_NAME = {signal.name: signal for signal in ALL_SIGNALS}


def chosen_signals(names) -> list:
    """The signals ``signals.names`` lists (``"all"``: every one), checked before any work."""
    if names == "all":
        return list(ALL_SIGNALS)
    listed = list(names) if isinstance(names, (list, tuple)) or OmegaConf.is_list(names) else None
    if not listed:
        raise ValueError(f"signals.names={names!r}; expected 'all' or a non-empty list of {list(_BY_NAME)}")
    unknown = [n for n in listed if n not in _BY_NAME]
    if unknown:
        raise ValueError(f"signals.names: unknown signal(s) {unknown}; known signals are {list(_BY_NAME)}")
    return [_BY_NAME[n] for n in dict.fromkeys(listed)]


def run(cfg: DictConfig) -> dict:
    """Computes the table for ``cfg``; returns the ``results.json`` content."""
    started = time.perf_counter()
    run_dir = Path(cfg.run_dir).expanduser().resolve()
    validate(cfg)
    signals = chosen_signals(cfg.signals.names)
    window = cfg.signals.window
    dataset = prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home())
    td, metadata = load_dataset(dataset)
    kept = []
    for signal in signals:
        why = signal.missing_input(td)
        if why is None:
            kept.append(signal)
        else:
            print(f"[transfer_signals] skipping {signal.name}: {why} (dataset at {dataset})", flush=True)
    if not kept:
        raise ValueError(f"no chosen signal has its inputs in the dataset at {dataset}")
    split = resolve_split(OmegaConf.to_container(cfg.split), metadata, path=dataset)
    index = episode_index(td)
    check_protocol(index, tuning_seeds=cfg.seeds.tuning, eval_seeds=cfg.seeds.eval, split=split, path=dataset)
    if not list(cfg.seeds.tuning):
        raise ValueError("seeds.tuning is empty; the signals' directions are chosen on the tuning seeds' seen tasks")
    rows = signal_transfer_table(td, kept, tuning_seeds=list(cfg.seeds.tuning), eval_seeds=list(cfg.seeds.eval),
                                 split=split, window=window)
    markdown = signal_transfer_markdown(rows)
    run_dir.mkdir(parents=True, exist_ok=True)
    output = plain({
        "command": " ".join(sys.argv),
        "config": recorded_config(cfg),
        "dataset": {"path": str(dataset), "num_episodes": len(index)},
        "seeds": {"tuning": list(cfg.seeds.tuning), "eval": list(cfg.seeds.eval)},
        "signals": rows,
        "seconds": time.perf_counter() - started,
    })
    (run_dir / "transfer_signals.md").write_text(markdown)
    write_json(run_dir / "results.json", output)
    print(markdown, flush=True)
    print(f"[transfer_signals] wrote {run_dir}/transfer_signals.md and results.json ({output['seconds']:.0f} s)",
          flush=True)
    return output


@hydra_cli(config_name="transfer_signals")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
