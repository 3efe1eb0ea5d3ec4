"""The action-ranking diagnostic over MetaWorld tasks (``trainers/action_ranking.py``).

Which guides a run scores (learned registry predictors, "probs entropy", random), each
guide's scores of a probe's candidates, the candidate sets compared (the paper's samples, or
greedy among deduplicated samples), the probes of one task's greedy episodes
(:func:`envs.action_ranking.probe_greedy_episode`), and the summaries of one task group:
greedy and oracle success, the headroom, each guide's within-state ranking AUC
(:mod:`torchrl_tdqc.search_diagnostics`), and the markdown report.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig
from torchrl.modules import set_recurrent_mode

from envs.action_ranking import probe_greedy_episode
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed
from envs.search_experiment import Q_GUIDE
from envs.suites import suite_tasks
from torchrl_tdqc.experiment.methods import resolve_methods
from torchrl_tdqc.search import exact_outcome_scores
from torchrl_tdqc.search_diagnostics import (
    action_values,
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

    ``Q-TDQC`` (the simulator-free action-conditioned guide, trained as ``action_search``
    trains it) is a guide but not a registry predictor: it is in neither ``UNTRAINED_GUIDES``
    nor the learned list.

    Examples:
        >>> parse_guides(["RNN-TDQC", "probs_entropy", "random"])
        (['RNN-TDQC', 'probs_entropy', 'random'], ['RNN-TDQC'])
    """
    if not names:
        raise ValueError("guides: the list is empty")
    guides, learned = [], []
    for raw in names:
        name = str(raw)
        if name.upper() == Q_GUIDE:
            name = Q_GUIDE
        elif name not in UNTRAINED_GUIDES:
            try:
                spec = resolve_methods([name])[0]
            except ValueError as error:
                raise ValueError(f"guides: {name!r} is neither {UNTRAINED_GUIDES} nor a predictor method: {error}") from None
            if not spec.trained or not spec.has_brier:
                raise ValueError(f"guides: {name!r}: a guide must be a learned predictor of P(success); {spec.name} is not")
            if not spec.input_recorded:
                raise ValueError(f"guides: {name!r} reads {spec.in_key!r}, derived when a dataset is loaded; a guide "
                                 "reads what the env writes (e.g. RNN-TDQC, SAFE-MLP-TDQC)")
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
                 depths: Sequence[int], decode=None) -> dict[str, np.ndarray]:
    """Each guide's score ``[1 + M]`` of the probe's rows (higher = predicted success), per lookahead depth.

    At depth ``H`` a guide reads the first ``H`` steps of each row's continuation (fewer
    where it ended sooner), as :class:`~torchrl_tdqc.search.ValueGuidedPolicy` with an
    ``H``-deep lookahead does; as there, a learned guide's score of a row whose
    continuation ended within those ``H`` steps is its exact outcome (the lookahead saw
    the success, or the end without one). The Q-guide (:data:`~envs.search_experiment.Q_GUIDE`)
    reads no lookahead: its score Q(h_t, a) of each row's action is the same at every depth
    and never an exact outcome (the robot has no simulator to see one).
    """
    scores: dict[str, np.ndarray] = {}
    rows = len(probe.lookahead)
    q_scores = None
    if Q_GUIDE in guides:
        guide = predictors[Q_GUIDE]
        # a continuous Q-guide reads the decoded env actions, as the search gives them (q_candidates="action")
        actions = probe.tokens if guide.num_tokens is not None or decode is None else decode(probe.tokens)
        q_scores = action_values(guide, history, actions).numpy()
    for depth in depths:
        looked = [la[:depth] for la in probe.lookahead]
        for name in guides:
            if name == Q_GUIDE:
                values = q_scores
            elif name == "random":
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
                ended = probe.end_step <= probe.step + depth
                values = exact_outcome_scores(
                    torch.as_tensor(values), succeeded=ended & (probe.outcome > 0), ended=ended
                ).numpy()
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
                scores = guide_scores(probe, history, guides, predictors, rng, depths, decode=policy.decode)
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
                if g in predictors and g != Q_GUIDE:  # the Q-guide writes no "state_value"
                    with set_recurrent_mode(True), torch.no_grad():
                        steps = probed.steps.select(*[k for k in probed.steps.keys() if k != "next"]).unsqueeze(0)
                        values = predictors[g](steps.clone()).get("state_value").reshape(-1)
                    episodes[-1][f"brier/{g}"] = float(((values - float(probed.success)) ** 2).mean())
    finally:
        env.close()
    return rows, episodes


def summarise_group(rows: list[dict], columns: Sequence[str], early_step: int, candidate_set: str = "sampled",
                    margin: float = 0.0) -> dict[str, Any]:
    """Headroom, oracle and greedy success, and each score column's ranking AUC and one-deviation success.

    ``candidate_set`` names the ``in/<set>`` column that says which rows are the search's
    candidates (see :func:`candidate_sets`); row 0 of each state is always the greedy action.
    A guide deviates once, at the first state where its best candidate scores more than
    ``margin`` above the greedy action (the search's ``search.margin``).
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
        deviation = deviation_success(outcome[table], state[table], flags, episode[table], step[table], score[table],
                                      margin=margin)
        top, chance, _ = top_choice_success(score[rescuable], outcome[rescuable], state[rescuable])
        summary["guides"][column.removeprefix("score/")] = dict(
            auc=auc.auc, pairs=auc.pairs, auc_states=auc.states, auc_early=auc_early.auc, pairs_early=auc_early.pairs,
            one_deviation=deviation.success, deviated=deviation.deviated, top_rescues=top, random_rescues=chance,
        )
    return summary


def read_table(path: Path) -> list[dict]:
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


def format_number(value: float, digits: int = 2) -> str:
    return "n/a" if value is None or np.isnan(value) else f"{value:.{digits}f}"


def report_markdown(summaries: dict[str, dict], header: str, early_step: int) -> str:
    lines = [f"# Action-ranking diagnostic\n\n{header}\n", "## Headroom and upper bound\n",
             "| Tasks | episodes | probed states | greedy success | oracle success (one deviation) | "
             "states greedy fails, a candidate succeeds | states greedy succeeds, a candidate fails | "
             "succeeding candidates where greedy fails |", "|---|---|---|---|---|---|---|---|"]
    for group, s in summaries.items():
        h = s["headroom"]
        lines.append(f"| {group} | {s['episodes']} | {s['states']} | {format_number(s['greedy'])} | {format_number(s['oracle'])} | "
                     f"{h['rescuable']} ({100 * h['rescuable_share']:.1f}%) | {h['at_risk']} ({100 * h['at_risk_share']:.1f}%) | "
                     f"{100 * h['good_candidate_share']:.1f}% |")
    lines += ["\n## Guides: within-state ranking AUC and one-deviation success\n",
              f"| Tasks | Guide | ranking AUC (pairs) | AUC at step <= {early_step} (pairs) | top choice succeeds at "
              "rescuable states (random choice) | one-deviation success | episodes deviated |",
              "|---|---|---|---|---|---|---|"]
    for group, s in summaries.items():
        for g, r in s["guides"].items():
            lines.append(f"| {group} | {g} | {format_number(r['auc'])} ({r['pairs']}) | {format_number(r['auc_early'])} ({r['pairs_early']}) | "
                         f"{format_number(r['top_rescues'])} ({format_number(r['random_rescues'])}) | {format_number(r['one_deviation'])} | "
                         f"{100 * r['deviated']:.0f}% |")
    return "\n".join(lines) + "\n"
