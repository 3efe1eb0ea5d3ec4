"""Value-guided test-time action search on unseen MetaWorld tasks: success against compute.

    python trainers/action_search.py                                  # default (~20 min, 2 cores)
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
   searching only when its predicted failure exceeds a threshold;
4. report success per task and on average (mean +- standard error over seeds) against the
   mean extra simulator steps per episode, and an exact McNemar test of each method
   against greedy (and guide against guide, threshold against full search) on the matched
   episodes: ``results.md``, ``summary.csv``, ``episodes.csv``, ``results.json`` and
   ``success_vs_compute.png`` in the run folder.

Everything is fixed by the seeds: the split (``split.seed``), each seed's predictor
initialisation and training order, its task variations and its candidate sampling;
``workers`` only spreads the seeds' training and the (seed, task) blocks over processes.
"""
from __future__ import annotations

import csv
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import generate_exp_name
from tqdm.auto import tqdm

from envs.bc import BCConfig, load_or_train_policy
from envs.cache import atomic_torch_save, cache_home
from envs.config_checks import check_action_search_config
from envs.experiment_data import prepare_dataset
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed
from envs.policy import TokenPolicy
from envs.search import MetaWorldLookahead
from envs.suites import suite_tasks
from torchrl_tdqc.data import atomic_file, load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.evaluation import split_arrays
from torchrl_tdqc.loggers import make_logger
from torchrl_tdqc.methods import METHODS, MethodSpec, build_predictor, resolve_methods
from torchrl_tdqc.search import SamplingTokenPolicy, ValueGuidedPolicy
from torchrl_tdqc.stats import mcnemar_exact
from torchrl_tdqc.training import fit_learned

_PREDICTOR_FORMAT = "action_search.predictor/1"


# ----------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class SearchMethod:
    """One curve point of the figure.

    Attributes:
        name: as written in the config (``"greedy"``, ``"temperature"``, ``"probs_entropy"``,
            a predictor method such as ``"RNN-TDQC"``, or ``"RNN-TDQC@0.35"`` for a threshold).
        kind: ``"greedy"``, ``"sample"``, ``"entropy"`` or ``"value"``.
        predictor: registry name of the guiding predictor (``"value"`` only).
        threshold: search only when predicted failure exceeds it (``None``: always).
    """

    name: str
    kind: str
    predictor: str | None = None
    threshold: float | None = None

    def display(self, temperature: float) -> str:
        if self.kind == "greedy":
            return "Greedy"
        if self.kind == "sample":
            return f"Temperature {temperature:g} (no search)"
        if self.kind == "entropy":
            return "Probs entropy"
        base = METHODS[self.predictor].display.replace(" (Ours)", "")
        return f"{base} guided" + ("" if self.threshold is None else f", thresh {self.threshold:g}")


def parse_methods(names: Sequence[str]) -> list[SearchMethod]:
    """The methods of the config, checked before any work.

    Examples:
        >>> [m.kind for m in parse_methods(["greedy", "temperature", "probs_entropy", "RNN-TDQC@0.35"])]
        ['greedy', 'sample', 'entropy', 'value']
    """
    if not names:
        raise ValueError("methods: the list is empty")
    methods = []
    for raw in names:
        name = str(raw)
        if name == "greedy":
            methods.append(SearchMethod(name, "greedy"))
        elif name == "temperature":
            methods.append(SearchMethod(name, "sample"))
        elif name == "probs_entropy":
            methods.append(SearchMethod(name, "entropy"))
        else:
            predictor, _, threshold = name.partition("@")
            try:
                spec = resolve_methods([predictor])[0]
            except ValueError as error:
                raise ValueError(
                    f"methods: {name!r} is neither 'greedy', 'temperature', 'probs_entropy' nor a "
                    f"predictor method[@threshold]: {error}"
                ) from None
            if not spec.trained or not spec.has_brier:
                raise ValueError(
                    f"methods: {name!r}: guided search needs a learned predictor of P(success) "
                    f"(e.g. RNN-TDQC, RNN-BCE, SAFE-RNN-TDQC, SAFE-MLP-TDQC); {spec.name} is a {spec.family} "
                    f"{spec.predictor} method"
                )
            value = None
            if threshold:
                try:
                    value = float(threshold)
                except ValueError:
                    raise ValueError(f"methods: {name!r}: threshold {threshold!r} is not a number") from None
                if not 0.0 <= value <= 1.0:
                    raise ValueError(f"methods: {name!r}: threshold {value} is a failure level, expected in [0, 1]")
            methods.append(SearchMethod(name, "value", spec.name, value))
    if len({m.name for m in methods}) != len(methods):
        raise ValueError(f"methods: repeated entries in {list(names)}")
    return methods


# ----------------------------------------------------------------------------- inputs
def load_inputs(cfg: DictConfig) -> tuple[TokenPolicy, Any, dict, Path]:
    """The cached token policy and calibration dataset (built first if missing and allowed).

    The dataset is the calibration experiment's (``dataset`` config group, the same cache
    as ``offline_calibrate``); the policy is the one that collected it.
    """
    path = prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home())
    td, metadata = load_dataset(path)
    bc = metadata.get("bc_config")
    if bc is None:
        bc = dict(suite=str(cfg.dataset.suite), **dict(cfg.dataset.get("policy") or {}))
    policy, _ = load_or_train_policy(BCConfig(**bc))
    return policy, td, metadata, path


# ----------------------------------------------------------------------------- predictors
def train_predictors(names: Sequence[str], split: Any, seed: int, cfg: DictConfig) -> tuple[dict, dict]:
    """Each named predictor trained on ``split.train``, early-stopped on val-seen (as offline_calibrate)."""
    train = to_padded_episodes(split.train)
    val = to_padded_episodes(split.val_seen)
    settings = OmegaConf.to_container(cfg.train, resolve=True)
    predictors, report = {}, {}
    for name in names:
        torch.manual_seed(seed)
        start = time.perf_counter()
        net, summary = fit_learned(
            METHODS[name], train, val, split_arrays(val), hparams={"lr": settings["lr"]}, settings=settings,
            seed=seed, progress=bool(cfg.progress), desc=f"seed {seed} {name}",
        )
        predictors[name] = net.eval().requires_grad_(False)
        summary.pop("history")
        report[name] = dict(summary, seconds=round(time.perf_counter() - start, 1))
    return predictors, report


def save_predictors(predictors: dict, shapes: dict, seed: int, cfg: DictConfig, run_dir: Path) -> None:
    """``<run>/predictors/seed<k>/<method>.pt``, reloadable with ``predictors_from=<run>``."""
    folder = run_dir / "predictors" / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    model = OmegaConf.to_container(cfg.train.model, resolve=True)
    for name, net in predictors.items():
        payload = dict(format=_PREDICTOR_FORMAT, method=name, input_shape=list(shapes[name]), model=model,
                       state_dict=net.state_dict())
        atomic_torch_save(payload, folder / f"{name}.pt")


def load_predictors(names: Sequence[str], seed: int, source: str) -> dict:
    """Predictors saved by :func:`save_predictors` in the run folder ``source``."""
    predictors = {}
    for name in names:
        path = Path(source).expanduser() / "predictors" / f"seed{seed}" / f"{name}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"predictors_from={source}: no {path} (seed {seed}, method {name})")
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if payload.get("format") != _PREDICTOR_FORMAT or payload.get("method") != name:
            raise ValueError(f"{path}: not an action_search predictor of {name} (format {payload.get('format')!r})")
        net = build_predictor(METHODS[name], payload["input_shape"], payload["model"])
        net.load_state_dict(payload["state_dict"])
        predictors[name] = net.eval().requires_grad_(False)
    return predictors


def add_primers(env, predictors: dict) -> None:
    """One primer per distinct recurrent-state key (methods use one predictor at a time)."""
    seen: dict = {}
    for name, net in predictors.items():
        primer = net.make_tensordict_primer()
        for key, spec in primer.primers.items(True, True):
            if key in seen and seen[key][1] != spec.shape:
                raise ValueError(
                    f"predictors {seen[key][0]} and {name} share the recurrent-state key {key!r} with different "
                    f"shapes {tuple(seen[key][1])} and {tuple(spec.shape)}"
                )
        if all(key in seen for key in primer.primers.keys(True, True)):
            continue
        for key, spec in primer.primers.items(True, True):
            seen[key] = (name, spec.shape)
        env.append_transform(primer)


# ----------------------------------------------------------------------------- evaluation
def make_actor(method: SearchMethod, policy, predictors, env, generator, cfg: DictConfig):
    search = cfg.search
    if method.kind == "greedy":
        return SamplingTokenPolicy(policy=policy)
    if method.kind == "sample":
        return SamplingTokenPolicy(policy=policy, temperature=float(search.temperature), generator=generator)
    until = search.get("search_until_step")
    common = dict(
        policy=policy, lookahead=MetaWorldLookahead(env, policy=policy, depth=int(search.get("depth", 1))),
        num_candidates=int(search.num_candidates), temperature=float(search.temperature),
        include_greedy=bool(search.include_greedy), dedupe=bool(search.get("dedupe", False)),
        search_until_step=None if until is None else int(until), generator=generator,
    )
    if method.kind == "entropy":
        return ValueGuidedPolicy(selection="entropy", **common)
    return ValueGuidedPolicy(predictor=predictors[method.predictor], threshold=method.threshold, **common)


def deviated_steps(rollout, policy) -> int:
    """Steps of ``rollout`` whose executed tokens differ from the greedy (argmax) ones at the same state."""
    keys = policy.tensor_keys
    tokens = rollout.get(keys.action_tokens)[:, 0]
    return int((tokens != rollout.get(keys.action_logits)[:, 0].argmax(-1)).any(-1).sum())


def evaluate_task(
    task: str, suite: str, methods: Sequence[SearchMethod], policy, predictors, seed: int, cfg: DictConfig
) -> list[dict]:
    """Plays the same ``episodes_per_task`` variations of ``task`` with every method."""
    n = int(cfg.episodes_per_task)
    variations = [variation_seed(int(cfg.variation_seed_offset) + seed, task, i) for i in range(n)]
    # One env per (seed, task): its schedule replays the variations once per method.
    schedule = [EpisodeSpec(task, v, i) for _ in methods for i, v in enumerate(variations)]
    env = make_schedule_env(suite, schedule, max_steps=int(cfg.max_steps), repeat=False)
    add_primers(env, predictors)
    rows = []
    try:
        for m, method in enumerate(methods):
            generator = torch.Generator().manual_seed(seed * 1_000_003 + m * 7919 + suite_tasks(suite).index(task))
            actor = make_actor(method, policy, predictors, env, generator, cfg)
            for i, v in enumerate(variations):
                rollout = env.rollout(int(cfg.max_steps), actor, break_when_any_done=True)
                assert int(rollout["episode_index"][0]) == i and int(rollout["step_count"][0]) == 0
                rows.append(
                    dict(
                        seed=seed, method=method.name, task=task, episode=i, variation_seed=v,
                        success=float(rollout["next", "success"].max() > 0),
                        length=int(rollout.batch_size[0]),
                        extra_sim_steps=int(rollout["extra_sim_steps"].sum()),
                        searched_steps=int(rollout["searched"].sum()),
                        deviated_steps=deviated_steps(rollout, policy),
                    )
                )
    finally:
        env.close()
    return rows


def _init_worker() -> None:
    torch.set_num_threads(1)  # as the parent: the same rounding, whichever process trains or plays


def run_jobs(fn, jobs: Sequence[tuple], workers: int) -> Iterator:
    """``fn(*job)`` for each job, in order as each finishes, in ``workers`` spawned processes when
    ``workers > 1`` (same order, same numbers: every job is seeded on its own)."""
    if workers <= 1 or len(jobs) <= 1:
        yield from (fn(*job) for job in jobs)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context, initializer=_init_worker) as pool:
        yield from pool.map(fn, *zip(*jobs))


def seed_predictors(names: Sequence[str], seed: int, cfg: DictConfig, split: Any = None) -> tuple[dict, Any]:
    """One seed's guides: loaded from ``predictors_from``, or trained (on ``split``, loaded from the cache if None)."""
    if cfg.predictors_from is not None:
        return load_predictors(names, seed, str(cfg.predictors_from)), "loaded"
    if split is None:
        td, _ = load_dataset(prepare_dataset(cfg.dataset, offline=True, cache_root=cache_home()))
        split = split_by_task(td, seed=int(cfg.split.seed), unseen_fraction=float(cfg.split.unseen_fraction),
                              train_fraction=float(cfg.split.train_fraction))
    return train_predictors(names, split, seed, cfg)


# ----------------------------------------------------------------------------- report
def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (ddof 1; NaN with one value)."""
    x = np.asarray(values, dtype=float)
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return float(x.mean()), se


def summarise(rows: list[dict], methods: Sequence[SearchMethod], tasks: Sequence[str], seeds: Sequence[int]) -> list[dict]:
    """Per method: success per task and on average, extra steps per episode, mean +- SE over seeds."""
    summary = []
    for method in methods:
        mine = [r for r in rows if r["method"] == method.name]
        entry: dict[str, Any] = dict(method=method.name)
        per_seed_avg, per_seed_extra, per_seed_searched, per_seed_len = [], [], [], []
        for task in tasks:
            per_seed = [np.mean([r["success"] for r in mine if r["seed"] == s and r["task"] == task]) for s in seeds]
            entry[f"success/{task}"] = mean_se(per_seed)
        for s in seeds:
            ep = [r for r in mine if r["seed"] == s]
            per_seed_avg.append(np.mean([np.mean([r["success"] for r in ep if r["task"] == t]) for t in tasks]))
            per_seed_extra.append(np.mean([r["extra_sim_steps"] for r in ep]))
            per_seed_searched.append(np.sum([r["searched_steps"] for r in ep]) / np.sum([r["length"] for r in ep]))
            per_seed_len.append(np.mean([r["length"] for r in ep]))
        entry["success/average"] = mean_se(per_seed_avg)
        entry["extra_sim_steps"] = mean_se(per_seed_extra)
        entry["searched_fraction"] = mean_se(per_seed_searched)
        entry["episode_length"] = mean_se(per_seed_len)
        entry["per_seed_average"] = [float(v) for v in per_seed_avg]
        summary.append(entry)
    return summary


def paired_differences(rows: list[dict], a: str, b: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Method ``a`` minus ``b``: per-seed average success difference, and matched-episode wins/losses."""
    def avg(method, s):
        ep = [r for r in rows if r["method"] == method and r["seed"] == s]
        tasks = sorted({r["task"] for r in ep})
        return np.mean([np.mean([r["success"] for r in ep if r["task"] == t]) for t in tasks])

    diff = mean_se([avg(a, s) - avg(b, s) for s in seeds])
    key = lambda r: (r["seed"], r["task"], r["episode"])  # noqa: E731
    other = {key(r): r["success"] for r in rows if r["method"] == b}
    mine = [r for r in rows if r["method"] == a]
    test = mcnemar_exact([r["success"] for r in mine], [other[key(r)] for r in mine])
    return dict(a=a, b=b, difference=diff, wins=test.b, losses=test.c, episodes=test.n, p_value=test.p_value)


def comparison_pairs(methods: Sequence[SearchMethod]) -> list[tuple[str, str]]:
    """The paired tests of the report: every method against greedy, each guided search against the
    other guides' (same threshold) and against probs-entropy, each threshold variant against its full search.

    Examples:
        >>> comparison_pairs(parse_methods(["greedy", "RNN-BCE", "RNN-TDQC", "RNN-TDQC@0.3"]))  # doctest: +NORMALIZE_WHITESPACE
        [('RNN-BCE', 'greedy'), ('RNN-TDQC', 'greedy'), ('RNN-TDQC@0.3', 'greedy'),
         ('RNN-TDQC', 'RNN-BCE'), ('RNN-TDQC@0.3', 'RNN-TDQC')]
    """
    names = {m.name for m in methods}
    pairs = [(m.name, "greedy") for m in methods if m.name != "greedy" and "greedy" in names]
    guided = [m for m in methods if m.kind == "value"]
    for i, a in enumerate(guided):
        for b in guided[:i]:
            if a.threshold == b.threshold:
                pairs.append((a.name, b.name))
        if a.threshold is None:
            pairs += [(a.name, m.name) for m in methods if m.kind == "entropy"]
        elif a.predictor in names:
            pairs.append((a.name, a.predictor))
    return pairs


def _cell(value: tuple[float, float], digits: int = 2) -> str:
    mean, se = value
    return f"{mean:.{digits}f}" if math.isnan(se) else f"{mean:.{digits}f} ± {se:.{digits}f}"


def table_markdown(summary, methods, tasks, temperature: float) -> str:
    header = ["Method", *[t.replace("-v3", "") for t in tasks], "Average", "Extra sim steps / episode", "Searched steps", "Episode length"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for entry, method in zip(summary, methods):
        cells = [method.display(temperature)]
        cells += [_cell(entry[f"success/{t}"]) for t in tasks]
        cells += [f"**{_cell(entry['success/average'])}**", _cell(entry["extra_sim_steps"], 0),
                  f"{100 * entry['searched_fraction'][0]:.0f}%", _cell(entry["episode_length"], 0)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot_success_vs_compute(path: Path, summary, methods, temperature: float, title: str, group: str = "unseen") -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for entry, method in zip(summary, methods):
        (x, xe), (y, ye) = entry["extra_sim_steps"], entry["success/average"]
        marker = {"greedy": "s", "sample": "D", "entropy": "^"}.get(method.kind, "o")
        ax.errorbar(x, y, xerr=None if math.isnan(xe) else xe, yerr=None if math.isnan(ye) else ye,
                    fmt=marker, capsize=3, label=method.display(temperature))
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("extra simulator steps per episode (lookahead)")
    ax.set_ylabel(f"success rate on {group} tasks")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130)


# ----------------------------------------------------------------------------- main
@hydra.main(version_base=None, config_path="config", config_name="action_search")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    started = time.perf_counter()
    check_action_search_config(cfg)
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
    print(f"run folder: {run_dir}\n{group} tasks (split seed {cfg.split.seed}): {tasks}\nmethods: {[m.name for m in methods]}")

    rows: list[dict] = []
    training: dict[str, Any] = {}
    tick = time.perf_counter()
    # Every seed's guides first, then every (seed, task) block: both sets of jobs are independent.
    trained = list(run_jobs(seed_predictors, [(predictor_names, seed, cfg, split if workers == 1 else None) for seed in seeds],
                       workers))
    predictors = {}
    for seed, (nets, report) in zip(seeds, trained):
        predictors[seed], training[str(seed)] = nets, report
        if cfg.predictors_from is None:
            shapes = {n: split.train.get(METHODS[n].in_key).shape[1:] for n in predictor_names}
            save_predictors(nets, shapes, seed, cfg, run_dir)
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

    header = (
        f"{group.capitalize()} tasks {tasks} (split seed {cfg.split.seed}), seeds {seeds}, {cfg.episodes_per_task} episodes "
        f"per task and seed, max {cfg.max_steps} steps, M = {cfg.search.num_candidates}, "
        f"temperature {temperature:g}{', greedy action among the candidates' if cfg.search.include_greedy else ''}"
        f"{', duplicate candidates dropped' if cfg.search.get('dedupe') else ''}"
        f"{f', lookahead depth {cfg.search.depth}' if int(cfg.search.get('depth', 1)) > 1 else ''}"
        f"{f', search only at steps <= {cfg.search.search_until_step}' if cfg.search.get('search_until_step') is not None else ''}. "
        f"Success: mean ± standard error over seeds. Paired tests: exact McNemar on the matched episodes "
        f"(same seed, task and variation), two-sided."
    )
    lines = [f"# Value-guided action search\n\n{header}\n\n{table}\n\n## Paired differences (a - b)\n",
             "| a | b | average success difference | matched episodes a only / b only (of n) | McNemar p |",
             "|---|---|---|---|---|"]
    for c in comparisons:
        lines.append(f"| {c['a']} | {c['b']} | {_cell(c['difference'], 3)} | {c['wins']} / {c['losses']} "
                     f"(of {c['episodes']}) | {c['p_value']:.3g} |")
    markdown = "\n".join(lines) + "\n"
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
