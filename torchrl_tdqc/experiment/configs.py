"""Typed configs of the experiments: dataclass schemas registered with hydra's ``ConfigStore``.

A trainer's YAML (``trainers/config``) names its schema first in its defaults list, so hydra
checks types and refuses unknown keys while it composes (``train.lr=abc`` and ``train.epochz=3``
never reach the script). :func:`validate` then turns the composed config into the schema's
dataclasses: their ``__post_init__`` hold every range and cross-field rule (seeds disjoint,
fractions in range, alphas the planned data can calibrate, ...), and keys added with hydra's
``+key=value`` are refused there with the closest known key. The YAML files hold the defaults
(every schema field is required: a default has one home); the dataclasses hold the rules.

Each failure is a ``ValueError`` that names the config key, the value found and what is
expected, raised before any dataset, policy or job work, so a typo costs seconds.

The generic parts live here (training settings, splits, seeds, tuning, evaluation, launchers,
loggers, the ``synthetic`` and ``path`` datasets); a benchmark registers its own dataset kinds
(:func:`register_dataset_kind`) and its trainers' top-level schemas (``envs.configs`` for
MetaWorld).
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Optional

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from torchrl_tdqc.experiment.evaluation import evaluation_conventions
from torchrl_tdqc.experiment.loggers import LOGGER_BACKENDS
from torchrl_tdqc.experiment.reference import reference_folds
from torchrl_tdqc.metrics import resolve_metric

__all__ = [
    "fail",
    "positive_int",
    "positive",
    "non_negative",
    "open_unit",
    "int_value",
    "as_list",
    "seed_list",
    "check_quantiles",
    "check_fit_values",
    "check_mapping",
    "TrainSettings",
    "SplitSettings",
    "check_split",
    "SeedSettings",
    "TuningSettings",
    "EvaluationSettings",
    "AblationSettings",
    "LauncherSettings",
    "LoggerSettings",
    "DatasetSettings",
    "SyntheticDataset",
    "PathDataset",
    "register_dataset_kind",
    "dataset_settings",
    "launcher_settings",
    "logger_settings",
    "SPLIT_NEEDS",
    "OfflineCalibrateConfig",
    "TransferCurveConfig",
    "TransferSignalsConfig",
    "SyntheticDemoConfig",
    "SearchTrainSettings",
    "MonitorTrainSettings",
    "validate",
    "store_schema",
]


# ------------------------------------------------------------------------------ value rules
def fail(key: str, value: Any, expected: str) -> None:
    """Raises the one error shape of a bad setting: ``key=value: expected ...``."""
    raise ValueError(f"{key}={value!r}: expected {expected}")


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        fail(key, value, "a finite number")
    return float(value)


def positive_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        fail(key, value, "an int >= 1")
    return int(value)


def int_value(key: str, value: Any, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        fail(key, value, "an int" if minimum is None else f"an int >= {minimum}")
    return int(value)


def positive(key: str, value: Any) -> float:
    if _number(key, value) <= 0:
        fail(key, value, "a number > 0")
    return float(value)


def non_negative(key: str, value: Any) -> float:
    if _number(key, value) < 0:
        fail(key, value, "a number >= 0")
    return float(value)


def open_unit(key: str, value: Any) -> float:
    if not 0 < _number(key, value) < 1:
        fail(key, value, "a number in the open interval (0, 1)")
    return float(value)


def as_list(key: str, value: Any, *, empty_ok: bool = False) -> list:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        fail(key, value, "a list")
    if not value and not empty_ok:
        fail(key, list(value), "a non-empty list")
    return list(value)


def seed_list(key: str, value: Any, *, empty_ok: bool = False) -> list[int]:
    seeds = as_list(key, value, empty_ok=empty_ok)
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int):
            fail(key, seeds, "a list of int seeds")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{key}={seeds} repeats a seed")
    return seeds


def check_quantiles(key: str, value: Any) -> None:
    for q in as_list(key, value):
        if not 0 <= _number(key, q) <= 1:
            fail(key, list(value), "quantiles in [0, 1]")


def check_mapping(key: str, value: Any, known: Sequence[str]) -> None:
    """Refuses keys of ``value`` not in ``known``, naming the closest known one."""
    for name in value:
        if name not in known:
            close = difflib.get_close_matches(str(name), sorted(known), n=1)
            prefix = key + "." if key else ""
            hint = f"did you mean {prefix}{close[0]}? " if close else ""
            raise ValueError(f"{prefix}{name}: unknown config key ({hint}known keys here: {sorted(known)})")


def check_fit_values(values: Mapping[str, Any], prefix: str = "train") -> None:
    """The training settings' ranges, wherever they are set (``train``, a ``tuning.grid`` point).

    ``epochs``, ``patience``, ``batch_episodes`` / ``batch_size``, ``target_update_interval``
    ints >= 1, ``min_epochs`` >= 0, ``lr`` > 0, ``weight_decay`` >= 0, ``grad_clip`` > 0,
    ``select_by`` a selection metric, ``class_weights`` null or ``"balanced"``, model sizes >= 1.
    """
    for name in ("epochs", "batch_episodes", "batch_size", "target_update_interval", "patience"):
        if values.get(name) is not None:
            positive_int(f"{prefix}.{name}", values[name])
    if values.get("min_epochs") is not None:
        int_value(f"{prefix}.min_epochs", values["min_epochs"], minimum=0)
    if "lr" in values:
        positive(f"{prefix}.lr", values["lr"])
    if values.get("weight_decay") is not None:
        non_negative(f"{prefix}.weight_decay", values["weight_decay"])
    if values.get("grad_clip") is not None:
        positive(f"{prefix}.grad_clip", values["grad_clip"])
    if values.get("select_by") is not None:
        resolve_metric(values["select_by"], where=f"{prefix}.select_by", expected="null (the method's own) or ")
    if values.get("class_weights") not in (None, "balanced"):
        fail(f"{prefix}.class_weights", values["class_weights"], "null or 'balanced'")
    for name, size in dict(values.get("model") or {}).items():
        positive_int(f"{prefix}.model.{name}", size)


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


# ------------------------------------------------------------------------------ sections
class _FitRules:
    """The training settings' rules (:func:`check_fit_values`) for each trainer's ``train`` schema.

    The schemas differ only in which keys their YAML sets (and in what order, which the composed
    config and a run's recorded config keep), so they share this and not their fields.
    """

    def __post_init__(self) -> None:
        check_fit_values(_fields(self))


@dataclass
class TrainSettings(_FitRules):
    """``train``: the learned methods' fit (:func:`~torchrl_tdqc.experiment.methods.fit_learned`)."""

    lr: float = MISSING
    epochs: int = MISSING
    patience: int = MISSING
    batch_episodes: int = MISSING
    weight_decay: float = MISSING
    target_update_interval: int = MISSING
    class_weights: Optional[str] = MISSING
    grad_clip: Optional[float] = MISSING
    select_by: Optional[str] = MISSING
    task_input: bool = MISSING
    model: dict[str, int] = MISSING


@dataclass
class SearchTrainSettings(_FitRules):
    """``train`` of the search and its guides: no selection override, a minimum epoch count."""

    lr: float = MISSING
    epochs: int = MISSING
    patience: int = MISSING
    min_epochs: int = MISSING
    batch_episodes: int = MISSING
    weight_decay: float = MISSING
    target_update_interval: int = MISSING
    class_weights: Optional[str] = MISSING
    grad_clip: Optional[float] = MISSING
    model: dict[str, int] = MISSING


@dataclass
class MonitorTrainSettings(_FitRules):
    """``train`` of a watched monitor's predictor."""

    lr: float = MISSING
    epochs: int = MISSING
    patience: int = MISSING
    batch_episodes: int = MISSING
    weight_decay: float = MISSING
    target_update_interval: int = MISSING
    class_weights: Optional[str] = MISSING
    grad_clip: Optional[float] = MISSING
    model: dict[str, int] = MISSING


@dataclass
class SplitSettings:
    """``split``: the seen/unseen task split of each seed (:func:`~torchrl_tdqc.experiment.jobs`)."""

    unseen_fraction: float = MISSING
    train_fraction: float = MISSING
    unseen_tasks: Optional[list[str]] = MISSING
    num_seen_tasks: Optional[int] = MISSING

    def __post_init__(self) -> None:
        check_split(_fields(self))


def check_split(split: Mapping[str, Any]) -> None:
    """Fractions in (0, 1), ``num_seen_tasks`` >= 1, ``unseen_tasks`` distinct names."""
    for name in ("unseen_fraction", "train_fraction"):
        if name in split:
            open_unit(f"split.{name}", split[name])
    if split.get("num_seen_tasks") is not None:
        positive_int("split.num_seen_tasks", split["num_seen_tasks"])
    if split.get("unseen_tasks") is not None:
        names = as_list("split.unseen_tasks", split["unseen_tasks"])
        if not names or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            fail("split.unseen_tasks", names, "null or a non-empty list of distinct task names")


@dataclass
class SeedSettings:
    """``seeds``: tuning seeds choose hyperparameters, evaluation seeds report; never both."""

    tuning: list[int] = MISSING
    eval: list[int] = MISSING

    def __post_init__(self) -> None:
        from torchrl_tdqc.experiment.inputs import check_seeds

        for name, seeds in (("seeds.tuning", self.tuning), ("seeds.eval", self.eval)):
            if not isinstance(seeds, Sequence) or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
                fail(name, seeds, "a list of int seeds")
        check_seeds(self.tuning, self.eval)


@dataclass
class TuningSettings:
    """``tuning``: the grid searched on the tuning seeds (each point overrides a ``train`` setting)."""

    enabled: bool = MISSING
    grid: dict[str, Any] = MISSING

    def __post_init__(self) -> None:
        if not self.enabled:
            return
        for name, values in dict(self.grid or {}).items():
            # a grid point overrides a train setting: the same ranges apply
            for value in as_list(f"tuning.grid.{name}", values):
                check_fit_values({name: value}, prefix=f"tuning.grid.{name}[]")


@dataclass
class EvaluationSettings:
    """``evaluation``: time quantiles, ECE bins, the conformal alphas, the conventions."""

    quantiles: list[float] = MISSING
    ece_bins: Optional[int] = MISSING
    alphas: list[float] = MISSING
    fit_fraction: float = MISSING
    example_alpha: Optional[float] = MISSING
    example_method: Optional[str] = MISSING
    reference_folds: Optional[str] = MISSING
    conventions: Optional[dict[str, str]] = MISSING

    def __post_init__(self) -> None:
        from torchrl_tdqc.experiment.methods import resolve_methods

        check_quantiles("evaluation.quantiles", self.quantiles)
        if self.ece_bins is not None:
            positive_int("evaluation.ece_bins", self.ece_bins)
        for alpha in as_list("evaluation.alphas", self.alphas):
            open_unit("evaluation.alphas[]", alpha)
        for name in ("fit_fraction", "example_alpha"):
            if getattr(self, name) is not None:
                open_unit(f"evaluation.{name}", getattr(self, name))
        evaluation_conventions(None if self.conventions is None else dict(self.conventions))
        reference_folds(self.reference_folds)
        if self.example_method is not None:
            # a known method that is not run falls back to the first method drawn; a typo is an error
            try:
                resolve_methods([self.example_method])
            except ValueError as err:
                raise ValueError(f"evaluation.example_method={self.example_method!r}: {err}") from None


@dataclass
class AblationSettings:
    """``ablation``: the failed-episode fractions and the methods they retrain."""

    failed_fractions: list[float] = MISSING
    failed_methods: list[str] = MISSING

    def __post_init__(self) -> None:
        fractions = as_list("ablation.failed_fractions", self.failed_fractions)
        for f in fractions:
            if not 0 < _number("ablation.failed_fractions", f) <= 1:
                fail("ablation.failed_fractions", fractions, "fractions in (0, 1] (1.0 keeps every failed episode)")


@dataclass
class LauncherSettings:
    """``launcher`` (``trainers/config/launcher``): where jobs run (:mod:`~torchrl_tdqc.experiment.launchers`)."""

    name: str = "local"
    num_workers: Optional[int] = None
    address: Optional[str] = None
    num_cpus: Optional[int] = None
    num_cpus_per_job: float = 1
    runtime_env: Optional[dict[str, Any]] = None

    def __post_init__(self) -> None:
        if self.name not in ("local", "ray"):
            fail("launcher.name", self.name, "'local' or 'ray'")
        if self.num_workers is not None:
            positive_int("launcher.num_workers", self.num_workers)
        if self.name == "ray":
            if self.num_cpus is not None:
                positive_int("launcher.num_cpus", self.num_cpus)
            positive("launcher.num_cpus_per_job", self.num_cpus_per_job)


@dataclass
class LoggerSettings:
    """``logger`` (``trainers/config/logger``): a TorchRL logger backend (:mod:`~torchrl_tdqc.experiment.loggers`)."""

    backend: Optional[str] = "wandb"
    project: Optional[str] = None
    offline: Optional[bool] = None

    def __post_init__(self) -> None:
        if self.backend not in (*LOGGER_BACKENDS, None, ""):
            fail("logger.backend", self.backend, f"one of {LOGGER_BACKENDS}")


def _build(cls: type, key: str, value: Any) -> Any:
    """``cls(**value)`` with ``value``'s keys checked first (named, with the closest known key)."""
    if value is None:
        value = {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{key}={value!r}: expected a mapping of settings")
    value = dict(value)
    check_mapping(key, value, [f.name for f in dataclasses.fields(cls)])
    return cls(**value)


def launcher_settings(value: Any) -> LauncherSettings:
    """The ``launcher`` group checked (keys, name, sizes)."""
    return _build(LauncherSettings, "launcher", value)


def logger_settings(value: Any) -> LoggerSettings:
    """The ``logger`` group checked."""
    return _build(LoggerSettings, "logger", value)


# ------------------------------------------------------------------------------ datasets
#: Why a dataset needs two tasks (the protocol holds tasks out).
SPLIT_NEEDS = "a seen/unseen split needs at least 2 (each seed holds tasks out as unseen, trains on the rest)"


@dataclass
class DatasetSettings:
    """A ``dataset`` option; one subclass per ``kind`` (:func:`register_dataset_kind`).

    A kind's settings are checked when the whole config is (:func:`validate`), not when hydra
    composes: the experiment presets set keys for the suite they build (``tasks``, ``max_steps``)
    that another kind ignores, so the composed ``dataset`` node stays as the YAML wrote it.
    """

    kind: str = MISSING

    def planned_episodes(self) -> Optional[int]:
        """How many episodes the dataset will hold (None: an existing folder, not known yet)."""
        return None

    def check_task_names(self, key: str, names: Sequence[str]) -> None:
        """Refuses task names (a split's ``unseen_tasks``) this dataset cannot hold."""

    def check_cross_suite(self, suite: str) -> None:
        """Refuses a second suite (``cross_suite``) this dataset cannot provide."""
        raise ValueError(f"cross_suite={suite!r} needs dataset=mt10 (MetaWorld) or dataset=synthetic: "
                         f"a {self.kind} dataset has no second suite")


@dataclass
class SyntheticDataset(DatasetSettings):
    """``dataset=synthetic``: :class:`~torchrl_tdqc.data.synthetic.HiddenProgressTask` episodes."""

    num_tasks: int = MISSING
    num_episodes: int = MISSING
    seed: int = 0
    obs_dim: int = MISSING
    noise: float = MISSING
    action_dims: int = MISSING
    vocab: int = MISSING
    top_k: int = MISSING
    policy_seed: int = 0
    #: names an experiment preset gives the suite it builds (recorded in the metadata, else unused)
    tasks: Optional[list[str]] = None
    #: set by the presets for a simulated suite; a synthetic episode's length is the task's
    max_steps: Optional[int] = None

    def __post_init__(self) -> None:
        for name in ("num_tasks", "num_episodes", "obs_dim", "action_dims", "vocab", "top_k"):
            positive_int(f"dataset.{name}", getattr(self, name))
        non_negative("dataset.noise", self.noise)
        if self.num_tasks < 2:
            raise ValueError(f"dataset.num_tasks={self.num_tasks}: the dataset has {self.num_tasks} task(s) and "
                             f"{SPLIT_NEEDS}")

    def planned_episodes(self) -> int:
        return int(self.num_episodes)

    def check_cross_suite(self, suite: str) -> None:
        """Any suite name: it seeds the second set's token projection and draws."""


@dataclass
class PathDataset(DatasetSettings):
    """``dataset=path``: an existing dataset folder in the trajectory contract."""

    path: str = MISSING
    missing_inputs: str = "skip"
    #: what the experiment presets set for the suite they build; a folder ignores them
    tasks: Optional[list[str]] = None
    num_episodes: Optional[int] = None
    max_steps: Optional[int] = None

    def __post_init__(self) -> None:
        if not str(self.path or "").strip() or self.path == MISSING:
            fail("dataset.path", self.path, "a dataset folder")


_DATASET_KINDS: dict[str, type[DatasetSettings]] = {"synthetic": SyntheticDataset, "path": PathDataset}


def register_dataset_kind(kind: str, schema: type[DatasetSettings]) -> None:
    """Makes ``dataset.kind=kind`` checked by ``schema`` (a benchmark's own datasets)."""
    if not (isinstance(schema, type) and issubclass(schema, DatasetSettings)):
        raise TypeError(f"register_dataset_kind: {schema!r} is not a DatasetSettings subclass")
    _DATASET_KINDS[kind] = schema


def dataset_settings(value: Any) -> DatasetSettings:
    """The ``dataset`` node checked by its kind's schema."""
    if isinstance(value, DatasetSettings):
        return value
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value, resolve=True)
    if not isinstance(value, Mapping):
        raise ValueError(f"dataset={value!r}: expected a mapping of settings")
    kind = value.get("kind")
    if kind not in _DATASET_KINDS:
        fail("dataset.kind", kind, " or ".join(repr(k) for k in sorted(_DATASET_KINDS, key=lambda k: k != "metaworld")))
    return _build(_DATASET_KINDS[kind], "dataset", value)


# ------------------------------------------------------------------------------ whole configs
def _unknown_keys(cfg: DictConfig, key: str = "") -> None:
    """Refuses keys hydra's ``+key=value`` added to a typed node (hydra appends them without a check)."""
    schema = OmegaConf.get_type(cfg)
    if schema is not None and dataclasses.is_dataclass(schema):
        check_mapping(key, cfg.keys(), [f.name for f in dataclasses.fields(schema)])
        for f in dataclasses.fields(schema):
            child = cfg._get_node(f.name)
            if isinstance(child, DictConfig) and not child._is_missing() and not child._is_none():
                _unknown_keys(child, f"{key}.{f.name}" if key else f.name)


def _unknown_plain_keys(plain: Mapping[str, Any], schema: type, key: str = "") -> None:
    """:func:`_unknown_keys` for a plain mapping about to be merged into ``schema``."""
    check_mapping(key, plain, [f.name for f in dataclasses.fields(schema)])
    hints = typing.get_type_hints(schema)
    for name, value in plain.items():
        if dataclasses.is_dataclass(hints.get(name)) and isinstance(value, Mapping):
            _unknown_plain_keys(value, hints[name], f"{key}.{name}" if key else name)


def validate(cfg: DictConfig, schema: type | None = None) -> Any:
    """The composed ``cfg`` as its schema's dataclasses, every rule checked.

    Args:
        cfg: a composed trainer config whose defaults list names its schema; or, with
            ``schema``, any config or mapping to check against ``schema``.
        schema: the dataclass to check against when ``cfg`` is not typed by it already.

    Returns:
        the schema's dataclass instance (``cfg`` itself is left as it is).

    Raises:
        ValueError: naming the first key whose value breaks a rule, or an unknown key.
    """
    if schema is not None:
        plain = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
        _unknown_plain_keys(plain, schema)
        cfg = OmegaConf.merge(OmegaConf.structured(schema), plain)
    if not dataclasses.is_dataclass(OmegaConf.get_type(cfg)):
        raise TypeError("validate: the config is not typed by a schema; name the schema first in its defaults "
                        "list or pass schema=")
    _unknown_keys(cfg)
    return OmegaConf.to_object(cfg)


def store_schema(name: str, schema: type, *, group: str | None = None) -> None:
    """Registers ``schema`` with hydra's ``ConfigStore`` as ``name`` (named first in a YAML's defaults)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=name, node=schema, group=group)


# ------------------------------------------------------------------------------ trainer schemas
def _check_alphas_against_plan(alphas: Sequence[float], fit_fraction: float, dataset: DatasetSettings) -> None:
    from torchrl_tdqc.conformal import FunctionalConformalBand, min_calibration_size

    total = dataset.planned_episodes()
    if total is None:
        return
    for alpha in alphas:
        # even if every planned episode were a calibration success
        n_b = FunctionalConformalBand(float(alpha), fit_fraction=float(fit_fraction)).split_sizes(max(total, 2))[1]
        if n_b < min_calibration_size(float(alpha)):
            raise ValueError(
                f"evaluation.alphas: alpha={alpha} needs at least {min_calibration_size(float(alpha))} successful "
                f"episodes in the band's calibration split, more than the {total} episodes the dataset config plans "
                "in all; use larger alphas or collect more episodes"
            )


@dataclass
class OfflineCalibrateConfig:
    """``trainers/config/offline_calibrate.yaml``: the calibration protocol (``trainers/offline_calibrate.py``).

    Methods (and ``ablation.failed_methods``, ``evaluation.example_method``) must be known
    registry names, seeds disjoint, fractions, alphas and quantiles in range, hyperparameters
    positive, the dataset's tasks known and at least two. Alphas too small for the data are
    checked again once the dataset's episode index is known
    (:func:`torchrl_tdqc.experiment.inputs.check_protocol`).
    """

    dataset: Any = MISSING
    launcher: Any = MISSING
    logger: Any = MISSING
    methods: list[str] = MISSING
    seeds: SeedSettings = MISSING
    split: SplitSettings = MISSING
    tuning: TuningSettings = MISSING
    train: TrainSettings = MISSING
    evaluation: EvaluationSettings = MISSING
    ablation: AblationSettings = MISSING
    cross_suite: Optional[str] = MISSING
    offline: bool = MISSING
    progress: bool = MISSING
    run_dir: str = MISSING

    def __post_init__(self) -> None:
        from torchrl_tdqc.experiment.methods import resolve_methods

        names = [s.name for s in resolve_methods(self.methods)]
        dataset = self.dataset = dataset_settings(self.dataset)
        if self.split.unseen_tasks is not None:
            dataset.check_task_names("split.unseen_tasks", list(self.split.unseen_tasks))
        _check_alphas_against_plan(self.evaluation.alphas, self.evaluation.fit_fraction, dataset)
        if any(float(f) < 1 for f in self.ablation.failed_fractions):
            missing = sorted({s.name for s in resolve_methods(self.ablation.failed_methods)} - set(names))
            if missing:
                raise ValueError(f"ablation.failed_methods {missing} are not in methods {names}: add them to methods")
        if self.cross_suite is not None:
            dataset.check_cross_suite(str(self.cross_suite))
        self.launcher = launcher_settings(self.launcher)
        self.logger = logger_settings(self.logger)


@dataclass
class TransferSettings:
    """``transfer``: the numbers of training tasks the transfer curve runs the protocol at."""

    num_seen_tasks: list[int] = MISSING

    def __post_init__(self) -> None:
        points = self.num_seen_tasks
        if isinstance(points, (str, bytes)) or not isinstance(points, Sequence) or not points or any(
                isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in points) or len(set(points)) != len(points):
            raise ValueError(f"transfer.num_seen_tasks={points!r}; expected a non-empty list of distinct ints >= 1 "
                             "(numbers of training tasks)")


@dataclass
class TransferCurveConfig(OfflineCalibrateConfig):
    """``transfer_curve.yaml``: the protocol once per number of training tasks."""

    transfer: TransferSettings = MISSING


@dataclass
class SignalSettings:
    """``signals``: which single signals the transfer study reads, over which window."""

    names: Any = MISSING
    window: Any = MISSING

    def __post_init__(self) -> None:
        window = self.window
        if window != "task_min_length" and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
            raise ValueError(f"signals.window={window!r}; expected 'task_min_length' or an int >= 1 (steps)")


@dataclass
class TransferSignalsConfig(OfflineCalibrateConfig):
    """``transfer_signals.yaml``: single signals read on seen and unseen tasks."""

    signals: SignalSettings = MISSING


@dataclass
class SyntheticTaskSettings:
    num_tasks: int = MISSING
    horizons: Optional[list[int]] = MISSING
    noise: float = MISSING

    def __post_init__(self) -> None:
        positive_int("task.num_tasks", self.num_tasks)
        non_negative("task.noise", self.noise)


@dataclass
class SyntheticDataSettings:
    train_episodes: int = MISSING
    val_episodes: int = MISSING
    test_episodes: int = MISSING

    def __post_init__(self) -> None:
        for name in ("train_episodes", "val_episodes", "test_episodes"):
            positive_int(f"data.{name}", getattr(self, name))


@dataclass
class SyntheticModelSettings:
    in_key: str = MISSING
    rnn_hidden: int = MISSING
    head_hidden: int = MISSING

    def __post_init__(self) -> None:
        for name in ("rnn_hidden", "head_hidden"):
            positive_int(f"model.{name}", getattr(self, name))


@dataclass
class SyntheticTrainSettings(_FitRules):
    epochs: int = MISSING
    lr: float = MISSING
    batch_size: int = MISSING
    patience: int = MISSING
    min_epochs: int = MISSING
    weight_decay: float = MISSING
    target_update_interval: int = MISSING
    class_weights: Optional[str] = MISSING


@dataclass
class SyntheticDemoConfig:
    """``synthetic_demo.yaml``: TD(0) against Monte-Carlo where the exact answer is known."""

    task: SyntheticTaskSettings = MISSING
    data: SyntheticDataSettings = MISSING
    model: SyntheticModelSettings = MISSING
    train: SyntheticTrainSettings = MISSING
    methods: list[str] = MISSING
    seeds: list[int] = MISSING
    threads: int = MISSING
    run_dir: str = MISSING

    def __post_init__(self) -> None:
        from torchrl_tdqc.experiment.methods import resolve_methods

        for spec in resolve_methods(as_list("methods", self.methods)):
            if not spec.trained or spec.predictor != "gru":
                raise ValueError(f"methods: {spec.name!r} is a {spec.family} {spec.predictor or ''} method; the demo "
                                 "trains the registry's GRU methods (RNN-TDQC, RNN-BCE, RNN-TDQC-lambda0.5/0.8, "
                                 "RNN-TDQC-categorical)")
        seed_list("seeds", self.seeds)
        positive_int("threads", self.threads)


store_schema("offline_calibrate_schema", OfflineCalibrateConfig)
store_schema("transfer_curve_schema", TransferCurveConfig)
store_schema("transfer_signals_schema", TransferSignalsConfig)
store_schema("synthetic_demo_schema", SyntheticDemoConfig)
