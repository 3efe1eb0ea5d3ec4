"""Does the guide rank the search's candidates right? Exact outcomes along greedy episodes.

    python trainers/action_ranking.py                                   # mt10, ~3 episodes per task
    python trainers/action_ranking.py --config-name action_ranking_ci   # CI (< 3 min)
    python trainers/action_ranking.py predictors_from=<action_search or action_ranking run>

MetaWorld and the greedy token policy are deterministic, so "take candidate a at state s,
then act greedily to the end" has an exact 0/1 outcome. For greedy episodes on the seen
(tuning) and the unseen (reported) tasks of the action-search split, every
``probe_every`` steps the greedy action and the M candidates the search would draw
(``search.*``: temperature, ``include_greedy``, ``dedupe``) are each continued greedily
to the end, and every guide scores each candidate as the search would (its P(success)
after the ``search.depth``-step lookahead; probs entropy; random). Reported per group:

- headroom: the share of states where greedy's continuation fails and some candidate's
  succeeds (and the reverse), and how rare the rescuing candidates are;
- each guide's within-state ranking AUC over candidate pairs with different outcomes
  (all probed states, and the early ones, ``step <= early_step``);
- episode success of greedy, of the oracle that deviates once to a succeeding candidate
  (the upper bound of a search over these candidates), and of each guide deviating once
  where its best candidate beats greedy.

The guides are trained as ``action_search`` trains them (same code, same config) unless
``predictors_from`` names a run that saved them. Outputs in the run folder:
``results.md``, ``results.json``, ``states.csv`` (one row per state and candidate).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from envs.configs import validate
from envs.ranking_experiment import (
    UNTRAINED_GUIDES,
    format_number,
    parse_guides,
    probe_task,
    read_table,
    report_markdown,
    score_column,
    summarise_group,
)
from envs.cache import cache_home
from envs.experiment_data import prepare_dataset
from envs.search_experiment import (
    Q_GUIDE,
    load_inputs,
    load_predictors,
    load_q_guide,
    q_guide_dataset_config,
    q_guide_split,
    save_predictors,
    save_q_guide,
    train_predictors,
    train_q_guide,
)
from envs.search_report import write_csv
from envs.suites import suite_tasks
from torchrl_tdqc.data import split_by_task
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.methods import METHODS


@hydra_cli(config_name="action_ranking")
def main(cfg: DictConfig) -> None:
    validate(cfg)
    torch.set_num_threads(1)
    started = time.perf_counter()
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    guides, learned = parse_guides(cfg.guides)
    seeds = [int(s) for s in cfg.seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds}: expected distinct seeds")
    for key in ("episodes_per_task", "max_steps", "probe_every"):
        if int(cfg[key]) < 1:
            raise ValueError(f"{key}={cfg[key]}; expected >= 1")
    groups = [str(g) for g in cfg.groups]
    if not groups or any(g not in ("seen", "unseen") for g in groups):
        raise ValueError(f"groups={groups}: expected a non-empty list of 'seen' and/or 'unseen'")
    if cfg.predictors_from is not None and not Path(str(cfg.predictors_from)).expanduser().is_dir():
        raise FileNotFoundError(f"predictors_from={cfg.predictors_from}: no such run folder")

    if cfg.get("summarise_from") is not None:
        # Re-read a run's table (its outcomes and scores): the report's metrics without the simulator.
        source = Path(str(cfg.summarise_from)).expanduser()
        rows, episodes = read_table(source / "states.csv"), read_table(source / "episodes.csv")
        previous = json.loads((source / "results.json").read_text())
        tasks, dataset_path, training = previous["tasks"], previous["dataset"], previous["predictor_training"]
    else:
        policy, dataset, metadata, dataset_path = load_inputs(cfg)
        split = split_by_task(dataset, seed=int(cfg.split.seed), unseen_fraction=float(cfg.split.unseen_fraction),
                              train_fraction=float(cfg.split.train_fraction))
        suite = str(metadata.get("suite") or cfg.dataset.get("suite"))
        names = list(suite_tasks(suite))
        tasks = {"seen": [names[k] for k in split.seen_tasks], "unseen": [names[k] for k in split.unseen_tasks]}
        if cfg.tasks is not None:
            tasks = {g: [t for t in ts if t in set(cfg.tasks)] for g, ts in tasks.items()}
        print(f"run folder: {run_dir}\ntasks (split seed {cfg.split.seed}): {tasks}\nguides: {guides}")
        q_split = None
        if Q_GUIDE in guides and cfg.predictors_from is None:
            # the Q-guide's off-greedy rollouts, as action_search trains it (built once if missing)
            prepare_dataset(q_guide_dataset_config(cfg), offline=bool(cfg.offline), cache_root=cache_home())
            q_split = q_guide_split(cfg, split.unseen_tasks)

        rows: list[dict] = []
        episodes: list[dict] = []
        training: dict[str, Any] = {}
        blocks = tqdm(total=len(seeds) * sum(len(tasks[g]) for g in groups), desc="seeds x tasks", disable=not cfg.progress)
        for seed in seeds:
            if cfg.predictors_from is not None:
                predictors = load_predictors(learned, seed, str(cfg.predictors_from))
                training[str(seed)] = f"loaded from {cfg.predictors_from}"
            else:
                predictors, training[str(seed)] = train_predictors(learned, split, seed, cfg)
                shapes = {n: split.train.get(METHODS[n].in_key).shape[1:] for n in learned}
                save_predictors(predictors, shapes, seed, cfg, run_dir)
            if Q_GUIDE in guides:
                if cfg.predictors_from is not None:
                    predictors[Q_GUIDE] = load_q_guide(seed, str(cfg.predictors_from))
                else:
                    predictors[Q_GUIDE], q_shapes, q_report = train_q_guide(q_split, seed, cfg, int(policy.vocab_size))
                    save_q_guide(predictors[Q_GUIDE], q_shapes, seed, cfg, run_dir)
                    training[str(seed)][Q_GUIDE] = q_report
            seed_guides = list(guides)
            for extra in cfg.get("extra_guides") or []:
                # The same methods trained another way (e.g. to convergence), scored side by side.
                loaded = load_predictors(list(extra.methods), seed, str(extra["from"]))
                for name, net in loaded.items():
                    predictors[f"{name}[{extra.label}]"] = net
                    seed_guides.append(f"{name}[{extra.label}]")
            for group in groups:
                for task in tasks[group]:
                    new_rows, new_episodes = probe_task(task, group, suite, policy, predictors, seed_guides, seed,
                                                        len({r["state"] for r in rows}), cfg)
                    rows += new_rows
                    episodes += new_episodes
                    blocks.update(1)
                    if not cfg.progress:
                        print(f"seed {seed} {group} {task}: {len(new_episodes)} episodes, "
                              f"{len({r['state'] for r in new_rows})} states ({time.perf_counter() - started:.0f} s)", flush=True)
        blocks.close()

    early_step = int(cfg.early_step)
    guides = guides + [f"{m}[{e.label}]" for e in cfg.get("extra_guides") or [] for m in e.methods]
    learned = [g for g in guides if g not in UNTRAINED_GUIDES]
    columns = [score_column(g, d) for d in sorted({int(d) for d in cfg.depths}) for g in guides]
    summaries = {
        f"{g}, {candidate_set}": summarise_group([r for r in rows if r["group"] == g], columns, early_step,
                                                 candidate_set, margin=float(cfg.search.get("margin", 0.0)))
        for candidate_set in ("sampled", "greedy+dedupe") for g in groups if any(r["group"] == g for r in rows)
    }
    for name, summary in summaries.items():
        group = name.split(",")[0]
        for g in learned:
            briers = [e[f"brier/{g}"] for e in episodes if e["group"] == group and f"brier/{g}" in e]
            summary.setdefault("greedy_episode_brier", {})[g] = float(np.mean(briers)) if briers else float("nan")
    search = cfg.search
    header = (
        f"Greedy episodes on the {' and '.join(groups)} tasks of split seed {cfg.split.seed} ({tasks}), seeds {seeds}, "
        f"{cfg.episodes_per_task} episodes per task and seed (variation seed offset {cfg.variation_seed_offset}), "
        f"max {cfg.max_steps} steps; states every {cfg.probe_every} steps; M = {search.num_candidates} candidates at "
        f"temperature {float(search.temperature):g}; candidate sets 'sampled' (the M samples) and 'greedy+dedupe' "
        f"(the greedy action and M - 1 samples, repeats dropped); guides read after a lookahead of depth H "
        f"(`@H<k>`; none: H = 1), a continuation that ends within H steps scored by its exact outcome "
        f"({Q_GUIDE}, the simulator-free Q(h_t, a), reads no lookahead: the same score at every H); "
        f"one-deviation success: a guide deviates at the first state where its best candidate scores more than "
        f"{float(search.get('margin', 0.0)):g} above greedy."
    )
    markdown = report_markdown(summaries, header, early_step)
    brier_lines = ["\n## Guides' Brier over the probed greedy episodes' steps (calibration for the deployed policy)\n",
                   "| Tasks | " + " | ".join(learned) + " |", "|---|" + "---|" * len(learned)]
    for name, summary in summaries.items():
        if name.endswith("sampled"):
            brier_lines.append(f"| {name.split(',')[0]} | " + " | ".join(format_number(summary["greedy_episode_brier"][g], 3) for g in learned) + " |")
    markdown += "\n".join(brier_lines) + "\n" if learned else ""
    (run_dir / "results.md").write_text(markdown)
    write_csv(run_dir / "states.csv", rows)
    write_csv(run_dir / "episodes.csv", episodes)
    results = dict(config=OmegaConf.to_container(cfg, resolve=True), dataset=str(dataset_path), tasks=tasks,
                   summary=summaries, predictor_training=training, seconds=round(time.perf_counter() - started, 1),
                   command=" ".join(sys.argv))
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=float))
    print(markdown)
    print(f"results in {run_dir} ({results['seconds']} s)")


if __name__ == "__main__":
    main()
