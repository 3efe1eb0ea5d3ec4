"""Whole-config checks of the trainers, run before any dataset, policy or job work.

They live beside the benchmark because they know its suites and task names (``envs.suites``).

Each trainer calls its one function first (:func:`check_offline_calibrate_config`,
:func:`check_action_search_config`, :func:`check_collect_config`,
:func:`check_synthetic_demo_config`); every failure is a ``ValueError`` naming the config
key, the value found and what is expected, so a typo costs seconds, not a built dataset.
"""
from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import envs.progress  # noqa: F401  (registers the task-progress methods, so configs can name them)
from torchrl_tdqc.evaluation import evaluation_conventions
from torchrl_tdqc.loggers import LOGGER_BACKENDS
from torchrl_tdqc.methods import resolve_methods
from torchrl_tdqc.metrics import resolve_metric
from torchrl_tdqc.reference import reference_folds

__all__ = [
    "check_offline_calibrate_config",
    "check_action_search_config",
    "check_collect_config",
    "check_synthetic_demo_config",
    "check_train_settings",
    "recorded_config",
]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "trainers" / "config"


def _fail(key: str, value: Any, expected: str) -> None:
    raise ValueError(f"{key}={value!r}: expected {expected}")


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        _fail(key, value, "a finite number")
    return float(value)


def positive_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        _fail(key, value, "an int >= 1")
    return int(value)


def positive(key: str, value: Any) -> float:
    if _number(key, value) <= 0:
        _fail(key, value, "a number > 0")
    return float(value)


def non_negative(key: str, value: Any) -> float:
    if _number(key, value) < 0:
        _fail(key, value, "a number >= 0")
    return float(value)


def open_unit(key: str, value: Any) -> float:
    if not 0 < _number(key, value) < 1:
        _fail(key, value, "a number in the open interval (0, 1)")
    return float(value)


def _list(key: str, value: Any, *, empty_ok: bool = False) -> list:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        _fail(key, value, "a list")
    if not value and not empty_ok:
        _fail(key, list(value), "a non-empty list")
    return list(value)


def _seeds(key: str, value: Any, *, empty_ok: bool = False) -> list[int]:
    seeds = _list(key, value, empty_ok=empty_ok)
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int):
            _fail(key, seeds, "a list of int seeds")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{key}={seeds} repeats a seed")
    return seeds


def _quantiles(key: str, value: Any) -> None:
    for q in _list(key, value):
        if not 0 <= _number(key, q) <= 1:
            _fail(key, list(value), "quantiles in [0, 1]")


def check_train_settings(train: Mapping[str, Any], prefix: str = "train") -> None:
    """``epochs``, ``patience``, ``batch_episodes`` (or ``batch_size``) >= 1; ``lr`` > 0; the rest in range."""
    for name in ("epochs", "batch_episodes", "batch_size", "target_update_interval"):
        if train.get(name) is not None:
            positive_int(f"{prefix}.{name}", train[name])
    if train.get("patience") is not None:
        positive_int(f"{prefix}.patience", train["patience"])
    if train.get("min_epochs") is not None and (isinstance(train["min_epochs"], bool) or
                                                not isinstance(train["min_epochs"], int) or train["min_epochs"] < 0):
        _fail(f"{prefix}.min_epochs", train["min_epochs"], "an int >= 0")
    if "lr" in train:
        positive(f"{prefix}.lr", train["lr"])
    if train.get("weight_decay") is not None:
        non_negative(f"{prefix}.weight_decay", train["weight_decay"])
    if train.get("grad_clip") is not None:
        positive(f"{prefix}.grad_clip", train["grad_clip"])
    if train.get("select_by") is not None:
        resolve_metric(train["select_by"], where=f"{prefix}.select_by", expected="null (the method's own) or ")
    if train.get("class_weights") not in (None, "balanced"):
        _fail(f"{prefix}.class_weights", train["class_weights"], "null or 'balanced'")
    for name, size in dict(train.get("model") or {}).items():
        positive_int(f"{prefix}.model.{name}", size)


def _check_grid(grid: Mapping[str, Any] | None) -> None:
    for name, values in dict(grid or {}).items():
        values = _list(f"tuning.grid.{name}", values)
        # a grid point overrides a train setting: the same ranges apply
        for value in values:
            check_train_settings({name: value}, prefix=f"tuning.grid.{name}[]")


@lru_cache(maxsize=None)
def _known_keys(config_name: str) -> dict[str, frozenset[str]]:
    """The keys a trainer's config files define: ``{"": top-level keys, group: its keys}``.

    Read from the primary YAML and every option of the groups in its defaults list (an
    option's keys land under its group, a ``# @package _global_`` file's at the top), so a
    key is known when any shipped option sets it.
    """
    from omegaconf import OmegaConf

    known: dict[str, set[str]] = {"": set()}

    def add(keys_of: Mapping[str, Any], under: str | None) -> None:
        for key, value in keys_of.items():
            if key == "defaults":
                continue
            if under is None:
                known[""].add(key)
                if isinstance(value, Mapping):
                    known.setdefault(key, set()).update(value)
            else:
                known.setdefault(under, set()).add(key)

    primary = OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / f"{config_name}.yaml"), resolve=False)
    add(primary, None)
    groups = [next(iter(d)) for d in primary.get("defaults", []) if isinstance(d, Mapping)]
    for group in groups:
        known[""].add(group)
        for option in sorted((CONFIG_DIR / group).glob("*.yaml")):
            text = option.read_text()
            body = OmegaConf.to_container(OmegaConf.create(text), resolve=False) or {}
            add(body, None if "@package _global_" in text.split("\n", 1)[0] else group)
    return {group: frozenset(keys) for group, keys in known.items()}


def _check_known_keys(cfg: Mapping[str, Any], config_name: str) -> None:
    """Refuses a key no config file defines (``+train.epochz=3`` was silently ignored).

    Top-level keys and the keys of each top-level group are checked; deeper mappings
    (``train.model``, ``tuning.grid``, ``evaluation.conventions``) are open or checked by their owner.
    """
    known = _known_keys(config_name)

    def refuse(key: str, name: str, choices: frozenset[str]) -> None:
        close = difflib.get_close_matches(name, sorted(choices), n=1)
        hint = f"did you mean {key.rsplit('.', 1)[0] + '.' if '.' in key else ''}{close[0]}? " if close else ""
        raise ValueError(f"{key}: unknown config key ({hint}known keys here: {sorted(choices)})")

    for name in cfg:
        if name == "hydra":
            continue
        if name not in known[""]:
            refuse(name, name, known[""])
        value = cfg[name]
        if name in known and isinstance(value, Mapping):
            for sub in value:
                if sub not in known[name]:
                    refuse(f"{name}.{sub}", sub, known[name])


def recorded_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The run's config as ``results.json`` records it: a ``dataset=path`` run keeps only the
    dataset keys that apply to a folder (what ``dataset/path.yaml`` defines), not the
    MetaWorld ``tasks``/``num_episodes`` an experiment file set for the suite it builds."""
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else dict(cfg)
    dataset = config.get("dataset")
    if isinstance(dataset, dict) and dataset.get("kind") == "path":
        applies = set(OmegaConf.load(CONFIG_DIR / "dataset" / "path.yaml"))
        config["dataset"] = {k: v for k, v in dataset.items() if k in applies}
    return config


def _check_split(split: Mapping[str, Any], dataset: Mapping[str, Any] | None = None) -> None:
    for name in ("unseen_fraction", "train_fraction"):
        if name in split:
            open_unit(f"split.{name}", split[name])
    if split.get("num_seen_tasks") is not None:
        positive_int("split.num_seen_tasks", split["num_seen_tasks"])
    if split.get("unseen_tasks") is not None:
        names = _list("split.unseen_tasks", split["unseen_tasks"])
        if not names or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            _fail("split.unseen_tasks", names, "null or a non-empty list of distinct task names")
        if dataset is not None and dataset.get("kind") == "metaworld":
            _check_tasks("split.unseen_tasks", str(dataset["suite"]), names)
            if dataset.get("tasks"):
                missing = sorted(set(names) - set(dataset["tasks"]))
                if missing:
                    raise ValueError(f"split.unseen_tasks: {missing} are not among dataset.tasks {list(dataset['tasks'])}")


def _check_tasks(key: str, suite: str, tasks: Any) -> None:
    from envs.suites import SUITES

    if suite not in SUITES:
        _fail(key.rsplit(".", 1)[0] + ".suite", suite, f"one of {sorted(SUITES)}")
    if tasks is None:
        return
    tasks = _list(key, tasks)
    unknown = [t for t in tasks if t not in SUITES[suite]]
    if unknown:
        raise ValueError(f"{key}: unknown task(s) {unknown} for suite {suite!r}; known tasks are {list(SUITES[suite])}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"{key}={tasks} repeats a task")


def _check_dataset(dcfg: Mapping[str, Any]) -> None:
    kind = dcfg.get("kind")
    if kind == "metaworld":
        _check_tasks("dataset.tasks", str(dcfg.get("suite")), dcfg.get("tasks"))
        for name in ("num_episodes", "max_steps", "num_workers"):
            if name in dcfg:
                positive_int(f"dataset.{name}", dcfg[name])
    elif kind == "synthetic":
        for name in ("num_tasks", "num_episodes", "obs_dim", "action_dims", "vocab", "top_k"):
            if name in dcfg:
                positive_int(f"dataset.{name}", dcfg[name])
        if "noise" in dcfg:
            non_negative("dataset.noise", dcfg["noise"])
    elif kind == "path":
        if not str(dcfg.get("path", "")).strip():
            _fail("dataset.path", dcfg.get("path"), "a dataset folder")
    else:
        _fail("dataset.kind", kind, "'metaworld', 'synthetic' or 'path'")


def _check_task_count(dcfg: Mapping[str, Any]) -> None:
    """The protocol holds tasks out (``split_by_task``): a built dataset needs two or more tasks."""
    why = "a seen/unseen split needs at least 2 (each seed holds tasks out as unseen, trains on the rest)"
    if dcfg.get("kind") == "metaworld" and dcfg.get("tasks") is not None and len(dcfg["tasks"]) < 2:
        raise ValueError(f"dataset.tasks={list(dcfg['tasks'])}: the dataset has {len(dcfg['tasks'])} "
                         f"task(s) and {why}; null takes the whole suite")
    if dcfg.get("kind") == "synthetic" and int(dcfg.get("num_tasks", 2)) < 2:
        raise ValueError(f"dataset.num_tasks={dcfg['num_tasks']}: the dataset has {dcfg['num_tasks']} "
                         f"task(s) and {why}")


def _planned_episodes(dcfg: Mapping[str, Any]) -> int | None:
    """How many episodes the dataset config asks for (None for an existing folder)."""
    if dcfg.get("kind") == "synthetic":
        return int(dcfg["num_episodes"])
    if dcfg.get("kind") == "metaworld":
        from envs.suites import SUITES

        tasks = dcfg.get("tasks") or SUITES[str(dcfg["suite"])]
        return int(dcfg["num_episodes"]) * len(tasks)
    return None


def _check_alphas_against_plan(alphas: Sequence[float], fit_fraction: float, dcfg: Mapping[str, Any]) -> None:
    from torchrl_tdqc.conformal import FunctionalConformalBand, min_calibration_size

    total = _planned_episodes(dcfg)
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


def _check_logger(lcfg: Mapping[str, Any]) -> None:
    if lcfg.get("backend", "wandb") not in (*LOGGER_BACKENDS, None, ""):
        _fail("logger.backend", lcfg.get("backend"), f"one of {LOGGER_BACKENDS}")


def check_offline_calibrate_config(cfg: Mapping[str, Any]) -> None:
    """Every setting of ``offline_calibrate.yaml`` that can be checked without data.

    Methods (and ``ablation.failed_methods``, ``evaluation.example_method``) must be known
    registry names, seeds disjoint, fractions, alphas and quantiles in range, hyperparameters
    positive, the dataset's tasks known. Alphas too small for the data are checked once the
    dataset's episode index is known (:func:`torchrl_tdqc.inputs.check_protocol`).
    """
    _check_known_keys(cfg, "offline_calibrate")
    specs = resolve_methods(cfg["methods"])
    names = [s.name for s in specs]
    tuning = _seeds("seeds.tuning", cfg["seeds"]["tuning"], empty_ok=True)
    evaluation = _seeds("seeds.eval", cfg["seeds"]["eval"])
    overlap = sorted(set(tuning) & set(evaluation))
    if overlap:
        raise ValueError(
            f"seeds {overlap} are both tuning and evaluation seeds; the protocol keeps them apart "
            "(hyperparameters chosen on tuning seeds are frozen for the evaluation seeds)"
        )
    _check_split(cfg["split"], cfg["dataset"])
    check_train_settings(cfg["train"])
    if cfg["tuning"].get("enabled"):
        _check_grid(cfg["tuning"].get("grid"))
    ev = cfg["evaluation"]
    _quantiles("evaluation.quantiles", ev["quantiles"])
    if ev.get("ece_bins") is not None:
        positive_int("evaluation.ece_bins", ev["ece_bins"])
    for alpha in _list("evaluation.alphas", ev["alphas"]):
        open_unit("evaluation.alphas[]", alpha)
    for name in ("fit_fraction", "example_alpha"):
        if ev.get(name) is not None:
            open_unit(f"evaluation.{name}", ev[name])
    # the dataset's own counts first: a negative num_episodes is its error, not the alphas'
    _check_dataset(cfg["dataset"])
    _check_task_count(cfg["dataset"])
    _check_alphas_against_plan(ev["alphas"], ev.get("fit_fraction", 0.5), cfg["dataset"])
    conventions = ev.get("conventions")
    if conventions is not None and not isinstance(conventions, Mapping):
        raise ValueError(f"evaluation.conventions={conventions!r}; expected a mapping of convention: choice")
    evaluation_conventions(None if conventions is None else dict(conventions))
    reference_folds(ev.get("reference_folds"))
    example = ev.get("example_method")
    if example is not None:
        # a known method that is not run falls back to the first method drawn; a typo is an error
        try:
            resolve_methods([example])
        except ValueError as err:
            raise ValueError(f"evaluation.example_method={example!r}: {err}") from None
    fractions = _list("ablation.failed_fractions", cfg["ablation"]["failed_fractions"])
    for f in fractions:
        if not 0 < _number("ablation.failed_fractions", f) <= 1:
            _fail("ablation.failed_fractions", fractions, "fractions in (0, 1] (1.0 keeps every failed episode)")
    if any(float(f) < 1 for f in fractions):
        missing = sorted({s.name for s in resolve_methods(cfg["ablation"]["failed_methods"])} - set(names))
        if missing:
            raise ValueError(f"ablation.failed_methods {missing} are not in methods {names}: add them to methods")
    if cfg.get("cross_suite") is not None:
        from envs.suites import SUITES

        if str(cfg["cross_suite"]) not in SUITES:
            _fail("cross_suite", cfg["cross_suite"], f"null or one of {sorted(SUITES)}")
        if cfg["dataset"].get("kind") == "path":
            raise ValueError(f"cross_suite={cfg['cross_suite']!r} needs dataset=mt10 (MetaWorld) or dataset=synthetic: "
                             "a dataset folder (dataset=path) has no second suite")
    check_launcher_config(cfg.get("launcher") or {})
    _check_logger(cfg.get("logger") or {})


def check_action_search_config(cfg: Mapping[str, Any]) -> None:
    """Every setting of ``action_search.yaml`` that can be checked without data or a policy."""
    _seeds("seeds", cfg["seeds"])
    for name in ("episodes_per_task", "max_steps"):
        positive_int(name, cfg[name])
    if isinstance(cfg.get("variation_seed_offset"), bool) or not isinstance(cfg.get("variation_seed_offset", 0), int):
        _fail("variation_seed_offset", cfg.get("variation_seed_offset"), "an int")
    split = cfg["split"]
    if isinstance(split.get("seed"), bool) or not isinstance(split.get("seed"), int):
        _fail("split.seed", split.get("seed"), "an int")
    _check_split(split)
    check_train_settings(cfg["train"])
    _quantiles("quantiles", cfg["quantiles"])
    q_guide = cfg.get("q_guide")
    if q_guide is not None:
        for name in ("hidden_size", "action_embed_size"):
            positive_int(f"q_guide.{name}", q_guide[name])
        if q_guide.get("history") not in ("token_probs", "token_entropy", "features"):
            _fail("q_guide.history", q_guide.get("history"), "an action-independent history signal: 'token_probs', "
                  "'token_entropy' or 'features'")
        if q_guide.get("action", "tokens") not in ("tokens", "action"):
            _fail("q_guide.action", q_guide.get("action"), "'tokens' (token ids, embedded) or 'action' (the decoded env action)")
        if q_guide.get("search_every") is not None:
            positive_int("q_guide.search_every", q_guide["search_every"])
        until = q_guide.get("search_until_step", "search")
        if until not in ("search", None) and (isinstance(until, bool) or not isinstance(until, int) or until < 0):
            _fail("q_guide.search_until_step", until, "'search' (search.search_until_step), null (every step) or an int >= 0")
        if q_guide.get("train"):
            check_train_settings({**cfg["train"], **q_guide["train"]})
    positive_int("search.num_candidates", cfg["search"]["num_candidates"])
    positive("search.temperature", cfg["search"]["temperature"])
    positive_int("search.search_every", cfg["search"].get("search_every", 1))
    positive_int("search.depth", cfg["search"].get("depth", 1))
    margin = cfg["search"].get("margin", 0.0)
    non_negative("search.margin", margin)
    if margin and not cfg["search"].get("include_greedy"):
        raise ValueError(
            f"search.margin={margin}: the margin is over the greedy candidate's score; it needs "
            "search.include_greedy=true"
        )
    if cfg["dataset"].get("kind") == "metaworld" and cfg.get("tasks") is not None:
        _check_tasks("tasks", str(cfg["dataset"].get("suite")), cfg["tasks"])
    _check_dataset(cfg["dataset"])
    _check_logger(cfg.get("logger") or {})


def check_launcher_config(launcher: Mapping[str, Any]) -> None:
    """A ``launcher`` group (``trainers/config/launcher``): a known name and positive sizes, before any work."""
    name = launcher.get("name", "local")
    if name not in ("local", "ray"):
        _fail("launcher.name", name, "'local' or 'ray'")
    if launcher.get("num_workers") is not None:
        positive_int("launcher.num_workers", launcher["num_workers"])
    if name == "ray":
        if launcher.get("num_cpus") is not None:
            positive_int("launcher.num_cpus", launcher["num_cpus"])
        positive("launcher.num_cpus_per_job", launcher.get("num_cpus_per_job", 1))


def check_collect_config(cfg: Mapping[str, Any]) -> None:
    """``collect_rollouts.yaml``: suite and tasks known, counts >= 1, before the policy is built."""
    _check_tasks("tasks", str(cfg["suite"]), cfg.get("tasks"))
    if cfg.get("launcher") is not None:
        check_launcher_config(cfg["launcher"])
    for name in ("num_episodes", "max_steps", "num_workers", "frames_per_batch", "shard_size"):
        positive_int(name, cfg[name])
    if cfg.get("envs_per_worker") is not None:
        positive_int("envs_per_worker", cfg["envs_per_worker"])
        if cfg["envs_per_worker"] > 1 and (cfg.get("diversity") or {}).get("share", 0):
            raise ValueError(
                f"envs_per_worker={cfg['envs_per_worker']} with diversity.share={cfg['diversity']['share']}: the diverse "
                "policy acts one env at a time; set envs_per_worker=1 or null"
            )
    policy = cfg.get("policy") or {}
    if policy.get("suite") is not None and str(policy["suite"]) != str(cfg["suite"]):
        raise ValueError(
            f"policy.suite={policy['suite']!r} but suite={cfg['suite']!r}: the rollouts need a policy trained on "
            "their own suite (its task one-hot is per suite)"
        )
    for name in ("num_demos", "steps", "batch_size"):
        if policy.get(name) is not None:
            positive_int(f"policy.{name}", policy[name])
    if policy.get("lr") is not None:
        positive("policy.lr", policy["lr"])
    if policy.get("action_noise") is not None:
        non_negative("policy.action_noise", policy["action_noise"])


def check_synthetic_demo_config(cfg: Mapping[str, Any]) -> None:
    """``synthetic_demo.yaml``: known recurrent learned methods, positive sizes and hyperparameters."""
    for spec in resolve_methods(_list("methods", cfg["methods"])):
        if not spec.trained or spec.predictor != "gru":
            raise ValueError(f"methods: {spec.name!r} is a {spec.family} {spec.predictor or ''} method; the demo "
                             "trains the registry's GRU methods (RNN-TDQC, RNN-BCE, RNN-TDQC-lambda0.5/0.8, "
                             "RNN-TDQC-categorical)")
    _seeds("seeds", cfg["seeds"])
    positive_int("task.num_tasks", cfg["task"]["num_tasks"])
    non_negative("task.noise", cfg["task"]["noise"])
    for name in ("train_episodes", "val_episodes", "test_episodes"):
        positive_int(f"data.{name}", cfg["data"][name])
    for name in ("rnn_hidden", "head_hidden"):
        positive_int(f"model.{name}", cfg["model"][name])
    check_train_settings(cfg["train"])
    positive_int("threads", cfg["threads"])


def check_watch_config(cfg: Mapping[str, Any]) -> None:
    """Every setting of ``watch_episode.yaml`` that can be checked without data, a policy or a display."""
    from torchrl_tdqc.methods import METHODS

    method = cfg["method"]
    if method not in METHODS or not METHODS[method].trained or not METHODS[method].has_brier:
        raise ValueError(f"method={method!r}: expected a learned P(success) method such as RNN-TDQC or RNN-BCE")
    if not METHODS[method].input_recorded:
        raise ValueError(f"method={method!r} reads {METHODS[method].in_key!r}, derived when a dataset is loaded; the "
                         "watched monitor reads what the env writes: choose a method that reads a recorded signal "
                         "(RNN-TDQC, RNN-BCE, RNN-TDQC-state, ...)")
    for name in ("max_steps", "max_variations"):
        positive_int(name, cfg[name])
    if isinstance(cfg.get("variation"), bool) or not isinstance(cfg.get("variation"), int) or cfg["variation"] < 0:
        _fail("variation", cfg.get("variation"), "an int >= 0")
    if isinstance(cfg.get("variation_seed_offset"), bool) or not isinstance(cfg.get("variation_seed_offset", 0), int):
        _fail("variation_seed_offset", cfg.get("variation_seed_offset"), "an int")
    open_unit("alpha", cfg["alpha"])
    split = cfg["split"]
    if isinstance(split.get("seed"), bool) or not isinstance(split.get("seed"), int):
        _fail("split.seed", split.get("seed"), "an int")
    _check_split(split, cfg["dataset"])  # with the dataset: split.unseen_tasks must be among its tasks
    check_train_settings(cfg["train"])
    for name in ("size", "frame_every", "fps"):
        positive_int(f"render.{name}", cfg["render"][name])
    if cfg["render"]["size"] < 16:
        _fail("render.size", cfg["render"]["size"], "an int >= 16 (pixels)")
    if not (cfg.get("mp4") or cfg.get("gif")):
        raise ValueError("mp4=false and gif=false: nothing to write; keep at least one")
    if cfg["dataset"].get("kind") == "metaworld":
        _check_tasks("task", str(cfg["dataset"].get("suite")), [cfg["task"]])
    _check_dataset(cfg["dataset"])
    _check_logger(cfg.get("logger") or {})
