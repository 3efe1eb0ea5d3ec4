"""The action-search experiment's method parsing and report arithmetic (envs.search_experiment, envs.search_report; no simulator)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs import search_experiment, search_report


def test_parse_methods_kinds_and_thresholds():
    methods = search_experiment.parse_methods(
        ["greedy", "temperature", "probs_entropy", "RNN-BCE", "RNN-TDQC", "RNN-TDQC@0.35", "rnn-tdqc@0.5"]
    )
    assert [m.kind for m in methods] == ["greedy", "sample", "entropy", "value", "value", "value", "value"]
    assert [m.predictor for m in methods[3:]] == ["RNN-BCE", "RNN-TDQC", "RNN-TDQC", "RNN-TDQC"]
    assert [m.threshold for m in methods[3:]] == [None, None, 0.35, 0.5]
    assert methods[5].display(1.5) == "RNN-TDQC guided, thresh 0.35"
    assert methods[1].display(1.5) == "Temperature 1.5 (no search)"


@pytest.mark.parametrize(
    "names, match",
    [
        ([], "empty"),
        (["beam"], "neither"),
        (["max_prob"], "learned predictor"),
        (["SAFE-MLP"], "learned predictor"),
        (["RNN-TDQC@high"], "not a number"),
        (["RNN-TDQC@1.5"], r"\[0, 1\]"),
        (["greedy", "greedy"], "repeated"),
    ],
)
def test_parse_methods_rejects_bad_names(names, match):
    with pytest.raises(ValueError, match=match):
        search_experiment.parse_methods(names)


def test_parse_methods_q_guide_and_depths():
    methods = search_experiment.parse_methods(
        ["Q-TDQC", "Q-TDQC@0.4", "q-tdqc@0.5", "RNN-TDQC/H1", "RNN-TDQC/H1@0.43", "lookahead/H1", "probs_entropy/H20"]
    )
    assert [m.kind for m in methods] == ["q", "q", "q", "value", "value", "lookahead", "entropy"]
    assert [m.predictor for m in methods[:5]] == ["Q-TDQC"] * 3 + ["RNN-TDQC"] * 2
    assert [m.threshold for m in methods] == [None, 0.4, 0.5, None, 0.43, None, None]
    assert [m.depth for m in methods] == [None, None, None, 1, 1, 1, 20]
    assert methods[0].display(1.5) == "Q-TDQC guided (no simulator)"
    assert methods[1].display(1.5) == "Q-TDQC guided (no simulator, thresh 0.4)"
    assert methods[4].display(1.5) == "RNN-TDQC guided, thresh 0.43, H = 1"
    assert methods[5].display(1.5) == "Lookahead only (no value, H = 1)"
    # the default depth stays the config's
    assert search_experiment.parse_methods(["RNN-TDQC"])[0].depth is None


@pytest.mark.parametrize(
    "names, match",
    [
        (["Q-TDQC/H1"], "no lookahead depth"),
        (["Q-TDQC@"], "nothing after '@'"),
        (["Q-TDQC@x"], "not a number"),
        (["Q-TDQC@-0.1"], r"\[0, 1\]"),
        (["RNN-TDQC/H0"], "'/H<int >= 1>'"),
        (["RNN-TDQC/80"], "'/H<int >= 1>'"),
        (["RNN-TDQC/Hx"], "'/H<int >= 1>'"),
        (["greedy/H1"], "does not search"),
        (["temperature@0.4"], "does not search"),
        (["lookahead@0.4"], "no predicted failure"),
        (["Q-RNN/H1"], "neither"),
        (["Q-TDQC", "Q-TDQC"], "repeated"),
    ],
)
def test_parse_methods_rejects_bad_q_and_depth_names(names, match):
    with pytest.raises(ValueError, match=match):
        search_experiment.parse_methods(names)


def _rows():
    # Two seeds, two tasks, two episodes each; success chosen by hand.
    rows = []
    success = {
        ("greedy", 0, "a"): [1, 0], ("greedy", 0, "b"): [0, 0], ("greedy", 1, "a"): [1, 1], ("greedy", 1, "b"): [0, 0],
        ("RNN-TDQC", 0, "a"): [1, 1], ("RNN-TDQC", 0, "b"): [1, 0], ("RNN-TDQC", 1, "a"): [1, 0], ("RNN-TDQC", 1, "b"): [0, 0],
    }
    for (method, seed, task), outcomes in success.items():
        for episode, s in enumerate(outcomes):
            searched = 0 if method == "greedy" else 10 + episode
            rows.append(dict(seed=seed, method=method, task=task, episode=episode, variation_seed=0, success=float(s),
                             length=20, extra_sim_steps=4 * searched, searched_steps=searched))
    return rows


def test_summary_means_and_standard_errors():
    methods = search_experiment.parse_methods(["greedy", "RNN-TDQC"])
    summary = search_report.summarise(_rows(), methods, ["a", "b"], [0, 1])
    greedy, guided = summary
    # greedy task a: seeds 0.5 and 1.0 -> mean 0.75, se = std([.5, 1], ddof=1) / sqrt(2) = 0.25
    assert greedy["success/a"] == pytest.approx((0.75, 0.25))
    assert greedy["success/b"] == pytest.approx((0.0, 0.0))
    # guided average per seed: seed 0 (1.0 + 0.5) / 2 = 0.75, seed 1 (0.5 + 0) / 2 = 0.25
    assert guided["per_seed_average"] == pytest.approx([0.75, 0.25])
    assert guided["success/average"] == pytest.approx((0.5, 0.25))
    # extra steps: episodes searched 10 and 11 steps at M = 4 -> 42 per episode in every seed
    assert guided["extra_sim_steps"] == pytest.approx((42.0, 0.0))
    assert guided["searched_fraction"] == pytest.approx((10.5 / 20, 0.0))
    assert greedy["extra_sim_steps"] == pytest.approx((0.0, 0.0))


def test_paired_differences_count_matched_episodes():
    result = search_report.paired_differences(_rows(), "RNN-TDQC", "greedy", [0, 1])
    # per seed: 0.75 - 0.25 = 0.5 and 0.25 - 0.5 = -0.25
    mean, se = result["difference"]
    assert mean == pytest.approx(0.125)
    assert se == pytest.approx(np.std([0.5, -0.25], ddof=1) / math.sqrt(2))
    # guided wins (seed 0, a, ep 1), (seed 0, b, ep 0); loses (seed 1, a, ep 1)
    assert (result["wins"], result["losses"], result["episodes"]) == (2, 1, 8)
    # exact McNemar: 2 of 3 discordant pairs, two-sided p = 2 * P(X <= 1 | n = 3) = 2 * 4 / 8
    assert result["p_value"] == pytest.approx(1.0)
    assert search_report.paired_differences(_rows(), "greedy", "RNN-TDQC", [0, 1])["p_value"] == pytest.approx(1.0)


def test_comparison_pairs_cover_greedy_guides_and_thresholds():
    methods = search_experiment.parse_methods(
        ["greedy", "temperature", "probs_entropy", "RNN-BCE", "RNN-TDQC", "RNN-TDQC@0.3", "RNN-BCE@0.3"]
    )
    pairs = search_report.comparison_pairs(methods)
    assert pairs[:6] == [(m.name, "greedy") for m in methods[1:]]
    assert set(pairs[6:]) == {
        ("RNN-BCE", "probs_entropy"), ("RNN-TDQC", "RNN-BCE"), ("RNN-TDQC", "probs_entropy"),
        ("RNN-TDQC@0.3", "RNN-TDQC"), ("RNN-BCE@0.3", "RNN-TDQC@0.3"), ("RNN-BCE@0.3", "RNN-BCE"),
    }
    assert len(pairs) == len(set(pairs)) == 12
    with_lookahead = search_report.comparison_pairs(search_experiment.parse_methods(["greedy", "lookahead", "RNN-TDQC"]))
    assert with_lookahead == [("lookahead", "greedy"), ("RNN-TDQC", "greedy"), ("RNN-TDQC", "lookahead")]


def test_the_lookahead_only_search_moves_on_exact_outcomes_alone():
    from tensordict import TensorDict

    guide = search_experiment.constant_guide()
    out = guide(TensorDict({"observation": torch.randn(3, 39)}, [3]))
    assert out["state_value"].shape == (3, 1) and bool((out["state_value"] == 0.5).all())
    assert search_experiment.SearchMethod("lookahead", "lookahead").display(1.5) == "Lookahead only (no value)"


def test_deviated_steps_count_steps_off_the_argmax():
    from envs.policy import TokenPolicy

    policy = TokenPolicy(num_tasks=2)
    logits = torch.randn(5, 1, 4, 256)
    tokens = logits.argmax(-1)
    tokens[1, 0, 2] = (tokens[1, 0, 2] + 1) % 256  # step 1 leaves the argmax in one dimension
    tokens[3, 0] = (tokens[3, 0] + 7) % 256  # step 3 in all four
    keys = policy.tensor_keys
    rollout = TensorDict({keys.action_tokens: tokens, keys.action_logits: logits}, [5])
    assert search_experiment.deviated_steps(rollout, policy) == 2


def test_mean_se_single_value_has_no_error():
    mean, se = search_report.mean_se([0.4])
    assert mean == 0.4 and math.isnan(se)
    assert search_report._cell((0.4, se)) == "0.40"


def test_table_has_a_row_per_method_and_a_column_per_task():
    methods = search_experiment.parse_methods(["greedy", "RNN-TDQC"])
    summary = search_report.summarise(_rows(), methods, ["a", "b"], [0, 1])
    table = search_report.table_markdown(summary, methods, ["a", "b"], 1.5)
    lines = table.splitlines()
    assert len(lines) == 4 and lines[0].startswith("| Method | a | b | Average")
    assert "| RNN-TDQC guided | 0.75 ± 0.25 | 0.25 ± 0.25 | **0.50 ± 0.25** | 42 ± 0 | 52% | 20 ± 0 | n/a |" == lines[3]


def test_primers_are_shared_per_key_and_conflicts_are_named():
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    class Env:
        def __init__(self):
            self.transforms = []

        def append_transform(self, transform):
            self.transforms.append(transform)

    a = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8)
    b = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8)
    env = Env()
    search_experiment.add_primers(env, {"A": a, "B": b})
    assert len(env.transforms) == 1
    c = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=16)
    with pytest.raises(ValueError, match="recurrent-state key"):
        search_experiment.add_primers(Env(), {"A": a, "C": c})
    lstm = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8, rnn="lstm")
    env = Env()
    search_experiment.add_primers(env, {"A": a, "L": lstm})
    assert len(env.transforms) == 2


def test_saved_predictors_reload_identically(tmp_path):
    from omegaconf import OmegaConf

    from torchrl_tdqc.experiment.methods import METHODS, build_predictor

    model = dict(rnn_hidden=8, safe_hidden=8, mlp_hidden=8, head_hidden=8)
    cfg = OmegaConf.create(dict(train=dict(model=model)))
    torch.manual_seed(0)
    net = build_predictor(METHODS["RNN-TDQC"], (4, 10), model)
    search_experiment.save_predictors({"RNN-TDQC": net}, {"RNN-TDQC": (4, 10)}, 3, cfg, tmp_path)
    loaded = search_experiment.load_predictors(["RNN-TDQC"], 3, str(tmp_path))["RNN-TDQC"]
    td = TensorDict({"token_probs": torch.rand(5, 4, 10), "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    assert torch.equal(net(td.clone())["state_value"], loaded(td.clone())["state_value"])
    with pytest.raises(FileNotFoundError, match="seed 4"):
        search_experiment.load_predictors(["RNN-TDQC"], 4, str(tmp_path))


def test_q_methods_are_compared_with_greedy_their_full_search_and_the_simulator_guides():
    methods = search_experiment.parse_methods(["greedy", "RNN-TDQC", "RNN-TDQC/H1", "Q-TDQC", "Q-TDQC@0.4"])
    pairs = search_report.comparison_pairs(methods)
    assert ("Q-TDQC", "greedy") in pairs and ("Q-TDQC@0.4", "greedy") in pairs
    assert ("Q-TDQC@0.4", "Q-TDQC") in pairs
    assert ("Q-TDQC", "RNN-TDQC") in pairs and ("Q-TDQC", "RNN-TDQC/H1") in pairs


def test_summary_reports_wall_clock_per_decision():
    rows = [dict(r, seconds=0.02 * r["length"] * (1 + r["seed"])) for r in _rows()]
    methods = search_experiment.parse_methods(["greedy", "RNN-TDQC"])
    greedy, _ = search_report.summarise(rows, methods, ["a", "b"], [0, 1])
    assert greedy["ms_per_decision"] == pytest.approx((30.0, 10.0))  # 20 and 40 ms per step on seeds 0 and 1
    assert "Wall clock / decision (ms)" in search_report.table_markdown([greedy], methods[:1], ["a", "b"], 1.5)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"hidden_size": 0}, "q_guide.hidden_size"),
        ({"history": "chosen_token_probs"}, "action-independent"),
        ({"search_every": 0}, "q_guide.search_every"),
        ({"search_until_step": "never"}, "q_guide.search_until_step"),
    ],
)
def test_bad_q_guide_settings_are_refused_before_any_work(override, match):
    from hydra import compose, initialize_config_dir
    from pathlib import Path

    from envs.configs import validate

    folder = str(Path(__file__).parents[1] / "trainers" / "config")
    with initialize_config_dir(config_dir=folder, version_base=None):
        validate(compose("action_search", overrides=["run_dir=unused"]))
        (key, value), = override.items()
        cfg = compose("action_search", overrides=["run_dir=unused", f"q_guide.{key}={value}"])
    with pytest.raises(ValueError, match=match):
        validate(cfg)


def test_search_jobs_run_on_the_experiment_launcher_in_order_on_one_thread():
    # one process pool in the project: the search's jobs go through LocalLauncher, same order either way
    import torch

    from envs.search_experiment import run_jobs

    jobs = [(2, 10), (3, 2), (5, 1), (7, 3)]
    assert list(run_jobs(pow, jobs, 1)) == list(run_jobs(pow, jobs, 2)) == [1024, 9, 5, 343]
    # spawned workers play on one thread, as the parent does
    assert list(run_jobs(torch.get_num_threads, [(), ()], 2)) == [1, 1]
    assert list(run_jobs(pow, [], 2)) == []


def _tiny_split(seed=0):
    from torchrl_tdqc.data import split_by_task
    from torchrl_tdqc.data.synthetic import HiddenProgressTask

    td = HiddenProgressTask(num_tasks=4).sample(48, seed=seed)
    return split_by_task(td, seed=0, unseen_fraction=0.25, train_fraction=0.6)


def _guide_cfg(lr=0.01):
    from omegaconf import OmegaConf

    model = dict(rnn_hidden=8, safe_hidden=8, mlp_hidden=8, head_hidden=8)
    train = dict(lr=lr, epochs=3, patience=2, min_epochs=0, batch_episodes=8, weight_decay=0.0,
                 target_update_interval=2, class_weights=None, grad_clip=1.0, model=model)
    return OmegaConf.create(dict(train=train, progress=False))


def test_trained_guides_are_cached_and_reloaded_identically(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path))
    split, cfg = _tiny_split(), _guide_cfg()
    nets, report = search_experiment.train_predictors(["RNN-TDQC"], split, 1, cfg)
    assert "cached" not in report["RNN-TDQC"] and report["RNN-TDQC"]["seconds"] >= 0
    saved = list((tmp_path / "guides").iterdir())
    assert len(saved) == 1 and saved[0].name.startswith("RNN-TDQC-seed1-")
    assert saved[0] == search_experiment.guide_cache_path("RNN-TDQC", 1, OmegaConf.to_container(cfg.train), split)

    def no_training(*args, **kwargs):
        raise AssertionError("a cached guide was trained again")

    monkeypatch.setattr(search_experiment, "fit_learned", no_training)
    again, cached = search_experiment.train_predictors(["RNN-TDQC"], split, 1, cfg)
    assert cached["RNN-TDQC"]["cached"] == str(saved[0])
    assert cached["RNN-TDQC"]["best_epoch"] == report["RNN-TDQC"]["best_epoch"]
    for mine, theirs in zip(again["RNN-TDQC"].state_dict().values(), nets["RNN-TDQC"].state_dict().values()):
        assert torch.equal(mine, theirs)
    # another seed, other settings or other episodes: another key, so the guide is trained
    paths = {search_experiment.guide_cache_path("RNN-TDQC", 1, OmegaConf.to_container(cfg.train), split),
             search_experiment.guide_cache_path("RNN-TDQC", 2, OmegaConf.to_container(cfg.train), split),
             search_experiment.guide_cache_path("RNN-TDQC", 1, OmegaConf.to_container(_guide_cfg(lr=0.02).train), split),
             search_experiment.guide_cache_path("RNN-TDQC", 1, OmegaConf.to_container(cfg.train), _tiny_split(seed=1)),
             search_experiment.guide_cache_path("RNN-BCE", 1, OmegaConf.to_container(cfg.train), split)}
    assert len(paths) == 5
    with pytest.raises(AssertionError, match="trained again"):
        search_experiment.train_predictors(["RNN-TDQC"], split, 2, cfg)
