"""The task-progress methods (envs/progress.py): their features on hand-built MetaWorld observations,
computed causally, derived when loaded so that the protocol gives what a dataset that stored them
gives, and the registry hook that names them in configs."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from envs.progress import (
    PROGRESS_KEY,
    PROGRESS_METHODS,
    PROGRESS_TOKENS_KEY,
    TaskProgress,
    TaskProgressSpec,
    progress_from_start,
    task_progress,
    with_task_progress,
)
from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.methods import METHODS, MethodSpec, register_methods, resolve_methods
from torchrl_tdqc.experiment.protocol import run_protocol

SPLIT = {"unseen_fraction": 0.25, "train_fraction": 0.6}
TRAIN = {"epochs": 2, "patience": 2, "batch_episodes": 16, "lr": 3e-3, "weight_decay": 0.0,
         "target_update_interval": 2, "model": {"rnn_hidden": 8, "head_hidden": 8}}
EVALUATION = {"quantiles": [0.0, 0.5, 1.0], "ece_bins": 5, "alphas": [0.3], "fit_fraction": 0.5, "example_alpha": 0.3}


def _observation(hand, obj, goal) -> torch.Tensor:
    """One MetaWorld observation: hand 0:3, object 4:7, goal 36:39 (everything else a distractor)."""
    obs = torch.full((39,), 7.0)
    obs[0:3], obs[4:7], obs[36:39] = torch.tensor(hand), torch.tensor(obj), torch.tensor(goal)
    return obs


def test_features_on_a_hand_built_episode_in_decimetres():
    goal = [0.0, 0.5, 0.0]
    episode = torch.stack([
        _observation([0.0, 0.0, 0.3], [0.0, 0.0, 0.0], goal),
        _observation([0.0, 0.1, 0.0], [0.0, 0.1, 0.0], goal),
        _observation([0.0, 0.4, 0.0], [0.0, 0.4, 0.0], goal),
    ])
    got = task_progress(episode)
    # object-goal 0.5, 0.4, 0.1; hand-object 0.3, 0, 0; hand-goal sqrt(0.34), 0.4, 0.1;
    # progress 0, 0.1, 0.4; object travel 0, 0.1, 0.4 (metres; the features are in decimetres)
    expected = torch.tensor([[0.5, 0.3, 0.34 ** 0.5, 0.0, 0.0],
                             [0.4, 0.0, 0.4, 0.1, 0.1],
                             [0.1, 0.0, 0.1, 0.4, 0.4]]) * 10
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    # batched episodes read each episode's own first step
    batch = torch.stack([episode, episode.flip(0)])
    torch.testing.assert_close(task_progress(batch)[0], got)
    torch.testing.assert_close(task_progress(batch)[1, 0, 3:], torch.zeros(2))


def test_step_t_reads_steps_0_to_t_only():
    gen = torch.Generator().manual_seed(0)
    episode = torch.rand(1, 12, 39, generator=gen)
    changed = episode.clone()
    changed[0, 6:] = torch.rand(6, 39, generator=gen)
    assert torch.equal(task_progress(episode)[0, :6], task_progress(changed)[0, :6])
    assert not torch.equal(task_progress(episode)[0, 6:], task_progress(changed)[0, 6:])


def test_bad_observations_are_named():
    with pytest.raises(ValueError, match=r"\[\.\.\., T, 39\].*\(2, 5, 12\)"):
        task_progress(torch.zeros(2, 5, 12))
    from tensordict import TensorDict

    with pytest.raises(ValueError, match=r"read \['observation'\].*lack \['observation'\].*token_probs"):
        with_task_progress(TensorDict({"token_probs": torch.zeros(2, 3, 4)}, [2, 3]))
    with pytest.raises(ValueError, match=r"lack \['token_probs'\]"):
        with_task_progress(TensorDict({"observation": torch.zeros(2, 3, 39)}, [2, 3]), tokens_key="token_probs")


def test_the_methods_are_registered_and_named_in_configs_after_one_import():
    assert [s.name for s in resolve_methods(["RNN-TDQC-progress", "rnn-bce on task progress"])] == [
        "RNN-TDQC-progress", "RNN-BCE-progress"]
    tdqc = METHODS["RNN-TDQC-progress"]
    assert isinstance(tdqc, TaskProgressSpec) and tdqc.signal_keys == ("observation",) and tdqc.in_key == PROGRESS_KEY
    assert (tdqc.twin, tdqc.estimator, tdqc.loss_function) == ("RNN-BCE-progress", "td0", "l2")
    register_methods(*PROGRESS_METHODS)  # again: a no-op
    with pytest.raises(ValueError, match="'RNN-TDQC' .*already a method"):
        register_methods(dataclasses.replace(METHODS["RNN-TDQC"], predictor="mlp"))
    with pytest.raises(ValueError, match="already a method.*'RNN-TDQC'"):
        register_methods(dataclasses.replace(METHODS["RNN-TDQC"], name="mine", display="RNN-TDQC (Ours)"))
    with pytest.raises(ValueError, match="not a MethodSpec"):
        register_methods("RNN-TDQC")
    assert "mine" not in METHODS


def _with_observations(td, *, store_progress: bool):
    """Random MetaWorld-shaped observations; with ``store_progress`` the features too, computed
    episode by episode from the flat steps (an independent path from the padded one)."""
    gen = torch.Generator().manual_seed(3)
    obs = torch.rand(td.shape[0], 39, generator=gen) * 0.5
    td = td.clone()
    td.set("observation", obs)
    if store_progress:
        starts = torch.nonzero(td.get("is_init").reshape(-1)).reshape(-1).tolist() + [td.shape[0]]
        progress = torch.cat([task_progress(obs[a:b].unsqueeze(0))[0] for a, b in zip(starts[:-1], starts[1:])])
        td.set(PROGRESS_KEY, progress)
        td.set(PROGRESS_TOKENS_KEY, torch.cat([progress, td.get("token_probs").flatten(1).float()], -1))
    return td


@pytest.mark.parametrize("name", ["RNN-TDQC-progress", "RNN-TDQC-progress-tokens"])
def test_the_protocol_on_derived_features_equals_it_on_stored_ones(tmp_path, name):
    """Derived when loaded (train, val-seen and every scored split) or stored in the dataset: the
    same network and the same numbers to the last bit."""
    td = HiddenProgressTask(num_tasks=4).sample(120, seed=0)
    meta = {"tasks": ["a", "b", "c", "d"]}
    derived = save_dataset(_with_observations(td, store_progress=False), tmp_path / "derived", meta)
    stored = save_dataset(_with_observations(td, store_progress=True), tmp_path / "stored", meta)
    spec = METHODS[name]
    plain = MethodSpec(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(MethodSpec)})
    assert type(plain) is MethodSpec and plain.signal_keys == (spec.in_key,)
    runs = [run_protocol([method], str(path), tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN,
                         evaluation=EVALUATION).eval_results[0]
            for method, path in ((spec, derived), (plain, stored))]
    assert runs[0].splits == runs[1].splits and runs[0].training == runs[1].training


def _reference(obs: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    """Step t's features from the observation at the start of its episode (a step after a done)."""
    out, start = [], obs[0]
    for t in range(len(obs)):
        if t > 0 and bool(done[t - 1]):
            start = obs[t]
        out.append(progress_from_start(obs[t], start))
    return torch.stack(out)


def test_the_transform_writes_the_features_of_the_episode_so_far_on_metaworld():
    from torchrl.envs.utils import check_env_specs

    from envs.factory import make_env

    env = make_env("push-v3", 3, max_steps=30).append_transform(TaskProgress())
    check_env_specs(env)
    torch.manual_seed(0)
    td = env.rollout(30)
    obs = torch.cat([td["observation"][:1], td["next", "observation"]])
    torch.testing.assert_close(td[PROGRESS_KEY], task_progress(td["observation"].unsqueeze(0))[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(td["next", PROGRESS_KEY], task_progress(obs.unsqueeze(0))[0, 1:], atol=1e-6, rtol=0)
    assert float(td["next", PROGRESS_KEY][..., 4].max()) > 0  # the features move with the episode


def test_a_partial_reset_renews_only_the_reset_env_start():
    from torchrl.envs import SerialEnv

    from envs.factory import make_env

    env = SerialEnv(2, [lambda: make_env("reach-v3", 1, max_steps=7),
                        lambda: make_env("push-v3", 2, max_steps=11)]).append_transform(TaskProgress())
    torch.manual_seed(0)
    td = env.rollout(25, break_when_any_done=False)
    for b in range(2):
        done = td["next", "done"][b].reshape(-1)
        assert int(done.sum()) >= 2  # each env reset at least twice, at different steps
        torch.testing.assert_close(td[PROGRESS_KEY][b], _reference(td["observation"][b], done), atol=1e-6, rtol=0)


def test_a_partial_reset_call_keeps_the_other_envs_start():
    from torchrl.envs import SerialEnv
    from torchrl.envs.utils import step_mdp

    from envs.factory import make_env

    env = SerialEnv(2, [lambda: make_env("reach-v3", 1, max_steps=20),
                        lambda: make_env("push-v3", 2, max_steps=20)]).append_transform(TaskProgress())
    torch.manual_seed(0)
    td = env.reset()
    start = td["observation_start"].clone()
    for _ in range(3):
        td = step_mdp(env.step(td.set("action", env.action_spec.rand())))
    assert not torch.equal(td["observation"][1], start[1])  # the second env moved
    td.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(td)
    assert torch.equal(out["observation_start"][0], out["observation"][0])
    assert torch.equal(out["observation_start"][1], start[1])
    torch.testing.assert_close(out[PROGRESS_KEY][1], progress_from_start(out["observation"][1], start[1]))


def test_a_step_without_the_reset_start_is_refused():
    from envs.factory import make_env

    env = make_env("reach-v3", 1, max_steps=5).append_transform(TaskProgress())
    td = env.reset().exclude("observation_start")
    td.set("action", env.action_spec.rand())
    with pytest.raises(ValueError, match="'observation_start' missing.*reset the env through the transform"):
        env.step(td)


def test_a_derived_input_method_cannot_guide_a_search_or_a_ranking():
    from envs.ranking_experiment import parse_guides
    from envs.search_experiment import parse_methods

    assert not METHODS["RNN-TDQC-progress"].input_recorded
    assert METHODS["RNN-TDQC"].input_recorded and METHODS["RNN-TDQC-state"].input_recorded
    assert [m.name for m in parse_methods(["greedy", "RNN-TDQC"])] == ["greedy", "RNN-TDQC"]
    with pytest.raises(ValueError, match="'RNN-TDQC-progress@0.4' reads 'task_progress', derived when a dataset"):
        parse_methods(["greedy", "RNN-TDQC-progress@0.4"])
    with pytest.raises(ValueError, match="guides: 'RNN-BCE-progress' reads 'task_progress'"):
        parse_guides(["RNN-TDQC", "RNN-BCE-progress"])
