"""Typed configs (torchrl_tdqc.experiment.configs, envs.configs): types and keys at composition, rules at validate."""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import MISSING, OmegaConf

import envs.configs  # noqa: F401  (registers the schemas)
from envs.configs import ActionRankingConfig, ActionSearchConfig, CollectConfig, MetaWorldDataset, WatchConfig, validate
from torchrl_tdqc.experiment.cli import error_message
from torchrl_tdqc.experiment.configs import (
    DatasetSettings,
    OfflineCalibrateConfig,
    SyntheticDataset,
    SyntheticDemoConfig,
    TransferCurveConfig,
    TransferSignalsConfig,
    dataset_settings,
    register_dataset_kind,
)

CONFIG = Path(__file__).resolve().parents[1] / "trainers" / "config"

#: every shipped trainer config and the schema its defaults list names
SHIPPED = {
    "offline_calibrate": OfflineCalibrateConfig,
    "transfer_curve": TransferCurveConfig,
    "transfer_curve_ci": TransferCurveConfig,
    "transfer_signals": TransferSignalsConfig,
    "transfer_signals_ci": TransferSignalsConfig,
    "action_search": ActionSearchConfig,
    "action_search_ci": ActionSearchConfig,
    "action_ranking": ActionRankingConfig,
    "action_ranking_ci": ActionRankingConfig,
    "watch_episode": WatchConfig,
    "watch_episode_ci": WatchConfig,
    "synthetic_demo": SyntheticDemoConfig,
    "collect_rollouts": CollectConfig,
}


def _compose(name, *overrides):
    run_dir = [] if name == "collect_rollouts" else ["run_dir=/tmp/unused"]
    with initialize_config_dir(config_dir=str(CONFIG), version_base=None):
        return compose(name, overrides=[*run_dir, *overrides])


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_config_is_typed_by_its_schema_and_passes(name):
    cfg = _compose(name)
    assert OmegaConf.get_type(cfg) is SHIPPED[name]
    typed = validate(cfg)
    assert isinstance(typed, SHIPPED[name])
    assert OmegaConf.get_type(cfg) is SHIPPED[name]  # validate leaves the composed config as it is


@pytest.mark.parametrize("name", ["offline_calibrate", "action_search", "watch_episode", "synthetic_demo",
                                  "transfer_curve"])
def test_the_yaml_holds_every_default_the_schema_adds_none(name):
    # the schema's fields are required: the composed config holds exactly the keys the YAML files set
    schema_fields = [f.name for f in dataclasses.fields(SHIPPED[name])]
    assert all(f.default is MISSING for f in dataclasses.fields(SHIPPED[name]))
    yaml_keys = set(OmegaConf.load(CONFIG / f"{name}.yaml")) - {"defaults", "hydra"}
    assert yaml_keys <= set(schema_fields)
    assert list(_compose(name)) == schema_fields


@pytest.mark.parametrize("override,key", [("train.lr=abc", "train.lr"), ("seeds.eval=[1,x]", "seeds.eval"),
                                          ("evaluation.alphas=oops", "evaluation.alphas"),
                                          ("offline=maybe", "offline")])
def test_a_wrong_type_is_refused_while_composing_and_names_the_key(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        _compose("offline_calibrate", override)
    assert key in error_message(err.value)


def test_a_key_the_schema_lacks_is_refused_while_composing():
    with pytest.raises(ConfigCompositionException, match="train.epochz"):
        _compose("offline_calibrate", "train.epochz=3")


@pytest.mark.parametrize("name,override,match", [
    ("offline_calibrate", "+search.depth=3", r"search: unknown config key"),
    ("offline_calibrate", "+dataset.num_episodez=3", r"dataset.num_episodez: unknown config key \(did you mean "
                                                     r"dataset.num_episodes\?"),
    ("offline_calibrate", "+launcher.num_worker=3", r"launcher.num_worker: unknown config key \(did you mean "
                                                    r"launcher.num_workers\?"),
    ("action_search", "+search.deepth=3", r"search.deepth: unknown config key \(did you mean search.depth\?"),
    ("watch_episode", "+render.sise=3", r"render.sise: unknown config key \(did you mean render.size\?"),
])
def test_an_added_unknown_key_is_refused_with_the_closest_known_one(name, override, match):
    cfg = _compose(name, override)  # hydra appends "+" keys without a check
    with pytest.raises(ValueError, match=match):
        validate(cfg)


def test_each_dataset_kind_has_its_own_rules():
    with pytest.raises(ValueError, match=r"dataset.noise=-1: expected a number >= 0"):
        validate(_compose("offline_calibrate", "dataset=synthetic", "dataset.noise=-1"))
    with pytest.raises(ValueError, match=r"dataset.num_tasks=1: the dataset has 1 task\(s\)"):
        validate(_compose("offline_calibrate", "dataset=synthetic", "dataset.num_tasks=1"))
    with pytest.raises(ValueError, match=r"dataset.path=.*expected a dataset folder"):
        validate(_compose("offline_calibrate", "dataset=path", "dataset.path=' '"))
    with pytest.raises(ValueError, match=r"dataset.kind='hdf5': expected 'metaworld' or "):
        validate(_compose("offline_calibrate", "dataset=path", "dataset.path=/x", "dataset.kind=hdf5"))
    with pytest.raises(ValueError, match="cross_suite='mt10' needs dataset=mt10"):
        validate(_compose("offline_calibrate", "dataset=path", "dataset.path=/x", "cross_suite=mt10"))
    # the experiment presets set a suite's keys a folder ignores: accepted, and not recorded for a folder
    assert validate(_compose("offline_calibrate", "experiment=ci", "dataset=path", "dataset.path=/x")).dataset.path == "/x"
    typed = validate(_compose("offline_calibrate"))
    assert isinstance(typed.dataset, MetaWorldDataset) and typed.dataset.planned_episodes() == 50 * 10


def test_a_rule_of_a_section_names_its_key_and_value():
    cases = [("offline_calibrate", ["train.patience=0"], r"train.patience=0: expected an int >= 1"),
             ("offline_calibrate", ["tuning.grid.lr=[0.01,-1]"], r"tuning.grid.lr\[\].lr=-1: expected a number > 0"),
             ("offline_calibrate", ["split.num_seen_tasks=0"], r"split.num_seen_tasks=0: expected an int >= 1"),
             ("transfer_curve", ["transfer.num_seen_tasks=[3,3]"], r"transfer.num_seen_tasks=\[3, 3\]; expected a "
                                                                   r"non-empty list of distinct ints"),
             ("transfer_signals", ["signals.window=0"], r"signals.window=0; expected 'task_min_length' or an int"),
             ("action_search", ["search.depth=0"], r"search.depth=0: expected an int >= 1"),
             ("action_search", ["q_guide.branches={horizon: 0}"], r"q_guide.branches.horizon=0: expected an int >= 1"),
             ("action_search", ["q_guide.branches={hrizon: 3}"], r"q_guide.branches=.*hrizon.*its keys are \['variations"),
             ("action_search", ["q_guide.branches=5"], r"q_guide.branches=5: expected null or a mapping"),
             ("action_ranking", ["depths=[1,0]"], r"depths\[\]=0: expected an int >= 1"),
             ("watch_episode", ["render.size=8"], r"render.size=8: expected an int >= 16"),
             ("watch_episode", ["task=nope-v3"], r"task: unknown task\(s\) \['nope-v3'\]"),
             ("synthetic_demo", ["threads=0"], r"threads=0: expected an int >= 1"),
             ("collect_rollouts", ["policy.suite=mt50"], r"policy.suite='mt50' but suite='mt10'")]
    for name, overrides, match in cases:
        with pytest.raises(ValueError, match=match):
            validate(_compose(name, *overrides))


def test_a_plain_mapping_is_checked_against_a_given_schema():
    plain = OmegaConf.to_container(_compose("offline_calibrate"), resolve=True)
    assert isinstance(validate(plain, OfflineCalibrateConfig), OfflineCalibrateConfig)
    plain["train"]["epochz"] = 3
    with pytest.raises(ValueError, match=r"train.epochz: unknown config key \(did you mean train.epochs\?"):
        validate(plain, OfflineCalibrateConfig)
    with pytest.raises(TypeError, match="not typed by a schema"):
        validate(OmegaConf.create(plain))


def test_a_benchmark_registers_its_own_dataset_kind(monkeypatch):
    @dataclass
    class TapeDataset(DatasetSettings):
        reels: int = MISSING

        def __post_init__(self):
            if self.reels < 2:
                raise ValueError(f"dataset.reels={self.reels}: expected >= 2")

        def planned_episodes(self):
            return self.reels * 10

    from torchrl_tdqc.experiment import configs

    monkeypatch.setitem(configs._DATASET_KINDS, "tape", TapeDataset)  # undone after the test
    register_dataset_kind("tape", TapeDataset)
    assert dataset_settings({"kind": "tape", "reels": 3}).planned_episodes() == 30
    with pytest.raises(ValueError, match="dataset.reels=1: expected >= 2"):
        dataset_settings({"kind": "tape", "reels": 1})
    with pytest.raises(ValueError, match=r"dataset.reel: unknown config key \(did you mean dataset.reels\?"):
        dataset_settings({"kind": "tape", "reel": 3})
    with pytest.raises(TypeError, match="not a DatasetSettings subclass"):
        register_dataset_kind("bad", dict)
    assert isinstance(dataset_settings({"kind": "synthetic", "num_tasks": 2, "num_episodes": 4, "obs_dim": 1,
                                        "noise": 0.0, "action_dims": 1, "vocab": 2, "top_k": 1}), SyntheticDataset)


def test_the_hand_written_config_checks_are_gone():
    root = Path(__file__).resolve().parents[1]
    assert not (root / "envs" / "config_checks.py").exists()
    assert "envs.config_checks" not in sys.modules
