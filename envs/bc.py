"""Behaviour cloning of :class:`~envs.policy.TokenPolicy` on expert demonstrations, cached."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import trange

from envs.cache import announce, cache_path
from envs.demos import demo_counts_suffix, load_demos
from envs.policy import TokenPolicy, tokenize
from envs.suites import suite_tasks

__all__ = ["BCConfig", "train_token_policy", "bootstrap_rows", "policy_path", "load_or_train_policy"]


@dataclass
class BCConfig:
    """Everything that fixes a trained policy (its cache name is derived from it).

    The defaults are the honest difficulty knobs that give a VLA-like success mix on
    mt10: few demonstrations, a small MLP, a short training run.

    ``task_num_demos`` (``{task: n}``) gives some tasks another number of demonstrations than
    ``num_demos`` (what a deployment has when some tasks were demonstrated less): task ``k``
    trains on the first ``n`` of its demonstrations (MetaWorld's training variations in order,
    as :func:`envs.demos.record_demos` plays them). ``steps`` is the checkpoint: fewer steps is
    an earlier policy. Both are in :meth:`name`, so a policy's cache key says how it was made.

    ``ensemble_size`` ``K > 1`` makes the policy a deep ensemble (:class:`~envs.policy.TokenPolicy`
    with ``ensemble_size=K``): member ``k`` is exactly the single policy this config trains with
    ``seed + k`` (its own initial weights and minibatch stream, the same demonstrations), and the
    policy's token distribution is the members' mean softmax, so their disagreement flattens it.
    ``K = 1`` is the single policy; only ``K != 1`` extends :meth:`name` (``-ens{K}``) and
    :meth:`to_dict`, so the default policy, its checkpoint and every dataset keep their keys.

    ``ensemble_bootstrap`` makes it a bagged ensemble: member ``k`` trains on a bootstrap
    resample of each task's demonstrations (as many demonstrations as the task has, drawn with
    replacement, whole demonstrations at a time; the draw is fixed by ``seed + k``), so members
    disagree where some demonstrations cover a state and others do not, not only where their
    initial weights differ. Every member keeps the full demonstrations' observation
    normalisation. It extends :meth:`name` with ``-bag`` and needs ``ensemble_size > 1``.

    Examples:
        >>> BCConfig(suite="mt50", ensemble_size=5).name().endswith("-seed0-ens5")
        True
        >>> BCConfig().name() == BCConfig(ensemble_size=1).name()
        True
        >>> BCConfig(suite="mt50", ensemble_size=5, ensemble_bootstrap=True).name().endswith("-ens5-bag")
        True
    """

    suite: str = "mt10"
    num_demos: int = 5
    task_num_demos: dict[str, int] = field(default_factory=dict)
    action_noise: float = 0.0
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.01
    seed: int = 0
    ensemble_size: int = 1
    ensemble_bootstrap: bool = False

    def __post_init__(self) -> None:
        # plain containers (a Hydra config passes DictConfig/ListConfig), so asdict() is JSON-ready
        self.task_num_demos = {str(k): int(v) for k, v in dict(self.task_num_demos or {}).items()}
        self.hidden_sizes = [int(h) for h in self.hidden_sizes]
        k = self.ensemble_size
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"BCConfig.ensemble_size={k!r} ({type(k).__name__}); expected an int >= 1 "
                             "(1: a single policy, K > 1: an ensemble of K)")
        if not isinstance(self.ensemble_bootstrap, bool):
            raise ValueError(f"BCConfig.ensemble_bootstrap={self.ensemble_bootstrap!r}; expected true or false")
        if self.ensemble_bootstrap and k == 1:
            raise ValueError("BCConfig.ensemble_bootstrap=True needs ensemble_size > 1 (a bootstrap resample "
                             "of the demonstrations for each member); got ensemble_size=1")

    def name(self) -> str:
        hidden = "x".join(map(str, self.hidden_sizes))
        # only a non-default per-task count extends the name, so existing caches keep their keys
        per_task = demo_counts_suffix(self.task_demo_counts(), self.num_demos)
        return (
            f"{self.suite}-n{self.num_demos}{per_task}-noise{self.action_noise:g}-mlp{hidden}-steps{self.steps}"
            f"-bs{self.batch_size}-lr{self.lr:g}-wd{self.weight_decay:g}-seed{self.seed}"
            + (f"-ens{self.ensemble_size}" if self.ensemble_size != 1 else "")
            + ("-bag" if self.ensemble_bootstrap else "")
        )

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (what checkpoints and dataset metadata record).

        ``ensemble_size`` is left out at 1 and ``ensemble_bootstrap`` when false, so a policy's
        record is the one it had before the knobs existed; ``BCConfig(**config.to_dict()) == config``.
        """
        record = json.loads(json.dumps(asdict(self)))
        if self.ensemble_size == 1:
            del record["ensemble_size"]
        if not self.ensemble_bootstrap:
            del record["ensemble_bootstrap"]
        return record

    def task_demo_counts(self) -> dict[str, int]:
        """``{task: demonstrations}`` for every task of the suite; checks ``task_num_demos``.

        Examples:
            >>> BCConfig(task_num_demos={"reach-v3": 2}).task_demo_counts()["reach-v3"]
            2
        """
        tasks = suite_tasks(self.suite)
        unknown = sorted(set(self.task_num_demos) - set(tasks))
        if unknown:
            raise ValueError(f"BCConfig.task_num_demos: unknown tasks {unknown} for suite {self.suite!r}; "
                             f"expected some of {list(tasks)}")
        counts = {t: int(self.task_num_demos.get(t, self.num_demos)) for t in tasks}
        bad = {t: n for t, n in counts.items() if not 1 <= n <= 50}
        if bad or not 1 <= int(self.num_demos) <= 50:
            raise ValueError(f"BCConfig: demonstrations per task must lie in [1, 50], got num_demos="
                             f"{self.num_demos} and task_num_demos {bad}")
        return counts


def train_token_policy(demos: TensorDictBase, config: BCConfig, *, progress: bool = True) -> TokenPolicy:
    """Trains a :class:`TokenPolicy` by cross-entropy on the demonstrations' binned actions.

    An ensemble (``config.ensemble_size`` ``K > 1``) trains its members one after the other,
    member ``k`` as the single policy of ``seed + k``, and holds their weights; with
    ``config.ensemble_bootstrap`` member ``k`` trains on :func:`bootstrap_rows` of ``seed + k``.

    Args:
        demos: ``[N]`` steps with ``"observation"``, ``"action"`` (in ``[-1, 1]``), ``"task_id"``.
        config: sizes, steps, seed and ensemble size.
    """
    if config.ensemble_size == 1:
        return _train_single(demos, config, progress=progress)
    members = []
    for k in range(config.ensemble_size):
        member = replace(config, seed=config.seed + k, ensemble_size=1, ensemble_bootstrap=False)
        rows = bootstrap_rows(demos, seed=member.seed) if config.ensemble_bootstrap else None
        members.append(_train_single(demos, member, progress=progress, rows=rows))
    return TokenPolicy.ensemble(members).eval()


def bootstrap_rows(demos: TensorDictBase, *, seed: int) -> torch.Tensor:
    """The step indices of a bootstrap resample of ``demos``, drawn whole demonstration by demonstration.

    Each task's ``n`` demonstrations are replaced by ``n`` drawn from them with replacement
    (a seeded ``torch.Generator``), so a demonstration can appear twice or not at all; the
    returned indices list the drawn demonstrations' steps, repeats included.

    Args:
        demos: ``[N]`` steps with ``"task_id"`` and ``"demo"`` (as :func:`envs.demos.load_demos` gives).
        seed: fixes the draw.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> demos = TensorDict({"task_id": torch.tensor([0, 0, 0, 1, 1]), "demo": torch.tensor([0, 0, 1, 2, 3])}, [5])
        >>> rows = bootstrap_rows(demos, seed=0)
        >>> sorted(set(demos["task_id"][rows].tolist()))  # every task keeps its demonstrations' count
        [0, 1]
    """
    generator = torch.Generator().manual_seed(int(seed))
    task_id, demo = demos["task_id"], demos["demo"]
    rows = []
    for task in torch.unique(task_id).tolist():
        ids = torch.unique(demo[task_id == task])
        for d in ids[torch.randint(len(ids), (len(ids),), generator=generator)].tolist():
            rows.append(torch.nonzero(demo == d).flatten())
    return torch.cat(rows)


def _train_single(
    demos: TensorDictBase, config: BCConfig, *, progress: bool, rows: torch.Tensor | None = None
) -> TokenPolicy:
    """One MLP trained by cross-entropy (``config.seed`` fixes its initial weights and minibatches).

    ``rows`` (a bootstrap resample's steps) restricts the training steps; the observation
    normalisation is always the full ``demos``' (an ensemble's members share it).
    """
    tasks = suite_tasks(config.suite)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    policy = TokenPolicy(num_tasks=len(tasks), hidden_sizes=config.hidden_sizes, task_names=tasks)
    observation = demos["observation"].clone()
    policy.set_normalization(observation.mean(0), observation.std(0))
    task_id, action = demos["task_id"].clone(), demos["action"].clone()
    if rows is not None:
        observation, task_id, action = observation[rows], task_id[rows], action[rows]
    onehot = torch.nn.functional.one_hot(task_id, len(tasks)).float()
    targets = tokenize(action, policy.config["num_bins"])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    for _ in trange(config.steps, desc="behaviour cloning", disable=not progress, leave=False):
        rows = torch.randint(len(observation), (config.batch_size,), generator=generator)
        _, logits = policy._outputs(observation[rows], onehot[rows])
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets[rows].reshape(-1))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    return policy


def _select_demos(config: BCConfig) -> TensorDictBase:
    """The demonstrations of ``config``: the first ``n_k`` demos of each task ``k``."""
    counts = config.task_demo_counts()
    if config.action_noise == 0:
        # noise-free demos of a task do not depend on the other tasks' (envs.demos.record_demos):
        # record each task's first n_k only, the same steps as cutting them from n_max per task
        return load_demos(config.suite, num_demos=config.num_demos, task_num_demos=counts, action_noise=0.0)
    most = max(counts.values())
    demos = load_demos(config.suite, num_demos=most, action_noise=config.action_noise)
    return _first_demos(demos, counts, config.suite)


def _first_demos(demos: TensorDictBase, counts: dict[str, int], suite: str) -> TensorDictBase:
    """The first ``counts[task]`` demonstrations of each task of ``demos`` (recorded in task order)."""
    most = max(counts.values())
    if all(n == most for n in counts.values()):
        return demos
    # demo ids run task by task, in recording order: the rank of a demo within its task
    task_id, demo = demos["task_id"], demos["demo"]
    first_demo = torch.zeros(int(task_id.max()) + 1, dtype=torch.int64)
    for k in torch.unique(task_id).tolist():
        first_demo[k] = demo[task_id == k].min()
    rank = demo - first_demo[task_id]
    limit = torch.tensor([counts[t] for t in suite_tasks(suite)], dtype=torch.int64)
    return demos[rank < limit[task_id]]


def policy_path(config: BCConfig) -> Path:
    """Where the policy of ``config`` is cached."""
    return cache_path("policies", config.name() + ".pt")


def load_or_train_policy(config: BCConfig | None = None, *, retrain: bool = False) -> tuple[TokenPolicy, Path]:
    """The cached policy of ``config``; trained (and cached) first if missing or ``retrain``.

    Returns:
        ``(policy, checkpoint_path)``; the policy acts greedily unless run under
        ``set_exploration_type(InteractionType.RANDOM)`` (a collector's default: pass
        ``exploration_type`` to it, as :func:`envs.rollouts.collect_episodes` does).
    """
    config = config or BCConfig()
    path = policy_path(config)
    if retrain or not path.is_file():
        announce(f"building token policy {config.name()} at {path}")
        demos = _select_demos(config)
        torch.set_num_threads(1)
        policy = train_token_policy(demos, config)
        policy.save(path, extra={"bc_config": config.to_dict()})
    return TokenPolicy.from_checkpoint(path), path
