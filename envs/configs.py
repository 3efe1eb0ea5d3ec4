"""The MetaWorld benchmark's typed configs: its dataset kind and the schemas of its own trainers.

Importing this module registers, with hydra's ``ConfigStore``, the schemas the trainer YAMLs
name first in their defaults lists (``action_search_schema``, ``action_ranking_schema``,
``collect_rollouts_schema``, ``watch_episode_schema``; the protocol's own schemas come from
:mod:`torchrl_tdqc.experiment.configs`), and makes ``dataset.kind=metaworld`` checked by
:class:`MetaWorldDataset`. Every rule raises a ``ValueError`` naming the key, the value and
what is expected (:func:`~torchrl_tdqc.experiment.configs.validate`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from omegaconf import MISSING, OmegaConf

import envs.progress  # noqa: F401  (registers the task-progress methods, so configs can name them)
from torchrl_tdqc.experiment.configs import (
    SPLIT_NEEDS,
    DatasetSettings,
    MonitorTrainSettings,
    SearchTrainSettings,
    as_list,
    check_fit_values,
    check_split,
    check_quantiles,
    dataset_settings,
    fail,
    int_value,
    launcher_settings,
    logger_settings,
    non_negative,
    open_unit,
    positive,
    positive_int,
    register_dataset_kind,
    seed_list,
    store_schema,
    validate,
)

__all__ = [
    "MetaWorldDataset",
    "ActionSearchConfig",
    "ActionRankingConfig",
    "CollectConfig",
    "WatchConfig",
    "check_tasks",
    "recorded_config",
    "validate",
]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "trainers" / "config"


def check_tasks(key: str, suite: str, tasks: Any) -> None:
    """``suite`` a known suite, ``tasks`` (None: all) distinct names of its tasks."""
    from envs.suites import SUITES

    if suite not in SUITES:
        fail(key.rsplit(".", 1)[0] + ".suite" if "." in key else "suite", suite, f"one of {sorted(SUITES)}")
    if tasks is None:
        return
    tasks = as_list(key, tasks)
    unknown = [t for t in tasks if t not in SUITES[suite]]
    if unknown:
        raise ValueError(f"{key}: unknown task(s) {unknown} for suite {suite!r}; known tasks are {list(SUITES[suite])}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"{key}={tasks} repeats a task")


@dataclass
class MetaWorldDataset(DatasetSettings):
    """``dataset=mt10`` (``mt10_graded``, ``mt50``): the token policy's labelled MetaWorld rollouts."""

    suite: str = MISSING
    tasks: Optional[list[str]] = None
    num_episodes: int = MISSING
    seed: int = 0
    max_steps: int = MISSING
    num_workers: int = 2
    policy: Optional[dict[str, Any]] = None
    diversity: Optional[dict[str, Any]] = None
    deployment: Optional[dict[str, Any]] = None

    def __post_init__(self) -> None:
        check_tasks("dataset.tasks", str(self.suite), self.tasks)
        for name in ("num_episodes", "max_steps", "num_workers"):
            positive_int(f"dataset.{name}", getattr(self, name))
        if self.tasks is not None and len(self.tasks) < 2:
            raise ValueError(f"dataset.tasks={list(self.tasks)}: the dataset has {len(self.tasks)} "
                             f"task(s) and {SPLIT_NEEDS}; null takes the whole suite")

    def _tasks(self) -> list[str]:
        from envs.suites import SUITES

        return list(self.tasks or SUITES[str(self.suite)])

    def planned_episodes(self) -> int:
        return int(self.num_episodes) * len(self._tasks())

    def check_task_names(self, key: str, names: Sequence[str]) -> None:
        check_tasks(key, str(self.suite), names)
        if self.tasks:
            missing = sorted(set(names) - set(self.tasks))
            if missing:
                raise ValueError(f"{key}: {missing} are not among dataset.tasks {list(self.tasks)}")

    def check_cross_suite(self, suite: str) -> None:
        from envs.suites import SUITES

        if suite not in SUITES:
            fail("cross_suite", suite, f"null or one of {sorted(SUITES)}")


register_dataset_kind("metaworld", MetaWorldDataset)


@dataclass
class SeededSplit:
    """``split`` of a run on one split seed (the search): the protocol's split of that seed."""

    seed: int = MISSING
    unseen_fraction: float = MISSING
    train_fraction: float = MISSING

    def __post_init__(self) -> None:
        int_value("split.seed", self.seed)
        check_split(dataclasses.asdict(self))


@dataclass
class WatchSplit(SeededSplit):
    """``split`` of the watched episode: a seed's split, or the named unseen tasks."""

    unseen_tasks: Optional[list[str]] = MISSING


@dataclass
class SearchSettings:
    """``search``: the value-guided search (:class:`~torchrl_tdqc.search.ValueGuidedPolicy`)."""

    num_candidates: int = MISSING
    temperature: float = MISSING
    include_greedy: bool = MISSING
    dedupe: bool = MISSING
    depth: int = MISSING
    margin: float = MISSING
    search_until_step: Optional[int] = MISSING
    search_every: int = MISSING
    reuse_lookahead: bool = MISSING

    def __post_init__(self) -> None:
        positive_int("search.num_candidates", self.num_candidates)
        positive("search.temperature", self.temperature)
        positive_int("search.search_every", self.search_every)
        positive_int("search.depth", self.depth)
        non_negative("search.margin", self.margin)
        if self.margin and not self.include_greedy:
            raise ValueError(
                f"search.margin={self.margin}: the margin is over the greedy candidate's score; it needs "
                "search.include_greedy=true"
            )


@dataclass
class DiversitySettings:
    """``diversity``: a seeded share of episodes played off the greedy policy (:mod:`envs.diversity`)."""

    share: float = MISSING
    temperature: float = MISSING
    step_prob: float = MISSING
    seed: int = MISSING


@dataclass
class QGuideSettings:
    """``q_guide``: the simulator-free search's action-conditioned guide (:class:`~torchrl_tdqc.modules.RecurrentQGuide`)."""

    diversity: DiversitySettings = MISSING
    history: str = MISSING
    action: str = MISSING
    hidden_size: int = MISSING
    action_embed_size: int = MISSING
    head_hidden: int = MISSING
    train: dict[str, Any] = MISSING
    search_every: Optional[int] = MISSING
    search_until_step: Any = MISSING
    branches: Any = MISSING  # Any, not Optional[dict]: a dict override replaces the null (omegaconf cannot merge into None)

    def __post_init__(self) -> None:
        if self.branches is not None:
            from envs.branches import BranchSettings

            if not isinstance(self.branches, Mapping):
                fail("q_guide.branches", self.branches, "null or a mapping of envs.branches.BranchSettings' fields")
            try:
                BranchSettings(**self.branches)
            except TypeError as err:
                fields = [f.name for f in dataclasses.fields(BranchSettings)]
                raise ValueError(f"q_guide.branches={self.branches!r}: {err}; its keys are {fields}") from None
        for name in ("hidden_size", "action_embed_size"):
            positive_int(f"q_guide.{name}", getattr(self, name))
        if self.history not in ("token_probs", "token_entropy", "features"):
            fail("q_guide.history", self.history, "an action-independent history signal: 'token_probs', "
                 "'token_entropy' or 'features'")
        if self.action not in ("tokens", "action"):
            fail("q_guide.action", self.action, "'tokens' (token ids, embedded) or 'action' (the decoded env action)")
        if self.search_every is not None:
            positive_int("q_guide.search_every", self.search_every)
        until = self.search_until_step
        if until not in ("search", None) and (isinstance(until, bool) or not isinstance(until, int) or until < 0):
            fail("q_guide.search_until_step", until, "'search' (search.search_until_step), null (every step) or an "
                 "int >= 0")


@dataclass
class ActionSearchConfig:
    """``action_search.yaml``: value-guided search against compute on a split's unseen tasks."""

    dataset: Any = MISSING
    logger: Any = MISSING
    split: SeededSplit = MISSING
    predictors_from: Optional[str] = MISSING
    train: SearchTrainSettings = MISSING
    quantiles: list[float] = MISSING
    q_guide: QGuideSettings = MISSING
    search: SearchSettings = MISSING
    methods: list[str] = MISSING
    seeds: list[int] = MISSING
    episodes_per_task: int = MISSING
    max_steps: int = MISSING
    variation_seed_offset: int = MISSING
    tasks: Optional[list[str]] = MISSING
    task_group: str = MISSING
    workers: int = MISSING
    offline: bool = MISSING
    progress: bool = MISSING
    run_dir: str = MISSING

    def __post_init__(self) -> None:
        seed_list("seeds", self.seeds)
        for name in ("episodes_per_task", "max_steps"):
            positive_int(name, getattr(self, name))
        check_quantiles("quantiles", self.quantiles)
        if self.q_guide.train:
            # the Q-guide's overrides of train: the same ranges on the merged settings
            check_fit_values({**dataclasses.asdict(self.train), **self.q_guide.train})
        dataset = self.dataset = dataset_settings(self.dataset)
        if isinstance(dataset, MetaWorldDataset) and self.tasks is not None:
            check_tasks("tasks", str(dataset.suite), self.tasks)
        self.logger = logger_settings(self.logger)


@dataclass
class ActionRankingConfig(ActionSearchConfig):
    """``action_ranking.yaml``: the guides' ranking of candidates against their exact outcomes."""

    guides: list[str] = MISSING
    groups: list[str] = MISSING
    probe_every: int = MISSING
    max_probe_step: Optional[int] = MISSING
    early_step: int = MISSING
    depths: list[int] = MISSING
    summarise_from: Optional[str] = MISSING
    extra_guides: list[Any] = MISSING

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_int("probe_every", self.probe_every)
        for depth in as_list("depths", self.depths):
            positive_int("depths[]", depth)


@dataclass
class CollectConfig:
    """``collect_rollouts.yaml``: labelled rollouts of the token policy on a suite."""

    suite: str = MISSING
    tasks: Optional[list[str]] = MISSING
    num_episodes: int = MISSING
    seed: int = MISSING
    max_steps: int = MISSING
    num_workers: int = MISSING
    envs_per_worker: Optional[int] = MISSING
    frames_per_batch: int = MISSING
    shard_size: int = MISSING
    progress: bool = MISSING
    diversity: Optional[DiversitySettings] = MISSING
    policy: dict[str, Any] = MISSING
    launcher: Any = None
    #: the BC evaluation a ``size`` option sets for ``train_policy.py`` (unused here)
    evaluate: Any = None

    def __post_init__(self) -> None:
        check_tasks("tasks", str(self.suite), self.tasks)
        if self.launcher is not None:
            self.launcher = launcher_settings(self.launcher)
        for name in ("num_episodes", "max_steps", "num_workers", "frames_per_batch", "shard_size"):
            positive_int(name, getattr(self, name))
        share = self.diversity.share if self.diversity is not None else 0
        if self.envs_per_worker is not None:
            positive_int("envs_per_worker", self.envs_per_worker)
            if self.envs_per_worker > 1 and share:
                raise ValueError(
                    f"envs_per_worker={self.envs_per_worker} with diversity.share={share}: the diverse "
                    "policy acts one env at a time; set envs_per_worker=1 or null"
                )
        policy = dict(self.policy or {})
        if policy.get("suite") is not None and str(policy["suite"]) != str(self.suite):
            raise ValueError(
                f"policy.suite={policy['suite']!r} but suite={self.suite!r}: the rollouts need a policy trained on "
                "their own suite (its task one-hot is per suite)"
            )
        for name in ("num_demos", "steps", "batch_size"):
            if policy.get(name) is not None:
                positive_int(f"policy.{name}", policy[name])
        if policy.get("lr") is not None:
            positive("policy.lr", policy["lr"])
        if policy.get("action_noise") is not None:
            non_negative("policy.action_noise", policy["action_noise"])


@dataclass
class RenderSettings:
    size: int = MISSING
    frame_every: int = MISSING
    fps: int = MISSING

    def __post_init__(self) -> None:
        for name in ("size", "frame_every", "fps"):
            positive_int(f"render.{name}", getattr(self, name))
        if self.size < 16:
            fail("render.size", self.size, "an int >= 16 (pixels)")


@dataclass
class WatchConfig:
    """``watch_episode.yaml``: a rendered MetaWorld episode beside its live success probability."""

    dataset: Any = MISSING
    logger: Any = MISSING
    task: str = MISSING
    split: WatchSplit = MISSING
    method: str = MISSING
    predictor_from: Optional[str] = MISSING
    train: MonitorTrainSettings = MISSING
    alpha: float = MISSING
    side_by_side: bool = MISSING
    variation: int = MISSING
    max_variations: int = MISSING
    variation_seed_offset: int = MISSING
    max_steps: int = MISSING
    render: RenderSettings = MISSING
    mp4: bool = MISSING
    gif: bool = MISSING
    offline: bool = MISSING
    progress: bool = MISSING
    run_dir: str = MISSING

    def __post_init__(self) -> None:
        from torchrl_tdqc.experiment.methods import METHODS

        method = self.method
        if method not in METHODS or not METHODS[method].trained or not METHODS[method].has_brier:
            raise ValueError(f"method={method!r}: expected a learned P(success) method such as RNN-TDQC or RNN-BCE")
        if not METHODS[method].input_recorded:
            raise ValueError(f"method={method!r} reads {METHODS[method].in_key!r}, derived when a dataset is loaded; "
                             "the watched monitor reads what the env writes: choose a method that reads a recorded "
                             "signal (RNN-TDQC, RNN-BCE, RNN-TDQC-state, ...)")
        for name in ("max_steps", "max_variations"):
            positive_int(name, getattr(self, name))
        int_value("variation", self.variation, minimum=0)
        open_unit("alpha", self.alpha)
        if not (self.mp4 or self.gif):
            raise ValueError("mp4=false and gif=false: nothing to write; keep at least one")
        dataset = self.dataset = dataset_settings(self.dataset)
        if self.split.unseen_tasks is not None:
            # with the dataset: split.unseen_tasks must be among its tasks
            dataset.check_task_names("split.unseen_tasks", list(self.split.unseen_tasks))
        if isinstance(dataset, MetaWorldDataset):
            check_tasks("task", str(dataset.suite), [self.task])
        self.logger = logger_settings(self.logger)


def recorded_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The run's config as ``results.json`` records it: a ``dataset=path`` run keeps only the
    dataset keys that apply to a folder (what ``dataset/path.yaml`` defines), not the
    MetaWorld ``tasks``/``num_episodes`` an experiment file set for the suite it builds."""
    config = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    dataset = config.get("dataset")
    if isinstance(dataset, dict) and dataset.get("kind") == "path":
        applies = set(OmegaConf.load(CONFIG_DIR / "dataset" / "path.yaml"))
        config["dataset"] = {k: v for k, v in dataset.items() if k in applies}
    return config


store_schema("action_search_schema", ActionSearchConfig)
store_schema("action_ranking_schema", ActionRankingConfig)
store_schema("collect_rollouts_schema", CollectConfig)
store_schema("watch_episode_schema", WatchConfig)
