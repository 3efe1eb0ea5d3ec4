"""The MetaWorld side of the value-guided search experiment (``trainers/action_search.py``).

The methods a search run compares (:class:`SearchMethod`: greedy, temperature sampling,
"probs entropy" selection, guided search with a registry predictor, optionally under a
threshold), the run's inputs (the cached token policy and labelled dataset), its guides
(trained on the seen tasks' training episodes with the calibration experiment's
:func:`~torchrl_tdqc.experiment.methods.fit_learned`, saved and reloaded), the actor of each method over a
MetaWorld env with an exact save/step/restore lookahead, and the evaluation of one (seed,
task) block of seeded task variations, run in worker processes or in this one.
"""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
import multiprocessing
from pathlib import Path
import time
from typing import Any, Iterator, Sequence

from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule
import torch

from envs.bc import BCConfig, load_or_train_policy
from envs.cache import atomic_torch_save, cache_home
from envs.experiment_data import prepare_dataset
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed
from envs.policy import TokenPolicy
from envs.search import MetaWorldLookahead
from envs.suites import suite_tasks
from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.experiment.evaluation import split_arrays
from torchrl_tdqc.experiment.methods import METHODS, build_predictor, resolve_methods
from torchrl_tdqc.search import SamplingTokenPolicy, ValueGuidedPolicy
from torchrl_tdqc.experiment.methods import fit_learned

_PREDICTOR_FORMAT = "action_search.predictor/1"


# ----------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class SearchMethod:
    """One curve point of the figure.

    Attributes:
        name: as written in the config (``"greedy"``, ``"temperature"``, ``"probs_entropy"``,
            ``"lookahead"``, a predictor method such as ``"RNN-TDQC"``, or ``"RNN-TDQC@0.35"``
            for a threshold).
        kind: ``"greedy"``, ``"sample"``, ``"entropy"``, ``"lookahead"`` (the search with a
            constant guide: only the exact outcomes of lookaheads that end decide, which says
            what the learned value adds) or ``"value"``.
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
        if self.kind == "lookahead":
            return "Lookahead only (no value)"
        base = METHODS[self.predictor].display.replace(" (Ours)", "")
        return f"{base} guided" + ("" if self.threshold is None else f", thresh {self.threshold:g}")


def parse_methods(names: Sequence[str]) -> list[SearchMethod]:
    """The methods of the config, checked before any work.

    Examples:
        >>> [m.kind for m in parse_methods(["greedy", "temperature", "probs_entropy", "lookahead", "RNN-TDQC@0.35"])]
        ['greedy', 'sample', 'entropy', 'lookahead', 'value']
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
        elif name == "lookahead":
            methods.append(SearchMethod(name, "lookahead"))
        else:
            predictor, _, threshold = name.partition("@")
            try:
                spec = resolve_methods([predictor])[0]
            except ValueError as error:
                raise ValueError(
                    f"methods: {name!r} is neither 'greedy', 'temperature', 'probs_entropy', 'lookahead' nor a "
                    f"predictor method[@threshold]: {error}"
                ) from None
            if not spec.trained or not spec.has_brier:
                raise ValueError(
                    f"methods: {name!r}: guided search needs a learned predictor of P(success) "
                    f"(e.g. RNN-TDQC, RNN-BCE, SAFE-RNN-TDQC, SAFE-MLP-TDQC); {spec.name} is a {spec.family} "
                    f"{spec.predictor} method"
                )
            if not spec.input_recorded:
                raise ValueError(f"methods: {name!r} reads {spec.in_key!r}, derived when a dataset is loaded; a "
                                 "search guide reads what the env writes (e.g. RNN-TDQC, SAFE-MLP-TDQC)")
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
    """One primer per distinct recurrent-state key (methods use one predictor at a time).

    Per-step predictors (SAFE-MLP) carry no state and get none.
    """
    seen: dict = {}
    for name, net in predictors.items():
        if not hasattr(net, "make_tensordict_primer"):
            continue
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
class _Half(torch.nn.Module):
    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.full((*observation.shape[:-1], 1), 0.5, dtype=observation.dtype)


def constant_guide() -> TensorDictModule:
    """A guide that rates every state 0.5: the search then moves only on exact outcomes
    (a lookahead that reaches success, or ends without it), never on a learned value."""
    return TensorDictModule(_Half(), in_keys=["observation"], out_keys=["state_value"])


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
        margin=float(search.get("margin", 0.0)), search_until_step=None if until is None else int(until),
        search_every=int(search.get("search_every", 1)), generator=generator,
    )
    if method.kind == "entropy":
        return ValueGuidedPolicy(selection="entropy", **common)
    if method.kind == "lookahead":
        return ValueGuidedPolicy(predictor=constant_guide(), **common)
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
        for method in methods:
            # The same candidate stream for every method (common random numbers): at a state two
            # guided methods both reach, they choose among the same candidates, so the paired
            # comparison sees the guides' difference; adding a method changes no other's numbers.
            generator = torch.Generator().manual_seed(seed * 1_000_003 + suite_tasks(suite).index(task))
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


