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

import dataclasses
from dataclasses import dataclass
import hashlib
import json
from pathlib import Path
import time
from typing import Any, Iterator, Sequence
import warnings

from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
import torch

from envs.bc import BCConfig, load_or_train_policy
from envs.cache import announce, atomic_torch_save, cache_home, cache_path
from envs.experiment_data import prepare_dataset
from envs.factory import EpisodeSpec, make_schedule_env, variation_seed
from envs.policy import TokenPolicy
from envs.search import LookaheadCache, MetaWorldLookahead
from envs.suites import suite_tasks
from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.experiment.evaluation import split_arrays
from torchrl_tdqc.experiment.launchers import LocalLauncher
from torchrl_tdqc.experiment.methods import METHODS, build_predictor, fit_learned, resolve_methods
from torchrl_tdqc.modules import RecurrentQGuide
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.search import SamplingTokenPolicy, ValueGuidedPolicy
from torchrl_tdqc.training import fit_predictor, predict_padded, stepwise_brier

_PREDICTOR_FORMAT = "action_search.predictor/1"


# ----------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class SearchMethod:
    """One curve point of the figure.

    Attributes:
        name: as written in the config (``"greedy"``, ``"temperature"``, ``"probs_entropy"``,
            ``"lookahead"``, a predictor method such as ``"RNN-TDQC"``, ``"RNN-TDQC@0.35"``
            for a threshold, ``"RNN-TDQC/H1"`` for its own lookahead depth, or the
            simulator-free ``"Q-TDQC"`` / ``"Q-TDQC@0.4"``).
        kind: ``"greedy"``, ``"sample"``, ``"entropy"``, ``"lookahead"`` (the search with a
            constant guide: only the exact outcomes of lookaheads that end decide, which says
            what the learned value adds), ``"value"`` or ``"q"`` (the action-conditioned
            :class:`~torchrl_tdqc.modules.RecurrentQGuide` scores the candidates: no simulator).
        predictor: registry name of the guiding predictor (``"value"`` only; ``Q_GUIDE`` for ``"q"``).
        threshold: search only when predicted failure exceeds it (``None``: always). For
            ``"q"`` the failure is ``1 - Q(h_t, greedy action)``.
        depth: this method's lookahead depth H (``None``: ``search.depth``); searched kinds
            with a lookahead only.
    """

    name: str
    kind: str
    predictor: str | None = None
    threshold: float | None = None
    depth: int | None = None

    def display(self, temperature: float) -> str:
        if self.kind == "greedy":
            return "Greedy"
        if self.kind == "sample":
            return f"Temperature {temperature:g} (no search)"
        if self.kind == "entropy":
            return "Probs entropy" + ("" if self.depth is None else f" (H = {self.depth})")
        depth = "" if self.depth is None else f", H = {self.depth}"
        thresh = "" if self.threshold is None else f", thresh {self.threshold:g}"
        if self.kind == "lookahead":
            return f"Lookahead only (no value{depth})"
        if self.kind == "q":
            return f"Q-TDQC guided (no simulator{thresh})"
        base = METHODS[self.predictor].display.replace(" (Ours)", "")
        return f"{base} guided{thresh}{depth}"


#: The simulator-free method's name: the Q-guide (trained with TDQC, SARSA through the taken action).
Q_GUIDE = "Q-TDQC"


def _threshold(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"methods: {name!r}: threshold {text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"methods: {name!r}: threshold {value} is a failure level, expected in [0, 1]")
    return value


def _depth(name: str, text: str) -> int:
    if not text.startswith("H") or not text[1:].isdigit() or int(text[1:]) < 1:
        raise ValueError(f"methods: {name!r}: depth {'/' + text!r} is not '/H<int >= 1>' (e.g. 'RNN-TDQC/H1')")
    return int(text[1:])


def parse_methods(names: Sequence[str]) -> list[SearchMethod]:
    """The methods of the config, checked before any work.

    A name is ``greedy``, ``temperature``, or a searched method ``<base>[/H<depth>][@<threshold>]``
    whose base is ``probs_entropy``, ``lookahead``, a learned predictor method (``RNN-TDQC``) or
    ``Q-TDQC`` (simulator-free: no depth); ``/H<depth>`` overrides ``search.depth`` for that
    method, ``@<threshold>`` (a predictor or ``Q-TDQC``) searches only above that predicted failure.

    Examples:
        >>> [m.kind for m in parse_methods(["greedy", "temperature", "probs_entropy", "lookahead", "RNN-TDQC@0.35"])]
        ['greedy', 'sample', 'entropy', 'lookahead', 'value']
        >>> [(m.kind, m.depth, m.threshold) for m in parse_methods(["RNN-TDQC/H1", "Q-TDQC@0.4"])]
        [('value', 1, None), ('q', None, 0.4)]
    """
    if not names:
        raise ValueError("methods: the list is empty")
    methods = []
    for raw in names:
        name = str(raw)
        base, at, threshold_text = name.partition("@")
        base, slash, depth_text = base.partition("/")
        if at and not threshold_text:
            raise ValueError(f"methods: {name!r}: nothing after '@' (expected a failure threshold in [0, 1])")
        depth = _depth(name, depth_text) if slash else None
        threshold = _threshold(name, threshold_text) if at else None
        if base in ("greedy", "temperature"):
            if slash or at:
                raise ValueError(f"methods: {name!r}: {base} does not search, so it takes no '/H<depth>' or '@<threshold>'")
            methods.append(SearchMethod(name, "greedy" if base == "greedy" else "sample"))
        elif base in ("probs_entropy", "lookahead"):
            if at:
                raise ValueError(f"methods: {name!r}: {base} has no predicted failure to threshold; a threshold "
                                 "needs a predictor method (e.g. 'RNN-TDQC@0.43') or 'Q-TDQC@0.4'")
            methods.append(SearchMethod(name, "entropy" if base == "probs_entropy" else "lookahead", depth=depth))
        elif base.upper() == Q_GUIDE:
            if slash:
                raise ValueError(f"methods: {name!r}: {Q_GUIDE} scores the candidates without a simulator; it has "
                                 "no lookahead depth (drop '/H...')")
            methods.append(SearchMethod(name, "q", Q_GUIDE, threshold))
        else:
            try:
                spec = resolve_methods([base])[0]
            except ValueError as error:
                raise ValueError(
                    f"methods: {name!r} is neither 'greedy', 'temperature', 'probs_entropy', 'lookahead', "
                    f"'{Q_GUIDE}' nor a predictor method[/H<depth>][@threshold]: {error}"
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
            methods.append(SearchMethod(name, "value", spec.name, threshold, depth))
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
    policy, _ = load_or_train_policy(BCConfig(**policy_config(cfg, metadata)))
    return policy, td, metadata, path


def policy_config(cfg: DictConfig, metadata: dict) -> dict:
    """The :class:`~envs.bc.BCConfig` fields of the policy that collected the dataset: its metadata's,
    else the ``dataset`` config's."""
    bc = metadata.get("bc_config")
    return bc if bc is not None else dict(suite=str(cfg.dataset.suite), **dict(cfg.dataset.get("policy") or {}))


# ----------------------------------------------------------------------------- predictors
def train_predictors(names: Sequence[str], split: Any, seed: int, cfg: DictConfig) -> tuple[dict, dict]:
    """Each named predictor trained on ``split.train``, early-stopped on val-seen (as offline_calibrate).

    A trained guide is cached under ``$TORCHRL_TDQC_HOME/guides/``, keyed by a digest of what
    fixes it (:func:`guide_cache_path`: the method, seed, training settings, model sizes and the
    split's episodes themselves), and loaded from there by the next run that would train the same
    one (its report then says ``"cached"``); delete the folder to train again.
    """
    settings = OmegaConf.to_container(cfg.train, resolve=True)
    model = OmegaConf.to_container(cfg.train.model, resolve=True)
    predictors, report, padded = {}, {}, None
    episodes = _episodes_digest(split)  # once: it reads every tensor of the split
    for name in names:
        path = _guide_path(name, seed, settings, episodes)
        cached = _load_cached_guide(path, name)
        if cached is not None:
            predictors[name], summary = cached
            report[name] = dict(summary, cached=str(path))
            continue
        if padded is None:  # only when a guide is trained
            padded = to_padded_episodes(split.train), to_padded_episodes(split.val_seen)
        train, val = padded
        torch.manual_seed(seed)
        start = time.perf_counter()
        net, summary = fit_learned(
            METHODS[name], train, val, split_arrays(val), hparams={"lr": settings["lr"]}, settings=settings,
            seed=seed, progress=bool(cfg.progress), desc=f"seed {seed} {name}",
        )
        predictors[name] = net.eval().requires_grad_(False)
        summary.pop("history")
        report[name] = dict(summary, seconds=round(time.perf_counter() - start, 1))
        input_shape = list(split.train.get(METHODS[name].in_key).shape[1:])
        atomic_torch_save(dict(format=_GUIDE_FORMAT, method=name, input_shape=input_shape, model=model,
                               summary=json.loads(json.dumps(report[name])), state_dict=net.state_dict()), path)
    return predictors, report


_GUIDE_FORMAT = "action_search.guide/1"  # bump when training changes, so older cached guides are not used


def guide_cache_path(name: str, seed: int, settings: dict, split: Any) -> Path:
    """Where :func:`train_predictors` caches guide ``name`` of ``seed``: a digest of the method, seed,
    ``settings`` (the ``train`` block, model sizes included) and every tensor of ``split.train`` and
    ``split.val_seen``, so any change to the data or the settings trains a new guide.

    Hashing the episodes (tens of MB) takes a fraction of a second; a key built from the dataset's
    name alone would miss a dataset rebuilt with the same name.
    """
    return _guide_path(name, seed, settings, _episodes_digest(split))


def _episodes_digest(split: Any) -> str:
    """A sha256 of every tensor of ``split.train`` and ``split.val_seen`` (keys, shapes, dtypes, bytes)."""
    digest = hashlib.sha256()
    for part in (split.train, split.val_seen):
        for key in sorted(part.keys(include_nested=True, leaves_only=True), key=str):
            tensor = part.get(key).detach().contiguous()
            digest.update(f"{key}:{tuple(tensor.shape)}:{tensor.dtype}".encode())
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def _guide_path(name: str, seed: int, settings: dict, episodes: str) -> Path:
    """:func:`guide_cache_path` from the episodes' digest."""
    digest = hashlib.sha256(json.dumps(dict(format=_GUIDE_FORMAT, method=name, seed=int(seed), settings=settings,
                                            episodes=episodes), sort_keys=True, default=str).encode())
    return cache_home() / "guides" / f"{name}-seed{int(seed)}-{digest.hexdigest()[:20]}.pt"


def _load_cached_guide(path: Path, name: str) -> tuple[Any, dict] | None:
    """The guide and training summary cached at ``path``, or ``None`` (missing, or another format)."""
    if not path.is_file():
        return None
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if payload.get("format") != _GUIDE_FORMAT or payload.get("method") != name:
        return None
    return _predictor_from(payload, name), dict(payload["summary"])


def _predictor_from(payload: dict, name: str) -> Any:
    """Predictor ``name`` rebuilt from a saved payload (``input_shape``, ``model``, ``state_dict``), frozen."""
    net = build_predictor(METHODS[name], payload["input_shape"], payload["model"])
    net.load_state_dict(payload["state_dict"])
    return net.eval().requires_grad_(False)


def save_predictors(predictors: dict, shapes: dict, seed: int, cfg: DictConfig, run_dir: Path) -> None:
    """``<run>/predictors/seed<k>/<method>.pt``, reloadable with ``predictors_from=<run>``."""
    folder = run_dir / "predictors" / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    model = OmegaConf.to_container(cfg.train.model, resolve=True)
    for name, net in predictors.items():
        payload = dict(format=_PREDICTOR_FORMAT, method=name, input_shape=list(shapes[name]), model=model,
                       state_dict=net.state_dict())
        atomic_torch_save(payload, folder / f"{name}.pt")


def _load_saved(source: str, seed: int, name: str, what: str) -> dict:
    """The payload a run folder ``source`` saved for ``name`` on ``seed``, its format checked."""
    path = Path(source).expanduser() / "predictors" / f"seed{seed}" / f"{name}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"predictors_from={source}: no {path} (seed {seed}, method {name})")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if payload.get("format") != _PREDICTOR_FORMAT or payload.get("method") != name:
        raise ValueError(f"{path}: not an action_search {what} {name} (format {payload.get('format')!r})")
    return payload


def load_predictors(names: Sequence[str], seed: int, source: str) -> dict:
    """Predictors saved by :func:`save_predictors` in the run folder ``source``."""
    predictors = {}
    for name in names:
        predictors[name] = _predictor_from(_load_saved(source, seed, name, "predictor of"), name)
    return predictors


_Q_KEYS = dict(value="state_action_value", value_logits="state_action_value_logits")


def q_guide_dataset_config(cfg: DictConfig) -> DictConfig:
    """The Q-guide's rollouts: the main dataset's settings with ``q_guide.diversity`` (off-greedy episodes)."""
    dcfg = cfg.dataset.copy()
    diversity = cfg.q_guide.get("diversity")
    dcfg.diversity = None if diversity is None else OmegaConf.to_container(diversity, resolve=True)
    return dcfg


def q_guide_split(cfg: DictConfig, unseen_tasks: Sequence[int], *, offline: bool = True) -> Any:
    """The Q-guide's rollouts split as the main dataset's: the same unseen tasks held out (``unseen_tasks``),
    each seen task's episodes into train and val-seen by ``split.seed``. With ``q_guide.branches``,
    the seen tasks' branched rollouts (:func:`q_guide_branches`) join the training episodes."""
    td, _ = load_dataset(prepare_dataset(q_guide_dataset_config(cfg), offline=offline, cache_root=cache_home()))
    split = split_by_task(td, seed=int(cfg.split.seed), unseen_tasks=list(unseen_tasks),
                          train_fraction=float(cfg.split.train_fraction))
    if cfg.q_guide.get("branches") is None:
        return split
    branches = q_guide_branches(cfg)
    seen = ~torch.isin(branches.get("task_id").reshape(-1), torch.as_tensor(list(unseen_tasks)))
    branches = branches[seen]
    train_keys = set(split.train.keys(True, True))
    keys = [key for key in branches.keys(True, True) if key in train_keys]
    first = int(split.train.get("episode").max()) + 1
    branches.set("episode", branches.get("episode") + first)  # ids of their own, after the rollouts'
    return dataclasses.replace(split, train=torch.cat([split.train.select(*keys), branches.select(*keys)], 0))


def _branch_job(policy_config: dict, suite: str, specs: list, settings: dict) -> list:
    from envs.branches import BranchSettings, play_branches

    policy, _ = load_or_train_policy(BCConfig(**policy_config))
    return play_branches(policy, suite, specs, BranchSettings(**settings))


def q_guide_branches(cfg: DictConfig) -> Any:
    """Every task's branched rollouts (``q_guide.branches``, :mod:`envs.branches`) as a flat dataset,
    built once (over ``workers`` processes, a task per job) and cached beside the datasets, keyed by
    the settings and the policy's checkpoint."""
    from envs.branches import BRANCH_KEYS, BranchSettings

    settings = BranchSettings(**OmegaConf.to_container(cfg.q_guide.branches, resolve=True))
    _, metadata = load_dataset(prepare_dataset(cfg.dataset, offline=bool(cfg.offline), cache_root=cache_home()))
    suite = str(cfg.dataset.suite)
    bc = policy_config(cfg, metadata)  # each job loads the policy itself
    name = f"{suite}-{settings.name()}-by-{BCConfig(**bc).name()}-{metadata['policy_hash']}"
    path = cache_path("datasets", name)
    if not (path / "metadata.json").is_file():
        if bool(cfg.get("offline", False)):
            raise FileNotFoundError(f"q_guide.branches: no branched rollouts at {path} and offline=true")
        announce(f"building the Q-guide's branched rollouts {path.name} at {path}")
        tasks = list(suite_tasks(suite))
        jobs = [(bc, suite, settings.specs([task]), dataclasses.asdict(settings)) for task in tasks]
        played = [row for rows in run_jobs(_branch_job, jobs, int(cfg.get("workers", 1))) for row in rows]
        episodes = [TensorDict({**episode.to_dict(), "task_id": torch.full((episode.shape[0],), tasks.index(task))},
                               episode.batch_size) for task, episode, _ in played]
        save_dataset(build_dataset(episodes, labels=[label for *_, label in played]), path,
                     dict(branches=dataclasses.asdict(settings), keys=list(BRANCH_KEYS), tasks=tasks,
                          policy_hash=str(metadata["policy_hash"])))
    return load_dataset(path)[0]


def build_q_guide(policy_shapes: dict, cfg: DictConfig) -> RecurrentQGuide:
    """An untrained :class:`~torchrl_tdqc.modules.RecurrentQGuide` on ``q_guide.history``.

    ``policy_shapes``: ``history_shape`` (per-step shape of the history signal),
    ``action_shape`` (``[1, D]``: the token policy's ``("vla_action", "tokens")``; ``[A]``: the
    decoded env ``"action"``) and ``num_tokens`` (``None``: the continuous action, a
    ``Linear, ReLU`` encoder, so neighbouring bins are neighbours; else one embedding row per
    token and position, which knows nothing of the bins' order).
    """
    q = cfg.q_guide
    tokens = policy_shapes.get("num_tokens") is not None
    guide = RecurrentQGuide(
        history_shape=tuple(policy_shapes["history_shape"]), action_shape=tuple(policy_shapes["action_shape"]),
        num_tokens=int(policy_shapes["num_tokens"]) if tokens else None, hidden_size=int(q.hidden_size),
        action_embed_size=int(q.action_embed_size), head_hidden=int(q.get("head_hidden") or q.hidden_size),
    )
    # token ids: ("vla_action", "tokens") [1, D], the guide's default; continuous: the env's "action" [A]
    return guide.set_keys(history=str(q.history)) if tokens else guide.set_keys(history=str(q.history), action="action")


def train_q_guide(split: Any, seed: int, cfg: DictConfig, num_tokens: int) -> tuple[RecurrentQGuide, dict, dict]:
    """The Q-guide trained on ``split.train`` (off-greedy rollouts) with TDQC, SARSA through the taken
    action, early-stopped on the val-seen Brier of Q(h_t, a_t) at the taken actions.

    Returns ``(guide, shapes, report)``; ``shapes`` rebuilds it (:func:`build_q_guide`).
    """
    overrides = cfg.q_guide.get("train")
    settings = {**OmegaConf.to_container(cfg.train, resolve=True),
                **(OmegaConf.to_container(overrides, resolve=True) if overrides else {})}
    train = to_padded_episodes(split.train)
    val = to_padded_episodes(split.val_seen)
    continuous = str(cfg.q_guide.get("action", "tokens")) == "action"
    action_key = "action" if continuous else RecurrentQGuide.default_keys.action
    shapes = dict(history_shape=list(train.get(str(cfg.q_guide.history)).shape[2:]),
                  action_shape=list(train.get(action_key).shape[2:]), num_tokens=None if continuous else num_tokens)
    torch.manual_seed(seed)
    start = time.perf_counter()
    guide = build_q_guide(shapes, cfg)
    loss = TDQCLoss(guide, class_weights=settings.get("class_weights") or None)
    loss.set_keys(**_Q_KEYS)
    with warnings.catch_warnings():
        # fit_predictor probes the loss's target parameters before attaching its updater
        warnings.filterwarnings("ignore", message="No target network updater")
        result = fit_predictor(
            guide, loss, train, val, epochs=int(settings["epochs"]), lr=float(settings["lr"]),
            weight_decay=float(settings["weight_decay"]), batch_size=int(settings["batch_episodes"]),
            patience=int(settings["patience"]), min_epochs=int(settings.get("min_epochs") or 0),
            target_update_interval=int(settings["target_update_interval"]), max_grad_norm=settings.get("grad_clip"),
            seed=int(seed),
            # the Brier of Q(h_t, a_t) at the actions the rollouts took, against the episode's label
            val_score=lambda net, padded: stepwise_brier(predict_padded(net, padded, out_key=_Q_KEYS["value"]), padded),
        )
    guide.eval().requires_grad_(False)
    report = dict(best_epoch=int(result.best_epoch), epochs_run=len(result.history), best_val=float(result.best_val),
                  selected_by="val_seen stepwise Brier of Q(h_t, a_t)", train_episodes=int(train.batch_size[0]),
                  seconds=round(time.perf_counter() - start, 1))
    return guide, shapes, report


def save_q_guide(guide: RecurrentQGuide, shapes: dict, seed: int, cfg: DictConfig, run_dir: Path) -> None:
    """``<run>/predictors/seed<k>/Q-TDQC.pt``, reloadable with ``predictors_from=<run>``."""
    folder = run_dir / "predictors" / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    payload = dict(format=_PREDICTOR_FORMAT, method=Q_GUIDE, shapes=shapes,
                   q_guide=OmegaConf.to_container(cfg.q_guide, resolve=True), state_dict=guide.state_dict())
    atomic_torch_save(payload, folder / f"{Q_GUIDE}.pt")


def load_q_guide(seed: int, source: str) -> RecurrentQGuide:
    """The Q-guide saved by :func:`save_q_guide` in the run folder ``source``."""
    payload = _load_saved(source, seed, Q_GUIDE, "guide of")
    guide = build_q_guide(payload["shapes"], OmegaConf.create(dict(q_guide=payload["q_guide"])))
    guide.load_state_dict(payload["state_dict"])
    return guide.eval().requires_grad_(False)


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


def make_actor(method: SearchMethod, policy, predictors, env, generator, cfg: DictConfig,
               cache: LookaheadCache | None = None):
    search = cfg.search
    if method.kind == "greedy":
        return SamplingTokenPolicy(policy=policy)
    if method.kind == "sample":
        return SamplingTokenPolicy(policy=policy, temperature=float(search.temperature), generator=generator)
    until = search.get("search_until_step")
    every = int(search.get("search_every", 1))
    if method.kind == "q":
        # a simulator-free search costs no simulator steps, so it may search more often (q_guide.search_*)
        q = cfg.get("q_guide") or {}
        every = every if q.get("search_every") is None else int(q["search_every"])
        until = until if q.get("search_until_step", "search") == "search" else q["search_until_step"]
    depth = int(search.get("depth", 1)) if method.depth is None else method.depth
    # the Q-guide has no simulator to reach: no lookahead is built, so none can be called
    lookahead = None if method.kind == "q" else MetaWorldLookahead(env, policy=policy, depth=depth, cache=cache)
    common = dict(
        policy=policy, lookahead=lookahead,
        num_candidates=int(search.num_candidates), temperature=float(search.temperature),
        include_greedy=bool(search.include_greedy), dedupe=bool(search.get("dedupe", False)),
        margin=float(search.get("margin", 0.0)), search_until_step=None if until is None else int(until),
        search_every=every, generator=generator,
    )
    if method.kind == "entropy":
        return ValueGuidedPolicy(selection="entropy", **common)
    if method.kind == "lookahead":
        return ValueGuidedPolicy(predictor=constant_guide(), **common)
    if method.kind == "q":
        return ValueGuidedPolicy(selection="q", q_guide=predictors[Q_GUIDE], threshold=method.threshold, **common)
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
    # the methods' exact lookaheads from states they share, simulated once (search.reuse_lookahead)
    cache = LookaheadCache() if cfg.search.get("reuse_lookahead", False) else None
    try:
        for method in methods:
            # The same candidate stream for every method (common random numbers), restarted at each
            # episode: at a state two guided methods both reach, they choose among the same
            # candidates, so the paired comparison sees the guides' difference (and the cache serves
            # the second one's lookaheads); adding a method changes no other's numbers.
            stream = (seed * 1_000_003 + suite_tasks(suite).index(task)) * 1_009
            generator = torch.Generator()
            actor = make_actor(method, policy, predictors, env, generator, cfg, cache)
            for i, v in enumerate(variations):
                generator.manual_seed(stream + i)
                tick = time.perf_counter()
                rollout = env.rollout(int(cfg.max_steps), actor, break_when_any_done=True)
                seconds = time.perf_counter() - tick
                assert int(rollout["episode_index"][0]) == i and int(rollout["step_count"][0]) == 0
                rows.append(
                    dict(
                        seed=seed, method=method.name, task=task, episode=i, variation_seed=v,
                        success=float(rollout["next", "success"].max() > 0),
                        length=int(rollout.batch_size[0]),
                        extra_sim_steps=int(rollout["extra_sim_steps"].sum()),
                        searched_steps=int(rollout["searched"].sum()),
                        deviated_steps=deviated_steps(rollout, policy),
                        # the episode's wall clock: the actor's decisions, their lookaheads and the env's own steps
                        seconds=round(seconds, 4),
                    )
                )
    finally:
        env.close()
    return rows


def _call(job: tuple) -> Any:
    fn, args = job
    torch.set_num_threads(1)  # as the parent: the same rounding, whichever process trains or plays
    return fn(*args)


def run_jobs(fn, jobs: Sequence[tuple], workers: int) -> Iterator:
    """``fn(*job)`` for each job, yielded in the jobs' order as soon as it and those before it are done.

    The jobs run on the experiment layer's :class:`~torchrl_tdqc.experiment.launchers.LocalLauncher`:
    in this process with ``workers=1``, else over ``workers`` spawned processes (the same numbers:
    every job is seeded on its own and runs on one thread).
    """
    jobs = list(jobs)
    launcher = LocalLauncher(num_workers=max(1, min(int(workers), len(jobs))), progress=False)
    try:
        done: dict[int, Any] = {}
        following = 0
        for index, result in launcher.imap_unordered(_call, [(fn, job) for job in jobs]):
            done[index] = result
            while following in done:
                yield done.pop(following)
                following += 1
    finally:
        launcher.close()


def seed_predictors(
    names: Sequence[str], seed: int, cfg: DictConfig, split: Any = None, q_guide: bool = False, num_tokens: int = 0,
) -> tuple[dict, Any]:
    """One seed's guides: loaded from ``predictors_from``, or trained (on ``split``, loaded from the cache if None).

    With ``q_guide``, also the seed's Q-guide (under :data:`Q_GUIDE`), trained on the off-greedy
    rollouts' split (:func:`q_guide_split`, same unseen tasks); its report holds ``"shapes"``.
    """
    if cfg.predictors_from is not None:
        nets = load_predictors(names, seed, str(cfg.predictors_from))
        if q_guide:
            nets[Q_GUIDE] = load_q_guide(seed, str(cfg.predictors_from))
        return nets, "loaded"
    if split is None:
        td, _ = load_dataset(prepare_dataset(cfg.dataset, offline=True, cache_root=cache_home()))
        split = split_by_task(td, seed=int(cfg.split.seed), unseen_fraction=float(cfg.split.unseen_fraction),
                              train_fraction=float(cfg.split.train_fraction))
    nets, report = train_predictors(names, split, seed, cfg)
    if q_guide:
        guide, shapes, q_report = train_q_guide(q_guide_split(cfg, split.unseen_tasks), seed, cfg, num_tokens)
        nets[Q_GUIDE] = guide
        report[Q_GUIDE] = dict(q_report, shapes=shapes)
    return nets, report


