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
from typing import Any, Sequence

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from envs.action_ranking import probe_greedy_episode
from envs.search_experiment import load_inputs, load_predictors, save_predictors, train_predictors
from envs.search_report import write_csv
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed
from envs.suites import suite_tasks
from torchrl.modules import set_recurrent_mode
from torchrl_tdqc.data import split_by_task
from torchrl_tdqc.methods import METHODS, resolve_methods
from torchrl_tdqc.search_diagnostics import (
    continuation_values,
    deviation_success,
    ranking_auc,
    search_headroom,
    top_choice_success,
)

#: Guides that need no training.
UNTRAINED_GUIDES = ("probs_entropy", "random")


def parse_guides(names: Sequence[str]) -> tuple[list[str], list[str]]:
    """``(all guide names in order, the learned ones)``, checked before any work.

    Examples:
        >>> parse_guides(["RNN-TDQC", "probs_entropy", "random"])
        (['RNN-TDQC', 'probs_entropy', 'random'], ['RNN-TDQC'])
    """
    if not names:
        raise ValueError("guides: the list is empty")
    guides, learned = [], []
    for raw in names:
        name = str(raw)
        if name not in UNTRAINED_GUIDES:
            try:
                spec = resolve_methods([name])[0]
            except ValueError as error:
                raise ValueError(f"guides: {name!r} is neither {UNTRAINED_GUIDES} nor a predictor method: {error}") from None
            if not spec.trained or not spec.has_brier:
                raise ValueError(f"guides: {name!r}: a guide must be a learned predictor of P(success); {spec.name} is not")
            name = spec.name
            learned.append(name)
        guides.append(name)
    if len(set(guides)) != len(guides):
        raise ValueError(f"guides: repeated entries in {list(names)}")
    return guides, learned


def score_column(guide: str, depth: int) -> str:
    """The ``states.csv`` column of a guide's score after a ``depth``-step lookahead."""
    return f"score/{guide}" + ("" if depth == 1 else f"@H{depth}")


def guide_scores(probe, history, guides: Sequence[str], predictors: dict, rng: np.random.Generator,
                 depths: Sequence[int]) -> dict[str, np.ndarray]:
    """Each guide's score ``[1 + M]`` of the probe's rows (higher = predicted success), per lookahead depth.

    At depth ``H`` a guide reads the first ``H`` steps of each row's continuation (fewer
    where it ended sooner), as :class:`~torchrl_tdqc.search.ValueGuidedPolicy` with an
    ``H``-deep lookahead does.
    """
    scores: dict[str, np.ndarray] = {}
    rows = len(probe.lookahead)
    for depth in depths:
        looked = [la[:depth] for la in probe.lookahead]
        for name in guides:
            if name == "random":
                values = rng.random(rows)
            elif name == "probs_entropy":
                # The search's "probs entropy" selection: minus the mean token entropy at the last looked-ahead step.
                values = np.array([-float(la["token_entropy"][-1].float().mean()) for la in looked])
            else:
                values = np.empty(rows)
                # Rows whose lookaheads have the same length are scored in one batched forward.
                for length in sorted({la.batch_size[0] for la in looked}):
                    index = [r for r, la in enumerate(looked) if la.batch_size[0] == length]
                    candidates = torch.stack([looked[r] for r in index], 0)
                    values[index] = continuation_values(predictors[name], history, candidates).numpy()
            scores[score_column(name, depth)] = values
    return scores


def candidate_sets(tokens: torch.Tensor) -> dict[str, np.ndarray]:
    """Which rows of a probe (row 0 greedy, rows ``1..M`` sampled) each candidate set holds, ``[1 + M]`` bool.

    - ``"sampled"``: the M sampled candidates (the paper's, and the search's default);
    - ``"greedy+dedupe"``: ``search.include_greedy=true search.dedupe=true``: the greedy action
      and the first M - 1 samples, repeated token vectors dropped.
    """
    num = tokens.shape[0]
    sampled = np.arange(num) >= 1
    seen, greedy_dedupe = set(), np.zeros(num, dtype=bool)
    for r in range(num - 1):  # row 0 (greedy) then samples 1..M-1: what include_greedy draws
        key = tuple(tokens[r].tolist())
        if key not in seen:
            seen.add(key)
            greedy_dedupe[r] = True
    return {"sampled": sampled, "greedy+dedupe": greedy_dedupe}


def probe_task(task: str, group: str, suite: str, policy, predictors: dict, guides, seed: int, state_offset: int,
               cfg: DictConfig) -> tuple[list[dict], list[dict]]:
    """Probed rows and per-episode records of ``episodes_per_task`` greedy episodes of ``task``."""
    n = int(cfg.episodes_per_task)
    variations = [variation_seed(int(cfg.variation_seed_offset) + seed, task, i) for i in range(n)]
    env = make_schedule_env(suite, [EpisodeSpec(task, v, i) for i, v in enumerate(variations)],
                            max_steps=int(cfg.max_steps), repeat=False)
    task_index = suite_tasks(suite).index(task)
    generator = torch.Generator().manual_seed(seed * 1_000_003 + task_index)
    rng = np.random.default_rng([seed, task_index])
    search = cfg.search
    depths = sorted({int(d) for d in cfg.depths})
    rows, episodes = [], []
    state_id = state_offset
    try:
        for i, v in enumerate(variations):
            probed = probe_greedy_episode(
                env, policy, num_candidates=int(search.num_candidates), temperature=float(search.temperature),
                probe_every=int(cfg.probe_every), generator=generator, include_greedy=False,
                dedupe=False, depth=max(depths),
                max_probe_step=cfg.get("max_probe_step"),
            )
            episodes.append(dict(seed=seed, group=group, task=task, episode=i, variation_seed=v,
                                 success=float(probed.success), length=int(probed.steps.batch_size[0])))
            for probe in probed.probes:
                history = probed.steps[: probe.step + 1]
                scores = guide_scores(probe, history, guides, predictors, rng, depths)
                sets = candidate_sets(probe.tokens)
                for r in range(len(probe.lookahead)):
                    row = dict(seed=seed, group=group, task=task, episode=f"{seed}/{task}/{i}", step=probe.step,
                               state=state_id, row=r, is_greedy=r == 0, outcome=float(probe.outcome[r]),
                               end_step=int(probe.end_step[r]))
                    row.update({f"in/{name}": bool(member[r]) for name, member in sets.items()})
                    row.update({column: float(values[r]) for column, values in scores.items()})
                    rows.append(row)
                state_id += 1
            if not probed.probes:
                continue
            # Calibration for the deployed policy: each guide's Brier over this greedy episode's steps.
            for g in guides:
                if g in predictors:
                    with set_recurrent_mode(True), torch.no_grad():
                        steps = probed.steps.select(*[k for k in probed.steps.keys() if k != "next"]).unsqueeze(0)
                        values = predictors[g](steps.clone()).get("state_value").reshape(-1)
                    episodes[-1][f"brier/{g}"] = float(((values - float(probed.success)) ** 2).mean())
    finally:
        env.close()
    return rows, episodes


def summarise_group(rows: list[dict], columns: Sequence[str], early_step: int, candidate_set: str = "sampled") -> dict[str, Any]:
    """Headroom, oracle and greedy success, and each score column's ranking AUC and one-deviation success.

    ``candidate_set`` names the ``in/<set>`` column that says which rows are the search's
    candidates (see :func:`candidate_sets`); row 0 of each state is always the greedy action.
    """
    member = f"in/{candidate_set}"
    rows = [r for r in rows if r["is_greedy"] or r.get(member, not r["is_greedy"])]
    col = lambda key: np.array([r[key] for r in rows])  # noqa: E731
    outcome, state, is_greedy, episode, step = col("outcome"), col("state"), col("is_greedy"), col("episode"), col("step")
    # The greedy action's continuation row; candidates are the set's rows (the greedy vector among them when included).
    candidates = np.array([r.get(member, not r["is_greedy"]) for r in rows])
    table = np.concatenate([np.flatnonzero(is_greedy), np.flatnonzero(candidates)])
    flags = np.concatenate([np.ones(int(is_greedy.sum()), bool), np.zeros(int(candidates.sum()), bool)])
    early = candidates & (step <= early_step)
    # The states a search can rescue: greedy's continuation fails and some candidate's succeeds.
    greedy_fails = {s for s, o, g in zip(state, outcome, is_greedy) if g and o == 0}
    good_states = {s for s, o, c in zip(state, outcome, candidates) if c and o == 1}
    rescuable = candidates & np.isin(state, sorted(greedy_fails & good_states))
    oracle = deviation_success(outcome[table], state[table], flags, episode[table], step[table])
    summary: dict[str, Any] = dict(
        episodes=oracle.episodes, states=int(len(np.unique(state))), greedy=oracle.greedy, oracle=oracle.success,
        headroom=vars(search_headroom(outcome[table], state[table], flags)), guides={},
    )
    for column in columns:
        score = col(column)
        auc = ranking_auc(score[candidates], outcome[candidates], state[candidates])
        auc_early = ranking_auc(score[early], outcome[early], state[early])
        deviation = deviation_success(outcome[table], state[table], flags, episode[table], step[table], score[table])
        top, chance, _ = top_choice_success(score[rescuable], outcome[rescuable], state[rescuable])
        summary["guides"][column.removeprefix("score/")] = dict(
            auc=auc.auc, pairs=auc.pairs, auc_states=auc.states, auc_early=auc_early.auc, pairs_early=auc_early.pairs,
            one_deviation=deviation.success, deviated=deviation.deviated, top_rescues=top, random_rescues=chance,
        )
    return summary


def _read_table(path: Path) -> list[dict]:
    """A ``states.csv`` / ``episodes.csv`` written by this script, with its numbers and flags typed back."""
    import csv

    def parse(key: str, value: str):
        if key == "is_greedy" or key.startswith("in/"):
            return value == "True"
        if key in ("seed", "step", "state", "row", "end_step", "length", "variation_seed"):
            return int(value)
        if key in ("outcome", "success") or key.startswith(("score/", "brier/")):
            return float(value)
        return value

    with path.open(newline="") as f:
        return [{k: parse(k, v) for k, v in row.items()} for row in csv.DictReader(f)]


def _f(value: float, digits: int = 2) -> str:
    return "n/a" if value is None or np.isnan(value) else f"{value:.{digits}f}"


def report_markdown(summaries: dict[str, dict], header: str, early_step: int) -> str:
    lines = [f"# Action-ranking diagnostic\n\n{header}\n", "## Headroom and upper bound\n",
             "| Tasks | episodes | probed states | greedy success | oracle success (one deviation) | "
             "states greedy fails, a candidate succeeds | states greedy succeeds, a candidate fails | "
             "succeeding candidates where greedy fails |", "|---|---|---|---|---|---|---|---|"]
    for group, s in summaries.items():
        h = s["headroom"]
        lines.append(f"| {group} | {s['episodes']} | {s['states']} | {_f(s['greedy'])} | {_f(s['oracle'])} | "
                     f"{h['rescuable']} ({100 * h['rescuable_share']:.1f}%) | {h['at_risk']} ({100 * h['at_risk_share']:.1f}%) | "
                     f"{100 * h['good_candidate_share']:.1f}% |")
    lines += ["\n## Guides: within-state ranking AUC and one-deviation success\n",
              f"| Tasks | Guide | ranking AUC (pairs) | AUC at step <= {early_step} (pairs) | top choice succeeds at "
              "rescuable states (random choice) | one-deviation success | episodes deviated |",
              "|---|---|---|---|---|---|---|"]
    for group, s in summaries.items():
        for g, r in s["guides"].items():
            lines.append(f"| {group} | {g} | {_f(r['auc'])} ({r['pairs']}) | {_f(r['auc_early'])} ({r['pairs_early']}) | "
                         f"{_f(r['top_rescues'])} ({_f(r['random_rescues'])}) | {_f(r['one_deviation'])} | "
                         f"{100 * r['deviated']:.0f}% |")
    return "\n".join(lines) + "\n"


@hydra.main(version_base=None, config_path="config", config_name="action_ranking")
def main(cfg: DictConfig) -> None:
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
        rows, episodes = _read_table(source / "states.csv"), _read_table(source / "episodes.csv")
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
        f"{g}, {candidate_set}": summarise_group([r for r in rows if r["group"] == g], columns, early_step, candidate_set)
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
        f"(`@H<k>`; none: H = 1)."
    )
    markdown = report_markdown(summaries, header, early_step)
    brier_lines = ["\n## Guides' Brier over the probed greedy episodes' steps (calibration for the deployed policy)\n",
                   "| Tasks | " + " | ".join(learned) + " |", "|---|" + "---|" * len(learned)]
    for name, summary in summaries.items():
        if name.endswith("sampled"):
            brier_lines.append(f"| {name.split(',')[0]} | " + " | ".join(_f(summary["greedy_episode_brier"][g], 3) for g in learned) + " |")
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
