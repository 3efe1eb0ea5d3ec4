"""The token policy's ensemble knob (``BCConfig.ensemble_size``, ``TokenPolicy(ensemble_size=K)``)."""
from __future__ import annotations

import hashlib
from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType
from torchrl.envs.utils import set_exploration_type

from envs.bc import BCConfig, bootstrap_rows, train_token_policy
from envs.policy import TokenPolicy, tokenize
from envs.suites import suite_tasks

NUM_TASKS = 3


def _digest(tensors) -> str:
    h = hashlib.sha256()
    for name, value in tensors:
        h.update(name.encode())
        h.update(value.detach().numpy().tobytes())
    return h.hexdigest()


def _inputs(n: int = 2, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(n, 39, generator=g),
                       "task_onehot": torch.eye(NUM_TASKS)[torch.arange(n) % NUM_TASKS]}, [n])


def _demos() -> TensorDict:
    g = torch.Generator().manual_seed(2)
    return TensorDict({"observation": torch.randn(64, 39, generator=g), "action": torch.rand(64, 4, generator=g) * 2 - 1,
                       "task_id": torch.randint(10, (64,), generator=g)}, [64])


def _mlp(trunk, head, x):
    """The member's forward written out from its weights (Linear + ReLU, then the linear head)."""
    for layer in trunk:
        if isinstance(layer, torch.nn.Linear):
            x = torch.relu(x @ layer.weight.T + layer.bias)
    return x, (x @ head.weight.T + head.bias).unflatten(-1, (4, 256))


def test_single_policy_is_bit_for_bit_the_policy_from_before_the_knob():
    # Digests recorded with the code before the knob existed (commit 759a9bd): the same seed gives
    # the same initial weights, state-dict keys and logits; then the same behaviour-cloned weights.
    for kwargs in ({}, {"ensemble_size": 1}):
        torch.manual_seed(0)
        policy = TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[8, 8], **kwargs)
        inputs = _inputs()
        inputs["task_onehot"] = torch.eye(NUM_TASKS)[[0, 2]]
        with torch.no_grad():
            logits = policy(inputs.clone())["vla_action", "logits"]
        assert list(policy.state_dict()) == ["obs_mean", "obs_std", "action_tokenizer.low", "action_tokenizer.high",
                                             "trunk.0.weight", "trunk.0.bias", "trunk.2.weight", "trunk.2.bias",
                                             "head.weight", "head.bias"]
        assert _digest(policy.state_dict().items())[:16] == "2ca3ef41eb6f7455"
        assert hashlib.sha256(logits.numpy().tobytes()).hexdigest()[:16] == "d245c0d8391f5379"
        assert "ensemble_size" not in policy.config and policy.ensemble_size == 1
    # Trained weights depend on the CPU's kernels (AVX-512 or not round differently), so they are
    # checked against the behaviour-cloning loop as it was before the knob, written out here.
    config = BCConfig(hidden_sizes=[16], steps=5, batch_size=32)
    trained = train_token_policy(_demos(), config, progress=False)
    assert torch.equal(_flat(trained), _flat(_bc_before_the_knob(_demos(), config)))
    assert not torch.equal(_flat(trained), _flat(_bc_before_the_knob(_demos(), replace(config, steps=4))))


def _flat(policy: TokenPolicy) -> torch.Tensor:
    return torch.cat([v.flatten().float() for v in policy.state_dict().values()])


def _bc_before_the_knob(demos: TensorDict, config: BCConfig) -> TokenPolicy:
    """Commit 759a9bd's ``train_token_policy``: one MLP through its ``trunk`` and ``head``."""
    tasks = suite_tasks(config.suite)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    policy = TokenPolicy(num_tasks=len(tasks), hidden_sizes=config.hidden_sizes, task_names=tasks)
    observation, onehot = demos["observation"], torch.nn.functional.one_hot(demos["task_id"], len(tasks)).float()
    targets = tokenize(demos["action"], policy.config["num_bins"])
    policy.set_normalization(observation.mean(0), observation.std(0))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    for _ in range(config.steps):
        rows = torch.randint(len(observation), (config.batch_size,), generator=generator)
        x = torch.cat([(observation[rows] - policy.obs_mean) / policy.obs_std, onehot[rows]], -1)
        logits = policy.head(policy.trunk(x)).unflatten(-1, (4, policy.config["num_bins"]))
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets[rows].reshape(-1))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy


def test_ensemble_reads_the_mean_of_its_members_softmaxes():
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16, 8], ensemble_size=3)
    policy.set_normalization(torch.randn(39), torch.rand(39) + 0.5)
    td = _inputs(n=5)
    x = torch.cat([(td["observation"] - policy.obs_mean) / policy.obs_std, td["task_onehot"]], -1)
    with torch.no_grad():
        members = [_mlp(trunk, head, x) for trunk, head in zip(policy.trunks, policy.heads)]
        probs = torch.stack([logits.softmax(-1) for _, logits in members]).mean(0)
        features = torch.stack([f for f, _ in members]).mean(0)
        out = policy(td.clone())
        member_logits = policy.member_logits(td)
    torch.testing.assert_close(member_logits, torch.stack([logits for _, logits in members]))
    torch.testing.assert_close(out["vla_action", "logits"][:, 0].exp(), probs)
    tokens = out["vla_action", "tokens"][:, 0]
    assert torch.equal(tokens, probs.argmax(-1))
    torch.testing.assert_close(out["token_probs"], probs.sort(-1, descending=True).values[..., :10])
    torch.testing.assert_close(out["chosen_token_probs"], probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(out["token_entropy"], torch.distributions.Categorical(probs=probs).entropy(),
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["features"], features)
    assert out["features"].shape == (5, 8)
    # members that disagree flatten the mixture: its entropy is at least the members' mean entropy
    member_entropy = torch.distributions.Categorical(logits=member_logits).entropy().mean(0)
    assert (out["token_entropy"] >= member_entropy - 1e-5).all()
    assert (out["token_entropy"] > member_entropy + 1e-3).any()
    # sampling draws from the mixture, and its log-probs are the mixture's
    with set_exploration_type(InteractionType.RANDOM), torch.no_grad():
        sampled = policy(td.clone())
    chosen = probs.gather(-1, sampled["vla_action", "tokens"][:, 0].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(sampled["vla_action", "log_probs"], chosen.log().sum(-1), atol=1e-5, rtol=1e-5)
    # the base class's general path (no logits written) reads the same mixture
    policy.return_logits = False
    with torch.no_grad():
        general = policy(td.clone(), tensordict_out=td.clone())
    torch.testing.assert_close(general["token_probs"], out["token_probs"])
    policy.batch_invariant = True
    with torch.no_grad():
        alone = policy(td[2].clone())
        batched = policy(td.clone())
    assert torch.equal(batched["features"][2], alone["features"])
    assert torch.equal(batched["token_probs"][2], alone["token_probs"])


def test_ensemble_members_are_the_single_policies_of_consecutive_seeds():
    demos = _demos()
    config = BCConfig(hidden_sizes=[16], steps=5, batch_size=32, seed=4, ensemble_size=3)
    ensemble = train_token_policy(demos, config, progress=False)
    assert ensemble.ensemble_size == 3 and not ensemble.training
    for k, (trunk, head) in enumerate(ensemble.members()):
        single = train_token_policy(demos, BCConfig(hidden_sizes=[16], steps=5, batch_size=32, seed=4 + k),
                                    progress=False)
        for mine, theirs in zip([*trunk.parameters(), *head.parameters()], single.parameters()):
            assert torch.equal(mine, theirs)
        assert torch.equal(ensemble.obs_mean, single.obs_mean) and torch.equal(ensemble.obs_std, single.obs_std)
    first, second = (p.detach() for p in (ensemble.heads[0].weight, ensemble.heads[1].weight))
    assert not torch.equal(first, second)


def test_ensemble_checkpoint_round_trip_and_mismatches(tmp_path):
    torch.manual_seed(0)
    ensemble = TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16], ensemble_size=3)
    path = ensemble.save(tmp_path / "ens.pt")
    loaded = TokenPolicy.from_checkpoint(path)
    assert loaded.ensemble_size == 3 and loaded.config == ensemble.config
    td = _inputs(n=4)
    with torch.no_grad():
        for key in ("action", "token_probs", "token_entropy", "features", ("vla_action", "logits")):
            assert torch.equal(loaded(td.clone())[key], ensemble(td.clone())[key])
    with pytest.raises(ValueError, match="ensemble_size: checkpoint 3, policy 1"):
        TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16]).load_checkpoint(path)
    single_path = TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16]).save(tmp_path / "single.pt")
    assert "ensemble_size" not in torch.load(single_path, weights_only=True)["config"]
    with pytest.raises(ValueError, match="ensemble_size: checkpoint 1, policy 2"):
        TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16], ensemble_size=2).load_checkpoint(single_path)
    # the first checkpoint format (its own bin-centre buffer) converts for an ensemble too
    state = {k: v for k, v in ensemble.state_dict().items() if not k.startswith("action_tokenizer.")}
    state["bin_centres"] = -1 + (2 * torch.arange(256, dtype=torch.float32) + 1) / 256
    torch.save({"format": "envs.TokenPolicy/1", "config": ensemble.config, "state_dict": state, "extra": {}},
               tmp_path / "v1.pt")
    with torch.no_grad():
        assert torch.equal(TokenPolicy.from_checkpoint(tmp_path / "v1.pt")(td.clone())["token_probs"],
                           ensemble(td.clone())["token_probs"])


def test_ensemble_size_is_in_the_cache_keys_only_when_not_one(tmp_path, monkeypatch):
    from envs.datasets import dataset_path
    from envs.experiment_data import metaworld_dataset

    default = "mt50-n5-noise0-mlp64x64-steps3000-bs256-lr0.001-wd0.01-seed0"
    assert BCConfig(suite="mt50").name() == BCConfig(suite="mt50", ensemble_size=1).name() == default
    assert BCConfig(suite="mt50", ensemble_size=3).name() == default + "-ens3"
    assert "ensemble_size" not in BCConfig().to_dict()
    for config in (BCConfig(), BCConfig(ensemble_size=3, task_num_demos={"reach-v3": 2})):
        assert BCConfig(**config.to_dict()) == config
    assert BCConfig(ensemble_size=3).to_dict()["ensemble_size"] == 3
    # the dataset's key embeds the policy's name; the mt50 K=1 dataset keeps the name it has in the cache
    k1 = dataset_path("mt50", policy_config=BCConfig(suite="mt50", ensemble_size=1), num_episodes=30, obs_noise=0.01)
    assert k1.name == "mt50-all-ep30-seed0-max500-obsnoise0.01-by-" + default
    # a dataset config's policy block reaches BCConfig (+dataset.policy.ensemble_size=5 on the command line)
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path))  # an empty cache, whatever the caller's holds
    dcfg = dict(kind="metaworld", suite="mt50", tasks=None, num_episodes=30, seed=0, max_steps=500,
                policy={"ensemble_size": 5}, deployment={"obs_noise": 0.01})
    with pytest.raises(FileNotFoundError, match=f"by-{default}-ens5"):
        metaworld_dataset(dcfg, offline=True)


@pytest.mark.parametrize("bad", [0, -2, True, 2.0, "3", None])
def test_bad_ensemble_size_is_refused_naming_the_knob(bad):
    with pytest.raises(ValueError, match=r"BCConfig\.ensemble_size="):
        BCConfig(ensemble_size=bad)
    with pytest.raises(ValueError, match="TokenPolicy: ensemble_size="):
        TokenPolicy(num_tasks=NUM_TASKS, ensemble_size=bad)


def test_ensemble_of_unlike_members_is_refused():
    singles = [TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[8]) for _ in range(2)]
    with pytest.raises(ValueError, match="at least 2"):
        TokenPolicy.ensemble(singles[:1])
    with pytest.raises(ValueError, match="member 1's config"):
        TokenPolicy.ensemble([singles[0], TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[16])])
    singles[1].set_normalization(torch.ones(39), torch.ones(39))
    with pytest.raises(ValueError, match="member 1's observation normalisation"):
        TokenPolicy.ensemble(singles)
    with pytest.raises(ValueError, match="member 0 is itself an ensemble"):
        TokenPolicy.ensemble([TokenPolicy(num_tasks=NUM_TASKS, hidden_sizes=[8], ensemble_size=2), singles[0]])


def _demos_with_ids(num_tasks: int = 3, per_task: int = 4, length: int = 6) -> TensorDict:
    """``per_task`` demonstrations of ``length`` steps for each task, ids in task order (as load_demos records them)."""
    g = torch.Generator().manual_seed(5)
    n = num_tasks * per_task * length
    return TensorDict({
        "observation": torch.randn(n, 39, generator=g), "action": torch.rand(n, 4, generator=g) * 2 - 1,
        "task_id": torch.arange(num_tasks).repeat_interleave(per_task * length),
        "demo": torch.arange(num_tasks * per_task).repeat_interleave(length),
    }, [n])


def test_bootstrap_rows_draw_whole_demonstrations_per_task():
    demos = _demos_with_ids()
    rows = bootstrap_rows(demos, seed=3)
    assert torch.equal(rows, bootstrap_rows(demos, seed=3))
    assert not torch.equal(rows, bootstrap_rows(demos, seed=4))
    drawn = demos[rows]
    for task in range(3):
        ids = drawn["demo"][drawn["task_id"] == task]
        assert len(ids) == 4 * 6  # as many demonstrations as the task has
        assert set(ids.tolist()) <= set(range(task * 4, task * 4 + 4))  # only its own
        counts = torch.bincount(ids - task * 4, minlength=4)
        assert torch.all(counts % 6 == 0)  # whole demonstrations, repeats included
    many = [set(demos[bootstrap_rows(demos, seed=s)]["demo"].tolist()) for s in range(20)]
    assert any(len(ids) < 12 for ids in many)  # some draws leave demonstrations out


def test_bagged_ensemble_of_one_demo_per_task_is_the_plain_ensemble():
    # a resample of one demonstration is that demonstration, so each member sees the plain member's data
    demos = _demos_with_ids(num_tasks=10, per_task=1, length=8)
    kwargs = dict(hidden_sizes=[16], steps=5, batch_size=32, seed=2, ensemble_size=3)
    bagged = train_token_policy(demos, BCConfig(ensemble_bootstrap=True, **kwargs), progress=False)
    plain = train_token_policy(demos, BCConfig(**kwargs), progress=False)
    for mine, theirs in zip(bagged.parameters(), plain.parameters()):
        assert torch.equal(mine, theirs)


def test_bagged_ensemble_members_train_on_their_own_resamples():
    demos = _demos_with_ids(num_tasks=10, per_task=4, length=6)
    kwargs = dict(hidden_sizes=[16], steps=5, batch_size=32, seed=2, ensemble_size=2)
    bagged = train_token_policy(demos, BCConfig(ensemble_bootstrap=True, **kwargs), progress=False)
    plain = train_token_policy(demos, BCConfig(**kwargs), progress=False)
    assert torch.equal(bagged.obs_mean, plain.obs_mean) and torch.equal(bagged.obs_std, plain.obs_std)
    assert not torch.equal(bagged.heads[0].weight, plain.heads[0].weight)
    config = BCConfig(suite="mt10", ensemble_bootstrap=True, ensemble_size=2)
    assert config.name().endswith("-ens2-bag") and BCConfig(**config.to_dict()) == config
    assert "ensemble_bootstrap" not in BCConfig(ensemble_size=2).to_dict()
    with pytest.raises(ValueError, match="ensemble_bootstrap=True needs ensemble_size > 1"):
        BCConfig(ensemble_bootstrap=True)
