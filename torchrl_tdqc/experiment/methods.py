"""The paper's methods, by name: which signal each reads, which predictor, which loss.

Every row of the paper's Tables 1-2 (and the RNN-TDQC ablations) is one :class:`MethodSpec`
in :data:`METHODS`. A trainer asks for methods by their registry name (CLI-friendly:
``"RNN-TDQC"``, ``"max_prob"``) or by the paper's display name (``"Max prob."``);
:func:`resolve_methods` accepts both and rejects anything else before any work is done.

Families:

- ``"constant"``: outputs the seen-train success rate everywhere (the dotted line of the
  paper's Brier figure);
- ``"static"``: one of the five token-probability scores, mapped to P(success) by
  :class:`~torchrl_tdqc.modules.StaticSuccessScorer` (isotonic map fitted on training steps);
- ``"reference"``: yardsticks, not monitors (:mod:`torchrl_tdqc.experiment.reference`): the first-step
  reference, a per-task scikit-learn classifier on step 0's inputs (how much within-task signal
  there is), its pooled form, one classifier across the seen tasks (how much of it carries over
  to a task without labels), and the task-rate reference, a line across the seen tasks from the early token
  entropy to the task's rate (how well an unseen task's level can be guessed);
- ``"learned"``: a predictor trained on the training episodes, with a loss described by
  ``estimator`` (``"td0"``: TDQC, ``"td1"``: Monte-Carlo, the BCE baselines,
  ``"td_lambda"``), ``loss_function`` and ``num_bins`` (categorical TD), or
  ``loss="safe_cumulative"`` (SAFE-MLP, whose score is not a probability: ROC-AUC only).

A method is an object: :class:`Method` is what the protocol reads of one (its name, where its
rows sit, the dataset keys it reads) and its one entry point, :meth:`Method.fit`, which fits it
on a split's training episodes and returns a scorer (padded episodes to per-step P(success) and a
failure score). :class:`MethodSpec` is the data of the built-in methods; its :meth:`~MethodSpec.fit`
runs its family's fit and then its post-steps (:class:`LevelAnchor`). A method defined anywhere
else (a subclass of :class:`Method` in a user's own file) runs through
:func:`~torchrl_tdqc.experiment.protocol.run_protocol` and the report the same way: jobs carry the method
object, not its name.

A spec owns everything a protocol needs to know about its method: the dataset key it reads
(:attr:`MethodSpec.signal_key`), how its network and loss are built (:func:`build_predictor`,
:func:`build_loss`) and the validation metric that selects its hyperparameters and early-stops
it (:func:`selection_metric`). Nothing here knows a simulator: any dataset with the trajectory
contract's keys and the method's signal can be used.
"""
from __future__ import annotations

import pickle
import sys
import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterable, Literal, Mapping, Protocol, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from torchrl_tdqc.experiment.evaluation import SelectionScore, cumulative_score, split_arrays
from torchrl_tdqc.metrics.indexing import time_indices
from torchrl_tdqc.metrics.selection import SELECTION_METRICS, Metric, resolve_metric
from torchrl_tdqc.modules import (
    JoinedInputs,
    MLPSuccessPredictor,
    RecurrentSuccessPredictor,
    RunningSummaries,
    action_statistics,
    join_signals,
    running_summaries,
    start_head_at,
)
from torchrl_tdqc.modules.joined import check_scales
from torchrl_tdqc.modules.static import static_signal
from torchrl_tdqc.objectives import SafeCumulativeLoss, TDQCLoss
from torchrl_tdqc.experiment.reference import (
    fit_first_step_reference,
    fit_pooled_first_step_reference,
    fit_task_rate_reference,
    reference_folds,
)
from torchrl_tdqc.task_level import (
    cross_fitted_task_levels,
    online_task_levels,
    shift_to_task_levels,
    task_level_shifts,
)
from torchrl_tdqc.training import fit_predictor, predict_padded

__all__ = [
    "Method",
    "Scores",
    "Scorer",
    "FitContext",
    "LevelAnchor",
    "LEVEL_GUESS_KEY",
    "check_methods",
    "register_methods",
    "task_onehot",
    "MethodSpec",
    "DerivedInputSpec",
    "JoinedInputsSpec",
    "join_inputs",
    "SummaryInputsSpec",
    "DISAGREEMENT_INPUT_KEY",
    "DISAGREEMENT_TIME_INPUT_KEY",
    "TOKENS_TIME_INPUT_KEY",
    "SUMMARY_INPUT_KEY",
    "STEP_BUDGET",
    "METHODS",
    "REFERENCE_GROUP",
    "TASK_RATE_GROUP",
    "POOLED_REFERENCE_GROUP",
    "MAIN_METHODS",
    "ABLATION_METHODS",
    "SELECTION_METRICS",
    "resolve_methods",
    "paired_methods",
    "selection_metric",
    "build_predictor",
    "build_loss",
    "fit_learned",
]


#: The dataset key the level anchor's guess for a task without training episodes reads (the
#: task-rate reference's line, :func:`~torchrl_tdqc.experiment.reference.fit_task_rate_reference`).
LEVEL_GUESS_KEY = "token_entropy"


@dataclass
class Scores:
    """A fitted method's outputs on one split's ``[B, T]`` padded episodes.

    Attributes:
        success_prob: ``[B, T]`` per-step P(success), or ``None`` for a method without a
            probability (``has_brier=False``: no Brier, no ECE).
        failure_score: ``[B, T]`` per-step failure score, higher = more likely to fail (the
            ROC-AUCs and the conformal band read it).
    """

    success_prob: np.ndarray | None
    failure_score: np.ndarray


class Scorer(Protocol):
    """What :meth:`Method.fit` returns: ``scorer(padded, other_suite=False) -> Scores``.

    ``padded`` holds ``[B, T]`` episodes with the trajectory contract's keys, ``"mask"`` and the
    method's :attr:`Method.signal_keys`; ``other_suite`` is true for another suite's episodes, whose
    task ids name tasks the method never saw. A plain function does; an optional ``summary``
    attribute (a dict) is recorded as the job's ``training`` entry.
    """

    def __call__(self, padded: TensorDictBase, *, other_suite: bool = False) -> Scores: ...


@dataclass
class FitContext:
    """What a job gives :meth:`Method.fit` besides the training episodes.

    Attributes:
        seed: the split seed (seeds the references' folds and the level anchor's cross-fitting).
        network_seed: the torch seed of the job (:func:`~torchrl_tdqc.experiment.jobs.job_seed`), already set.
        hparams: the method's frozen (or grid point's) hyperparameters; empty for untrained methods.
        settings: the protocol's ``train`` settings (epochs, batch size, ``model`` sizes, class weights...).
        evaluation: the protocol's ``evaluation`` settings (``reference_folds``, ...).
        val: ``[B, T]`` val-seen episodes (early stopping, never fitted on); ``val_arrays`` their
            :func:`~torchrl_tdqc.experiment.evaluation.split_arrays`.
        num_tasks: the width of the task one-hot a learned method appends to its input (0: none).
        seen_rates: ``{task id: training success rate}`` of the seen tasks.
        min_length: each task's minimum length when the conventions read it from the whole dataset.
        time_index: the evaluation conventions' time index (``"stop"`` steps are read through it).
        progress: show an epoch bar; ``desc`` its title.
    """

    seed: int
    network_seed: int
    hparams: dict[str, Any]
    settings: dict[str, Any]
    evaluation: dict[str, Any]
    val: TensorDictBase
    val_arrays: dict[str, np.ndarray]
    num_tasks: int = 0
    seen_rates: dict[int, float] = field(default_factory=dict)
    min_length: dict[int, int] | None = None
    time_index: str = "stop"
    progress: bool = False
    desc: str = ""


class Method:
    """A method the protocol evaluates: its rows' names and place, the keys it reads, and :meth:`fit`.

    Subclass it in any file and pass an instance to :func:`~torchrl_tdqc.experiment.protocol.run_protocol`
    (and the same objects to :func:`~torchrl_tdqc.experiment.report.build_report` and
    :func:`~torchrl_tdqc.experiment.figures.draw_figures`). A job carries the object to a worker, so with a
    process pool or Ray it must pickle: a module-level class whose attributes are data, not lambdas.
    :class:`MethodSpec` is the built-in methods' subclass.

    Attributes:
        name: the method's key in ``results.json``, the hyperparameters and the tables.
        display: its name in tables and figures.
        group: the table section it sits in.
        family: its role in the figures: ``"constant"`` is drawn as the baseline line, ``"learned"``
            as a curve; anything else (``"custom"``) only in the tables.
        signal_keys: the dataset keys it reads besides the trajectory contract's (loaded for it).
        trained: whether the tuning grid applies (its points reach :meth:`fit` as ``context.hparams``).
        has_brier: whether ``Scores.success_prob`` is a probability (a Brier entry).
        select_by: the validation metric that picks its hyperparameters (:func:`selection_metric`).
        twin, hparams_from, network_from: by name, the method it is paired with in the paired test,
            whose tuned hyperparameters it reuses, whose job seed it takes.
        relative_cost: a job's cost relative to an MLP job's (a pool starts the costliest first).
        ablation: an ablation of another method (left out of the detection figure, which would crowd).

    Examples:
        >>> class Half(Method):
        ...     name, display, group = "half", "One half everywhere", "Mine"
        ...     def fit(self, train, context):
        ...         return lambda padded, other_suite=False: Scores(
        ...             np.full(tuple(padded.batch_size), 0.5), np.full(tuple(padded.batch_size), 0.5))
        >>> check_methods([Half()], in_process=True)
        >>> from tensordict import TensorDict
        >>> Half().fit(None, None)(TensorDict(batch_size=[2, 3])).success_prob.shape
        (2, 3)
    """

    name: str
    display: str
    group: str
    family: str = "custom"
    signal_keys: tuple[str, ...] = ()
    trained: bool = False
    has_brier: bool = True
    select_by: str = "brier"
    twin: str | None = None
    hparams_from: str | None = None
    network_from: str | None = None
    relative_cost: float = 0.1
    ablation: bool = False

    def fit(self, train: TensorDictBase, context: FitContext) -> Scorer:
        """Fits the method on ``[B, T]`` training episodes (``train``: the seen tasks' training
        split with the contract's keys, ``"mask"`` and :attr:`signal_keys`); returns its scorer."""
        raise NotImplementedError(f"method {getattr(self, 'name', type(self).__name__)!r}: {type(self).__name__} "
                                  "defines no fit(train, context)")


def check_methods(methods: Sequence[Method], *, in_process: bool) -> None:
    """Checks ``methods`` before any job runs: :class:`Method` objects with a name, display and group
    (strings), distinct names, and (``in_process=False``: a process pool or Ray) picklable.

    Raises:
        ValueError: naming the method and what it lacks.
    """
    seen: set[str] = set()
    for i, method in enumerate(methods):
        if not isinstance(method, Method):
            raise ValueError(f"methods[{i}]: {method!r} is a {type(method).__name__}, not a "
                             "torchrl_tdqc.experiment.methods.Method (resolve names with resolve_methods)")
        for attr in ("name", "display", "group"):
            if not isinstance(getattr(method, attr, None), str):
                raise ValueError(f"methods[{i}] ({type(method).__name__}): {attr}={getattr(method, attr, None)!r}; "
                                 "expected a string")
        if method.name in seen:
            raise ValueError(f"methods: {method.name!r} is listed twice")
        seen.add(method.name)
        if not in_process:
            try:
                pickle.dumps(method)
            except Exception as err:  # pickling raises PicklingError, AttributeError or TypeError
                raise ValueError(f"method {method.name!r}: it does not pickle ({type(err).__name__}: {err}), and the "
                                 "launcher sends each job to a worker process; define it as a module-level class "
                                 "whose attributes are data (no lambdas or local functions), or run in process "
                                 "(launcher=None)") from err


def task_onehot(padded: TensorDictBase, in_key: str, num_tasks: int, *, other_suite: bool = False) -> TensorDictBase:
    """``padded`` (a shallow copy) with ``in_key`` flattened and the task one-hot appended.

    The task a monitor is asked about is known at deployment, and the learned predictors otherwise
    share one model across tasks. Another suite's ids mean other tasks: its episodes get an all-zero
    one-hot. ``num_tasks=0``: ``padded`` itself.
    """
    if not num_tasks:
        return padded
    x = padded.get(in_key)
    onehot = torch.nn.functional.one_hot(padded.get("task_id").clamp(0, num_tasks - 1), num_tasks).to(x.dtype)
    if other_suite:
        onehot = torch.zeros_like(onehot)
    padded = padded.clone(False)
    padded.set(in_key, torch.cat([x.flatten(2), onehot], dim=-1))
    return padded


class _FitScorer:
    """A scorer from a function, with the fit's ``summary``."""

    def __init__(self, score: Callable[..., Scores], summary: dict[str, Any]) -> None:
        self.score, self.summary = score, summary

    def __call__(self, padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        return self.score(padded, other_suite=other_suite)


@dataclass(frozen=True)
class LevelAnchor:
    """A post-step: moves a probability scorer's outputs to each evaluated task's level.

    The level is a seen task's training rate, for any other task the task-rate reference's guess
    (fitted on the training episodes, read from the evaluated episodes' :data:`LEVEL_GUESS_KEY`,
    never their labels). With ``online_std`` that level is the prior centre of a level learned
    online: each episode's probability is moved by the offset fitted to the outcomes of its task's
    episodes before it in the split's order (never its own; ``slope_std``: a slope per task too,
    :func:`~torchrl_tdqc.task_level.online_task_levels`), or with ``folds`` on the task's other folds
    (:func:`~torchrl_tdqc.task_level.cross_fitted_task_levels`, shuffled with the split seed). The
    failure score stays at the anchored level: an offset that moves from episode to episode would
    rank a task's episodes by when they were played, not by how they go. Another suite's task ids
    name other tasks: every task of its episodes gets the guess, and its own minimum lengths.

    Examples:
        >>> METHODS["RNN-TDQC-online-slope"].post_steps
        (LevelAnchor(online_std=1.0, slope_std=1.0, folds=None),)
    """

    online_std: float | None = None
    slope_std: float | None = None
    folds: int | None = None

    def wrap(self, scorer: Scorer, train: TensorDictBase, context: FitContext) -> Scorer:
        """``scorer`` (a probability's) with its outputs moved to each task's level."""
        if LEVEL_GUESS_KEY not in train.keys():
            raise ValueError(f"{context.desc}: LevelAnchor reads {LEVEL_GUESS_KEY!r}, which the training episodes "
                             f"lack; add it to the method's signal_keys")
        return _AnchoredScorer(self, scorer, fit_task_rate_reference(LEVEL_GUESS_KEY, train), context)

    def anchor(self, raw: np.ndarray, padded: TensorDictBase, guess: Callable[..., np.ndarray], context: FitContext,
               *, other_suite: bool) -> Scores:
        """The anchored (and online-learned) :class:`Scores` of ``raw`` ``[B, T]`` P(success) on ``padded``."""
        arrays = split_arrays(padded)
        tasks = arrays["task_id"]
        other = guess(padded, other_suite=other_suite)[:, 0]
        known = {} if other_suite else context.seen_rates
        levels = {int(k): known.get(int(k), float(other[tasks == k][0])) for k in np.unique(tasks)}
        read = time_indices(arrays["mask"].sum(1), tasks, "stop", None if other_suite else context.min_length,
                            "level anchor: ", context.time_index)
        anchored = shift_to_task_levels(raw, tasks, read, levels)
        prob = anchored
        if self.online_std is not None:
            centres = task_level_shifts(raw, tasks, read, levels)
            if self.folds is not None:
                prob = cross_fitted_task_levels(raw, tasks, read, arrays["success"], prior_std=self.online_std,
                                                prior_shift=centres, folds=self.folds, seed=context.seed,
                                                slope_std=self.slope_std)
            else:
                prob = online_task_levels(raw, tasks, read, arrays["success"], prior_std=self.online_std,
                                          prior_shift=centres, slope_std=self.slope_std)
        return Scores(prob, 1.0 - anchored)


class _AnchoredScorer:
    def __init__(self, anchor: LevelAnchor, inner: Scorer, guess: Callable[..., np.ndarray],
                 context: FitContext) -> None:
        self.anchor, self.inner, self.guess, self.context = anchor, inner, guess, context
        self.summary = getattr(inner, "summary", {})

    def __call__(self, padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        raw = self.inner(padded, other_suite=other_suite).success_prob
        return self.anchor.anchor(raw, padded, self.guess, self.context, other_suite=other_suite)


@dataclass(frozen=True)
class MethodSpec(Method):
    """One method of the paper's tables.

    Attributes:
        name: registry name (used in configs, file names and ``results.json``).
        display: the paper's name, used in tables and figures.
        family: ``"constant"``, ``"static"``, ``"reference"`` or ``"learned"``.
        group: the table section the method sits in.
        in_key: the per-step signal the method reads (``None`` for the constant predictor).
        predictor: ``"gru"``, ``"lstm"``, ``"mlp"`` or ``"linear"`` (a per-step logistic model, the
            MLP without hidden layers) for learned methods.
        static_kind: the static score (one of ``torchrl_tdqc.modules.STATIC_SCORES``).
        reference_model: the first-step reference's classifier (``"logistic"`` or ``"forest"``), or
            ``"task_rate"`` (the task-rate reference).
        reference_pooled: a first-step reference fitted once across the training tasks and applied
            to every task, instead of one classifier per task
            (:func:`~torchrl_tdqc.experiment.reference.fit_pooled_first_step_reference`).
        loss: ``"tdqc"`` (:class:`~torchrl_tdqc.objectives.TDQCLoss`) or ``"safe_cumulative"``.
        estimator: ``"td0"``, ``"td1"`` or ``"td_lambda"`` (TDQC loss only).
        loss_function: ``"l2"`` or ``"bce"`` (TDQC loss only).
        lmbda: the TD(lambda) trace parameter.
        num_bins: value bins of a categorical head (categorical TD).
        sigma_ratio: HL-Gauss ``sigma / bin width`` of a categorical head's targets.
        projection_layers: input projection blocks of a recurrent predictor.
        linear_head: a linear head instead of the MLP head (SAFE-LSTM).
        has_brier: whether the method outputs a probability (a Brier entry).
        twin: the BCE method it is paired with in the Wilcoxon test (TDQC methods).
        select_by: the validation metric hyperparameters and early stopping use
            (``"brier"``, lower is better; ``"roc_auc"``, higher is better).
        hparams_from: a method whose tuned hyperparameters this one reuses when both run
            (an ablation changes one thing: the RNN-TDQC ablations reuse RNN-TDQC's).
        network_from: a method whose job seed this one takes, so that with the same loss,
            hyperparameters and data it trains the same network to the last bit.
        level_anchor: after training, shift each evaluated task's logits so that its mean
            output at stop time is the task's level: a seen task's training rate, another
            task's guess by the task-rate reference (:func:`torchrl_tdqc.task_level.shift_to_task_levels`).
        online_level_std: with ``level_anchor``, learn each task's level online from there: every
            evaluated episode gets the :class:`~torchrl_tdqc.task_level.OnlineTaskLevel` offset
            fitted to the outcomes of the task's episodes played before it (the anchored level is
            the prior centre, this the prior's scale in logits); ``None``: the anchored level only.
            The failure score (the ROC-AUC, the conformal band) stays at the anchored level: a
            level that moves between episodes would rank a task's episodes by their order.
        online_slope_std: with ``online_level_std``, learn a slope per task too (the scale of the
            slope's prior, centred on 1; :class:`~torchrl_tdqc.task_level.OnlineTaskLevel`'s
            ``slope_std``): a reading too sharp or too timid for a new task is rescaled by its outcomes.
        level_folds: with ``online_level_std``, fit each task's level on its other folds' outcomes
            instead of the episodes played before (:func:`~torchrl_tdqc.task_level.cross_fitted_task_levels`,
            this many unstratified folds per task, shuffled with the split seed): the level a
            labelled calibration set of about ``0.8 n`` of the task's episodes gives. It reads the
            evaluated tasks' labels (never an episode's own), as the first-step reference does on
            unseen tasks: a measure of what the reading is worth, not a monitor.
    """

    name: str
    display: str
    # field(): a required field, not Method's class-level default "custom"
    family: Literal["constant", "static", "reference", "learned"] = field()
    group: str
    in_key: str | None = None
    predictor: Literal["gru", "lstm", "mlp", "linear"] | None = None
    static_kind: str | None = None
    reference_model: str | None = None
    reference_pooled: bool = False
    loss: Literal["tdqc", "safe_cumulative"] | None = None
    estimator: Literal["td0", "td1", "td_lambda"] | None = None
    loss_function: Literal["l2", "bce"] | None = None
    lmbda: float | None = None
    num_bins: int | None = None
    sigma_ratio: float = 0.75
    projection_layers: int = 2
    linear_head: bool = False
    has_brier: bool = True
    twin: str | None = None
    select_by: Literal["brier", "roc_auc"] = "brier"
    hparams_from: str | None = None
    network_from: str | None = None
    level_anchor: bool = False
    online_level_std: float | None = None
    online_slope_std: float | None = None
    level_folds: int | None = None

    def __post_init__(self) -> None:
        if self.family not in _FAMILY_FITS:
            raise ValueError(f"MethodSpec {self.name!r}: family={self.family!r}; expected one of {list(_FAMILY_FITS)} "
                             "(a method of another kind subclasses torchrl_tdqc.experiment.methods.Method)")
        if isinstance(self.projection_layers, bool) or not isinstance(self.projection_layers, int) or (
            self.projection_layers < 0
        ):
            raise ValueError(f"MethodSpec {self.name!r}: projection_layers={self.projection_layers!r}; "
                             "expected an int >= 0")
        if self.reference_pooled and (self.family != "reference" or self.reference_model == "task_rate"):
            raise ValueError(f"MethodSpec {self.name!r}: reference_pooled needs a first-step reference "
                             "(family 'reference' with a classifier as reference_model)")
        if self.online_level_std is not None and not self.level_anchor:
            raise ValueError(f"MethodSpec {self.name!r}: online_level_std needs level_anchor=True (its prior centre)")
        if self.online_slope_std is not None and self.online_level_std is None:
            raise ValueError(f"MethodSpec {self.name!r}: online_slope_std needs online_level_std (the offset's prior)")
        if self.level_folds is not None and (self.online_level_std is None or self.level_folds < 2):
            raise ValueError(f"MethodSpec {self.name!r}: level_folds={self.level_folds!r} needs online_level_std "
                             "(the fit's prior) and at least 2 folds")

    @property
    def trained(self) -> bool:
        """Whether the method is a network trained with a loss (the tuning grid applies to it)."""
        return self.family == "learned"

    @property
    def signal_key(self) -> str | None:
        """The dataset key the method reads (``None`` for the constant predictor).

        A static score reads the chosen tokens' probabilities (``*_prob`` scores) or the
        per-dimension token entropies (``*_entropy`` scores); every other method reads
        :attr:`in_key`.
        """
        if self.family == "static":
            return static_signal(self.static_kind)
        return self.in_key

    @property
    def signal_keys(self) -> tuple[str, ...]:
        """Every dataset key the method reads: :attr:`signal_key`, and for a level-anchored method
        the task-rate reference's ``"token_entropy"`` too."""
        keys = () if self.signal_key is None else (self.signal_key,)
        return keys + ((LEVEL_GUESS_KEY,) if self.level_anchor and LEVEL_GUESS_KEY not in keys else ())

    @property
    def input_recorded(self) -> bool:
        """Whether the network reads a recorded key (one an env or a dataset holds), not one derived
        from the recorded keys when a dataset is loaded (``envs/progress.py``'s methods): only the
        former can guide a search or watch an episode from what the env writes."""
        return self.in_key is None or self.in_key in self.signal_keys

    @property
    def ablation(self) -> bool:
        """Whether the method is one of the RNN-TDQC ablations (:data:`ABLATION_METHODS`)."""
        return self.group == _ABLATION

    @property
    def relative_cost(self) -> float:
        """A job's cost relative to an MLP job's, by predictor (untrained methods are the cheapest)."""
        return _RELATIVE_COST.get(self.predictor, 0.1)

    @property
    def post_steps(self) -> tuple[LevelAnchor, ...]:
        """What :meth:`fit` applies to the family's scorer, in order: the level anchor, if any."""
        if not self.level_anchor:
            return ()
        return (LevelAnchor(online_std=self.online_level_std, slope_std=self.online_slope_std,
                            folds=self.level_folds),)

    def fit(self, train: TensorDictBase, context: FitContext) -> Scorer:
        """The family's fit (:data:`_FAMILY_FITS`) on ``[B, T]`` training episodes, then :attr:`post_steps`."""
        scorer = _FAMILY_FITS[self.family](self, train, context)
        for step in self.post_steps:
            scorer = step.wrap(scorer, train, context)
        return scorer


def _check_sources(padded: TensorDictBase, source_keys: Sequence[str], out_key: str, where: str) -> None:
    """A ``KeyError`` naming the ``source_keys`` the episodes lack (and the keys they have)."""
    missing = [key for key in source_keys if key not in padded.keys()]
    if missing:
        raise KeyError(f"{where}: the episodes lack {missing} (needed for {out_key!r}); they have "
                       f"{sorted(map(str, padded.keys()))}")


def join_inputs(padded: TensorDictBase, source_keys: Sequence[str], out_key: str,
                scales: Sequence[float] | None = None) -> TensorDictBase:
    """A shallow copy of ``[B, T]`` episodes with ``out_key`` ``[B, T, F]``: each of ``source_keys``
    flattened per step (times ``scales[i]`` if given) and concatenated in order (``F`` the sum of
    their per-step sizes).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"token_probs": torch.rand(2, 3, 4, 10), "token_disagreement": torch.rand(2, 3, 4)}, [2, 3])
        >>> join_inputs(td, ("token_probs", "token_disagreement"), "joined")["joined"].shape
        torch.Size([2, 3, 44])

    Raises:
        KeyError: a source key the episodes lack (named, with the keys they have).
    """
    _check_sources(padded, source_keys, out_key, "join_inputs")
    parts = [padded.get(key) for key in source_keys]
    out = padded.copy()
    out.set(out_key, join_signals(parts, [part.dim() - 2 for part in parts], scales))
    return out


class _DerivedScorer:
    """The inner scorer on episodes given the derived input first."""

    def __init__(self, inner: Scorer, derive: Callable[[TensorDictBase], TensorDictBase]) -> None:
        self.inner, self.derive = inner, derive
        self.summary = getattr(inner, "summary", {})

    def __call__(self, padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        return self.inner(self.derive(padded), other_suite=other_suite)


@dataclass(frozen=True)
class DerivedInputSpec(MethodSpec):
    """A learned method whose network reads :attr:`in_key` derived from recorded keys when the episodes
    are loaded (training, val-seen and every scored split alike): a subclass names the recorded keys
    (:attr:`source_keys`) and adds :attr:`in_key` to a copy of ``[B, T]`` episodes (:meth:`derive`).
    Such a method's :attr:`input_recorded` is false: an env does not write its input."""

    @property
    def source_keys(self) -> tuple[str, ...]:
        """The recorded keys :meth:`derive` reads."""
        raise NotImplementedError(f"{type(self).__name__}.source_keys: a DerivedInputSpec subclass names them")

    @property
    def signal_keys(self) -> tuple[str, ...]:
        keys = tuple(self.source_keys)
        return keys + ((LEVEL_GUESS_KEY,) if self.level_anchor and LEVEL_GUESS_KEY not in keys else ())

    def derive(self, padded: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(f"{type(self).__name__}.derive: a DerivedInputSpec subclass adds its in_key here")

    def fit(self, train: TensorDictBase, context: FitContext) -> Scorer:
        inner = super().fit(self.derive(train), replace(context, val=self.derive(context.val)))
        return _DerivedScorer(inner, self.derive)


@dataclass(frozen=True)
class JoinedInputsSpec(DerivedInputSpec):
    """A learned method whose network reads several recorded per-step keys side by side.

    :attr:`in_key` is :func:`join_inputs` of :attr:`source_keys`, so the method's
    :attr:`signal_keys` are the sources. The sources are per-step outputs of the policy, not of the
    env, so an env transform cannot join them; online,
    :class:`~torchrl_tdqc.modules.JoinedInputs` after the policy (:meth:`online_inputs`) gives the
    network the same input.
    """

    source_keys: tuple[str, ...] = ()  # a field here: it shadows DerivedInputSpec's property
    #: one factor per source (``None``: all 1), so that a step count enters as a fraction of the budget
    source_scales: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.source_keys) < 2 or self.in_key in self.source_keys:
            raise ValueError(f"JoinedInputsSpec {self.name!r}: source_keys={self.source_keys!r}; expected at least "
                             f"two recorded keys, none of them the derived in_key {self.in_key!r}")
        check_scales(self.source_scales, len(self.source_keys), f"JoinedInputsSpec {self.name!r}")

    def derive(self, padded: TensorDictBase) -> TensorDictBase:
        return join_inputs(padded, self.source_keys, self.in_key, self.source_scales)

    def online_inputs(self, event_dims: Sequence[int]) -> JoinedInputs:
        """The module that writes :attr:`in_key` at each step from the policy's outputs (``event_dims``:
        each source's number of per-step dims, e.g. ``(2, 1)`` for ``"token_probs"`` and
        ``"token_disagreement"``; ``"step_count"``, as TorchRL's ``StepCounter`` writes it, ``[1]``: 1)."""
        return JoinedInputs(self.source_keys, event_dims, self.in_key, scales=self.source_scales)


@dataclass(frozen=True)
class SummaryInputsSpec(DerivedInputSpec):
    """A learned method whose network reads running summaries of the policy's per-step signals
    (:func:`~torchrl_tdqc.modules.running_summaries`: each signal's mean so far and over the last
    ``window`` steps, and the elapsed time), derived when the episodes are loaded.

    :attr:`source_keys` are per-step signals (each flattened per step) plus ``"action"`` (its mean
    absolute value and change, :func:`~torchrl_tdqc.modules.action_statistics`) and ``"step_count"``.
    Online, :class:`~torchrl_tdqc.modules.RunningSummaries` (:meth:`online_inputs`) writes the same
    summaries step by step; the standardisation is the trained network's, fitted on the training steps.
    """

    source_keys: tuple[str, ...] = ()  # a field here: it shadows DerivedInputSpec's property
    window: int = 10
    budget: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.signal_sources or "step_count" not in self.source_keys or self.in_key in self.source_keys:
            raise ValueError(f"SummaryInputsSpec {self.name!r}: source_keys={self.source_keys!r}; expected per-step "
                             f"signals, 'step_count' and optionally 'action', none of them the in_key {self.in_key!r}")

    @property
    def signal_sources(self) -> tuple[str, ...]:
        """The :attr:`source_keys` summarised as they are (all but ``"action"`` and ``"step_count"``)."""
        return tuple(k for k in self.source_keys if k not in ("action", "step_count"))

    def derive(self, padded: TensorDictBase) -> TensorDictBase:
        _check_sources(padded, self.source_keys, self.in_key, self.name)
        batch = padded.batch_size
        signals = [padded.get(k).reshape(*batch, -1) for k in self.signal_sources]
        if "action" in self.source_keys:
            signals.append(action_statistics(padded.get("action").reshape(*batch, -1)))
        out = padded.copy()
        out.set(self.in_key, running_summaries(signals, padded.get("step_count").reshape(batch), window=self.window,
                                               budget=self.budget))
        return out

    def online_inputs(self, sizes: Sequence[int], action_size: int | None = None) -> RunningSummaries:
        """The module that writes :attr:`in_key` at each step after the policy (``sizes``: each per-step
        signal's number of values, in :attr:`source_keys` order; ``action_size``: the action's, when
        ``"action"`` is a source). Its state needs the env's primer:
        ``EarlyStoppingMonitor(signals=...)`` includes it in its own ``make_tensordict_primer()``."""
        action = "action" in self.source_keys
        return RunningSummaries(self.signal_sources, sizes, self.in_key, action_key="action" if action else None,
                                action_size=action_size if action else None, window=self.window, budget=self.budget)

    def fit(self, train: TensorDictBase, context: FitContext) -> Scorer:
        """Fits on the summaries standardised by the training episodes' own mean and std per feature
        (a logistic model's gradient steps need inputs of one scale); every scored split gets the
        same standardisation."""
        derived = self.derive(train)
        steps = derived.get(self.in_key)[derived.get("mask")]
        standardise = _Standardised(self, steps.mean(0), steps.std(0).clamp_min(1e-6))
        inner = MethodSpec.fit(self, standardise.scale(derived), replace(context, val=standardise(context.val)))
        return _DerivedScorer(inner, standardise)


class _Standardised:
    """A :class:`SummaryInputsSpec`'s derived input, standardised by fixed per-feature statistics."""

    def __init__(self, spec: SummaryInputsSpec, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.spec, self.mean, self.std = spec, mean, std

    def __call__(self, padded: TensorDictBase) -> TensorDictBase:
        return self.scale(self.spec.derive(padded))

    def scale(self, derived: TensorDictBase) -> TensorDictBase:
        """``derived`` (episodes with the spec's input already derived) with that input standardised, in place."""
        derived.set(self.spec.in_key, (derived.get(self.spec.in_key) - self.mean) / self.std)
        return derived


# a GRU job costs about three MLP jobs, an LSTM one and a half (SAFE-LSTM is narrower)
_RELATIVE_COST = {"gru": 3.0, "lstm": 1.5, "mlp": 1.0, "linear": 1.0}


def _fit_constant(spec: MethodSpec, train: TensorDictBase, context: FitContext) -> Scorer:
    """The seen-train success rate everywhere."""
    rate = float(train.get("success")[:, 0].reshape(-1).float().mean())

    def score(padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        shape = tuple(padded.batch_size)
        return Scores(np.full(shape, rate), np.full(shape, 1.0 - rate))

    return _FitScorer(score, {"train_success_rate": rate})


def _fit_static(spec: MethodSpec, train: TensorDictBase, context: FitContext) -> Scorer:
    """A static score mapped to P(success) by an isotonic map fitted on the training steps."""
    from torchrl_tdqc.modules import StaticSuccessScorer

    scorer = StaticSuccessScorer(kind=spec.static_kind).fit(train)

    @torch.no_grad()
    def score(padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        out = scorer(padded.clone(False))
        # ROC-AUC and bands use the raw uncertainty (higher = more likely to fail, as in the
        # paper); the Brier uses the fitted monotone map to P(success).
        return Scores(out.get("state_value").squeeze(-1).double().numpy(),
                      out.get("uncertainty_score").double().numpy())

    return _FitScorer(score, {})


def _fit_reference(spec: MethodSpec, train: TensorDictBase, context: FitContext) -> Scorer:
    """A reference (:mod:`torchrl_tdqc.experiment.reference`): the first-step classifiers, one per task (a task
    without training episodes cross-validated on ``evaluation.reference_folds``) or one across the
    training tasks, or the task-rate line across tasks."""
    if spec.reference_model == "task_rate":
        predict = fit_task_rate_reference(spec.in_key, train)
        what = f"a line across the training tasks from their mean early {spec.in_key} to their rate"
    elif spec.reference_pooled:
        predict = fit_pooled_first_step_reference(spec.reference_model, spec.in_key, train, seed=context.seed)
        what = f"{spec.reference_model} on step-0 {spec.in_key}, one classifier across the training tasks"
    else:
        folds = reference_folds(context.evaluation.get("reference_folds"))
        predict = fit_first_step_reference(spec.reference_model, spec.in_key, train, seed=context.seed, folds=folds)
        what = f"{spec.reference_model} on step-0 {spec.in_key}, one classifier per task ({folds} folds)"

    def score(padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        prob = predict(padded, other_suite=other_suite)
        return Scores(prob, 1.0 - prob)

    return _FitScorer(score, {"reference": what})


def fit_learned(
    spec: MethodSpec,
    train: TensorDictBase,
    val: TensorDictBase,
    val_arrays: Mapping[str, np.ndarray],
    *,
    hparams: Mapping[str, Any],
    settings: Mapping[str, Any],
    seed: int,
    progress: bool = False,
    desc: str = "",
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Trains a learned method on ``[B, T]`` training episodes, early-stopped on val-seen.

    The loop is :func:`torchrl_tdqc.training.fit_predictor` (shuffled whole episodes, AdamW,
    hard target copy, best val-seen weights restored); the validation score is the method's
    selection metric (:func:`selection_metric`).

    Args:
        spec: the method.
        train, val: ``[B, T]`` padded episodes (training, val-seen).
        val_arrays: ``split_arrays(val)``.

    Keyword Args:
        hparams: the tuned hyperparameters (``lr``, or any ``settings`` key to override).
        settings: ``epochs``, ``patience``, ``min_epochs`` (optional, default 0), ``batch_episodes``, ``weight_decay``,
            ``target_update_interval``, ``class_weights``, ``grad_clip``, ``model`` sizes and
            ``select_by`` (``None``: the method's own metric; else one of
            :data:`~torchrl_tdqc.metrics.SELECTION_METRICS`).
        seed: seeds the episode shuffling.

    Returns:
        ``(predictor with the best val-seen weights, summary)``; the summary holds the
        per-epoch history (``train_loss``, ``val``: the selection metric, minimised),
        ``best_epoch`` (0: the untrained network was best) and ``epochs_run``.
    """
    cfg = {**settings, **hparams}
    metric = selection_metric(spec, cfg.get("select_by"))
    input_shape = train.get(spec.in_key).shape[2:]
    predictor = build_predictor(spec, input_shape, cfg["model"])
    if spec.num_bins is not None:
        # a categorical head started near uniform spends the budget drifting to the base rate
        # and stays one constant; started at the training success rate it learns (start_head_at)
        rate = float(train.get("success")[:, 0].float().mean())
        start_head_at(predictor, min(max(rate, 0.01), 0.99), sigma_ratio=spec.sigma_ratio)
    loss = build_loss(spec, predictor, class_weights=cfg.get("class_weights") or None)
    # the selection metric alone, from indices built once (every epoch scores val-seen once)
    score = SelectionScore(metric=metric, has_brier=spec.has_brier, arrays=val_arrays)
    bar = tqdm(total=int(cfg["epochs"]), desc=f"{desc}: epochs", leave=False, disable=not progress, file=sys.stderr)

    def on_epoch(record: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix(loss=f"{record['train_loss']:.4f}", val=f"{record['val']:.4f}")

    try:
        with warnings.catch_warnings():
            # fit_predictor probes the loss's target parameters before attaching its updater
            warnings.filterwarnings("ignore", message="No target network updater")
            result = fit_predictor(
                predictor, loss, train, val,
                epochs=int(cfg["epochs"]), lr=float(cfg["lr"]), weight_decay=float(cfg["weight_decay"]),
                batch_size=int(cfg["batch_episodes"]), patience=int(cfg["patience"]),
                min_epochs=int(cfg.get("min_epochs") or 0),
                target_update_interval=int(cfg["target_update_interval"]), max_grad_norm=cfg.get("grad_clip"),
                seed=int(seed), val_score=lambda net, padded: score(predict_padded(net, padded), padded),
                callback=on_epoch,
            )
    finally:
        bar.close()
    predictor.eval()
    # fit_predictor minimised the metric's loss; the summary keeps the metric's own value
    best = metric.from_loss(result.best_val)
    return predictor, {
        "history": result.history,
        "best_epoch": int(result.best_epoch),
        "epochs_run": len(result.history),
        "selected_by": f"val_seen {metric.key}",
        "best_val": float(best),
    }


def _fit_learned(spec: MethodSpec, train: TensorDictBase, context: FitContext) -> Scorer:
    """The network trained with its loss, early-stopped on val-seen (:func:`fit_learned`)."""
    predictor, summary = fit_learned(
        spec, task_onehot(train, spec.in_key, context.num_tasks), task_onehot(context.val, spec.in_key,
                                                                              context.num_tasks),
        context.val_arrays, hparams=context.hparams, settings=context.settings, seed=context.network_seed,
        progress=context.progress, desc=context.desc,
    )

    def score(padded: TensorDictBase, *, other_suite: bool = False) -> Scores:
        padded = task_onehot(padded, spec.in_key, context.num_tasks, other_suite=other_suite)
        value = predict_padded(predictor, padded)
        if spec.has_brier:
            prob = value.double().numpy()
            return Scores(prob, 1.0 - prob)
        return Scores(None, cumulative_score(value, padded).double().numpy())

    return _FitScorer(score, summary)


#: Each built-in family's fit: ``(spec, train, context) -> scorer``.
_FAMILY_FITS: dict[str, Callable[[MethodSpec, TensorDictBase, FitContext], Scorer]] = {
    "constant": _fit_constant,
    "static": _fit_static,
    "reference": _fit_reference,
    "learned": _fit_learned,
}


_STATIC = "Static Predictors"
#: The table group of the first-step references (never bold: they are yardsticks, not monitors).
REFERENCE_GROUP = "Reference (per task, first step only)"
#: The table group of the task-rate reference (never bold either).
TASK_RATE_GROUP = "Reference (task level, across seen tasks)"
#: The table group of the pooled first-step references (never bold either).
POOLED_REFERENCE_GROUP = "Reference (across seen tasks, first step only)"
_WHITE = "Learned Predictors (white box)"
_BLACK = "Learned predictors (black box)"
_ABLATION = "Ablations of RNN-TDQC (black box)"
_WHITE_LEVEL = "White-box TD predictors, level learned online"
_STATE = "Learned predictors (robot state, no policy internals)"


def _static(name: str, display: str) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="static", group=_STATIC, in_key="token_probs", static_kind=name)


def _reference(name: str, display: str, in_key: str, model: str, group: str = REFERENCE_GROUP) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="reference", group=group, in_key=in_key,
                      reference_model=model)


def _pooled_reference(name: str, display: str, in_key: str, model: str) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="reference", group=POOLED_REFERENCE_GROUP, in_key=in_key,
                      reference_model=model, reference_pooled=True)


def _safe_rnn(name: str, display: str, group: str = _WHITE, **kwargs) -> MethodSpec:
    # SAFE-LSTM: a linear projection, a 1-layer LSTM, a linear head (SAFE's own architecture).
    return MethodSpec(
        name=name, display=display, family="learned", group=group, in_key="features", predictor="lstm",
        loss="tdqc", projection_layers=1, linear_head=True, **kwargs,
    )


def _mlp(name: str, display: str, group: str = _WHITE, **kwargs) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="learned", group=group, in_key="features", predictor="mlp",
                      **kwargs)


def _black(name: str, display: str, group: str = _BLACK, **kwargs) -> MethodSpec:
    return MethodSpec(
        name=name, display=display, family="learned", group=group, in_key="token_probs", predictor="gru", loss="tdqc",
        **kwargs,
    )


#: The joined input of the disagreement methods: the top-k token probabilities and, per action
#: dimension, the ensemble members' disagreement (``"token_disagreement"``, written by an ensemble policy).
DISAGREEMENT_INPUT_KEY = "token_probs_disagreement"
_DISAGREEMENT = "Learned predictors (black box, an ensemble's disagreement)"


def _disagreement(name: str, display: str, **kwargs) -> JoinedInputsSpec:
    return JoinedInputsSpec(
        name=name, display=display, family="learned", group=_DISAGREEMENT, in_key=DISAGREEMENT_INPUT_KEY,
        source_keys=("token_probs", "token_disagreement"), predictor="gru", loss="tdqc", **kwargs,
    )


#: The step budget the elapsed-time input is a fraction of: MetaWorld's 500 steps (``max_path_length``),
#: the suites' ``max_steps``. A value is a function of the remaining time under a step limit, so a
#: predictor that reads the observations alone has to count the steps itself.
STEP_BUDGET = 500
#: The joined inputs of the elapsed-time methods: the disagreement methods' input plus ``step_count /
#: STEP_BUDGET``; and the top-k token probabilities plus the same (a single policy, no members).
DISAGREEMENT_TIME_INPUT_KEY = "token_probs_disagreement_time"
TOKENS_TIME_INPUT_KEY = "token_probs_time"
_TIME = "Learned predictors (black box, with the elapsed time)"


def _elapsed_time(name: str, display: str, *, members: bool, **kwargs) -> JoinedInputsSpec:
    sources = ("token_probs", "token_disagreement") if members else ("token_probs",)
    return JoinedInputsSpec(
        name=name, display=display, family="learned", group=_TIME,
        in_key=DISAGREEMENT_TIME_INPUT_KEY if members else TOKENS_TIME_INPUT_KEY,
        source_keys=sources + ("step_count",), source_scales=(1.0,) * len(sources) + (1.0 / STEP_BUDGET,),
        predictor="gru", loss="tdqc", **kwargs,
    )


#: The summary methods' input (:class:`SummaryInputsSpec`).
SUMMARY_INPUT_KEY = "token_summaries"
_SUMMARY = "Learned predictors (black box, running summaries)"


def _summary(name: str, display: str, *, members: bool, **kwargs) -> SummaryInputsSpec:
    signals = ("token_disagreement",) if members else ()
    return SummaryInputsSpec(
        name=name, display=display, family="learned", group=_SUMMARY, in_key=SUMMARY_INPUT_KEY,
        source_keys=signals + ("token_entropy", "chosen_token_probs", "action", "step_count"), predictor="linear",
        loss="tdqc", budget=STEP_BUDGET, **kwargs,
    )


def _state(name: str, display: str, **kwargs) -> MethodSpec:
    # RNN-TDQC's network on the robot's observed state (proprioception, object and goal positions)
    # instead of the policy's tokens: what a monitor can read without any access to the policy
    return MethodSpec(
        name=name, display=display, family="learned", group=_STATE, in_key="observation", predictor="gru",
        loss="tdqc", **kwargs,
    )


_ALL: tuple[MethodSpec, ...] = (
    MethodSpec(name="constant", display="Constant (seen-train rate)", family="constant", group="Baseline"),
    _static("max_prob", "Max prob."),
    _static("avg_prob", "Avg prob."),
    _static("running_avg_prob", "Running Avg prob."),
    _static("avg_entropy", "Avg entropy"),
    _static("running_avg_entropy", "Running Avg entropy"),
    _reference("first_step_logistic", "Step-0 features, logistic regression", "features", "logistic"),
    _reference("first_step_forest", "Step-0 observation, random forest", "observation", "forest"),
    # opt-in by name: the same per-task forest on the black-box monitor's inputs and on the white-box
    # ones, the yardsticks of what each kind of input holds of a task's outcomes at step 0
    _reference("first_step_forest_tokens", "Step-0 token probabilities, random forest", "token_probs", "forest"),
    _reference("first_step_forest_features", "Step-0 features, random forest", "features", "forest"),
    # opt-in too: the same forests fitted once across the seen tasks, which read no label of an unseen
    # task, so their unseen rows are what step 0 carries over to a task nobody labelled
    _pooled_reference("first_step_pooled_forest_tokens", "Step-0 token probabilities, one forest across seen tasks",
                      "token_probs", "forest"),
    _pooled_reference("first_step_pooled_forest_features", "Step-0 features, one forest across seen tasks",
                      "features", "forest"),
    # the mean token entropy over the first 10 steps: of {top-1 probability, entropy} x {step 0, first 10
    # steps}, the smallest level error leaving each of tuning seed 0's seen tasks out in turn (mt10_graded
    # train episodes; the Results page has the comparison)
    _reference("task_rate_entropy", "Task rate from early token entropy", "token_entropy", "task_rate",
               TASK_RATE_GROUP),
    _safe_rnn("SAFE-RNN", "SAFE-RNN", estimator="td1", loss_function="bce"),
    _safe_rnn("SAFE-RNN-TDQC", "SAFE-RNN-TDQC (Ours)", estimator="td0", loss_function="l2", twin="SAFE-RNN"),
    _mlp("SAFE-MLP", "SAFE-MLP", loss="safe_cumulative", has_brier=False, select_by="roc_auc"),
    _mlp("SAFE-MLP-BCE", "SAFE-MLP-BCE", loss="tdqc", estimator="td1", loss_function="bce"),
    _mlp("SAFE-MLP-TDQC", "SAFE-MLP-TDQC (Ours)", loss="tdqc", estimator="td0", loss_function="l2", twin="SAFE-MLP-BCE"),
    # opt-in by name: the white-box TD predictors' own networks with RNN-TDQC-online's level learner and prior
    # (1 logit: for both again the best of 0.5-8 by tuning seed 0's mean val-seen and unseen skill, mt10_graded)
    _safe_rnn("SAFE-RNN-TDQC-online", "SAFE-RNN-TDQC, level learned online from outcomes", _WHITE_LEVEL,
              estimator="td0", loss_function="l2", twin="SAFE-RNN", hparams_from="SAFE-RNN-TDQC",
              network_from="SAFE-RNN-TDQC", level_anchor=True, online_level_std=1.0),
    _mlp("SAFE-MLP-TDQC-online", "SAFE-MLP-TDQC, level learned online from outcomes", _WHITE_LEVEL, loss="tdqc",
         estimator="td0", loss_function="l2", twin="SAFE-MLP-BCE", hparams_from="SAFE-MLP-TDQC",
         network_from="SAFE-MLP-TDQC", level_anchor=True, online_level_std=1.0),
    _black("RNN-BCE", "RNN-BCE", estimator="td1", loss_function="bce"),
    # opt-in by name: the same pair on the observed state (the transfer study, experiment=state_inputs;
    # the pair on task progress derived from it lives in envs/progress.py)
    _state("RNN-BCE-state", "RNN-BCE on the robot state", estimator="td1", loss_function="bce"),
    _state("RNN-TDQC-state", "RNN-TDQC on the robot state (Ours)", estimator="td0", loss_function="l2",
           twin="RNN-BCE-state"),
    _black("RNN-TDQC", "RNN-TDQC (Ours)", estimator="td0", loss_function="l2", twin="RNN-BCE"),
    # opt-in by name: the same pair also reading how much an ensemble policy's members disagree, the
    # token signal that ranks a new task's episodes best (trainers/transfer_signals.py on mt50's bagged policy)
    _disagreement("RNN-BCE-disagreement", "RNN-BCE on tokens and members' disagreement", estimator="td1",
                  loss_function="bce"),
    _disagreement("RNN-TDQC-disagreement", "RNN-TDQC on tokens and members' disagreement (Ours)", estimator="td0",
                  loss_function="l2", twin="RNN-BCE-disagreement"),
    # opt-in by name: the same pairs also reading the elapsed time (step_count / STEP_BUDGET), so that the
    # value can depend on the time left before the step limit, as a value under a time limit does
    _elapsed_time("RNN-BCE-time", "RNN-BCE on tokens and elapsed time", members=False, estimator="td1",
                  loss_function="bce"),
    _elapsed_time("RNN-TDQC-time", "RNN-TDQC on tokens and elapsed time (Ours)", members=False, estimator="td0",
                  loss_function="l2", twin="RNN-BCE-time"),
    _elapsed_time("RNN-BCE-disagreement-time", "RNN-BCE on tokens, disagreement and elapsed time", members=True,
                  estimator="td1", loss_function="bce"),
    _elapsed_time("RNN-TDQC-disagreement-time", "RNN-TDQC on tokens, disagreement and elapsed time (Ours)",
                  members=True, estimator="td0", loss_function="l2", twin="RNN-BCE-disagreement-time"),
    # opt-in by name: a per-step logistic model on running summaries of the same signals (how sure the
    # policy is, how much it moves, how long it has run), which cannot learn which task it is on
    _summary("Linear-BCE-summary", "Linear BCE on running summaries", members=False, estimator="td1",
             loss_function="bce"),
    _summary("Linear-TDQC-summary", "Linear TDQC on running summaries (Ours)", members=False, estimator="td0",
             loss_function="l2", twin="Linear-BCE-summary"),
    _summary("Linear-BCE-summary-disagreement", "Linear BCE on running summaries with disagreement", members=True,
             estimator="td1", loss_function="bce"),
    _summary("Linear-TDQC-summary-disagreement", "Linear TDQC on running summaries with disagreement (Ours)",
             members=True, estimator="td0", loss_function="l2", twin="Linear-BCE-summary-disagreement"),
    # RNN-TDQC's own network (its job seed and hyperparameters), each task's level set by what is known
    # of it: the seen tasks' training rates, the task-rate reference's guess for the others
    _black("RNN-TDQC-anchored", "RNN-TDQC, level from the task-rate reference", _ABLATION, estimator="td0",
           loss_function="l2", twin="RNN-BCE", hparams_from="RNN-TDQC", network_from="RNN-TDQC", level_anchor=True),
    # the same, with each task's level then learned from the outcomes of its episodes played before,
    # as a monitor deployed on the task sees them; the prior's scale (1 logit, of 0.5-8) chosen on tuning
    # seed 0's mean val-seen and unseen skill over the task rate (mt10_graded)
    _black("RNN-TDQC-online", "RNN-TDQC, level learned online from outcomes", _ABLATION, estimator="td0",
           loss_function="l2", twin="RNN-BCE", hparams_from="RNN-TDQC", network_from="RNN-TDQC", level_anchor=True,
           online_level_std=1.0),
    # the same, with a slope per task learned too (its prior's scale, 1, of 0.3-3 chosen on tuning seed 0's
    # mean val-seen and unseen skill over the task rate, mt10_graded at 50 episodes per task)
    _black("RNN-TDQC-online-slope", "RNN-TDQC, level and slope learned online from outcomes", _ABLATION,
           estimator="td0", loss_function="l2", twin="RNN-BCE", hparams_from="RNN-TDQC", network_from="RNN-TDQC",
           level_anchor=True, online_level_std=1.0, online_slope_std=1.0),
    # the same prior, each task's level fitted on its other 4 folds' outcomes: what the reading is worth
    # with the level of ~40 labelled episodes of the task (a diagnostic: it reads the unseen tasks' labels)
    _black("RNN-TDQC-crossfit", "RNN-TDQC, level fitted on the task's other labelled episodes", _ABLATION,
           estimator="td0", loss_function="l2", twin="RNN-BCE", hparams_from="RNN-TDQC", network_from="RNN-TDQC",
           level_anchor=True, online_level_std=1.0, level_folds=5),
    _black("RNN-TDQC-lambda0.5", "RNN-TD(lambda=0.5)", _ABLATION, estimator="td_lambda", loss_function="l2",
           lmbda=0.5, twin="RNN-BCE", hparams_from="RNN-TDQC"),
    _black("RNN-TDQC-lambda0.8", "RNN-TD(lambda=0.8)", _ABLATION, estimator="td_lambda", loss_function="l2",
           lmbda=0.8, twin="RNN-BCE", hparams_from="RNN-TDQC"),
    # sigma = 2 bin widths (0.1 in probability), not the 0.75 of HL-Gauss's authors: at 0.75 the head's
    # output stayed one constant on mt10 at the default budget (tuning seed 0, val-seen)
    _black("RNN-TDQC-categorical", "RNN-TDQC categorical (HL-Gauss, 21 bins)", _ABLATION, estimator="td0",
           loss_function="l2", num_bins=21, sigma_ratio=2.0, twin="RNN-BCE", hparams_from="RNN-TDQC"),
)

#: Every method, by registry name, in table order.
METHODS: dict[str, MethodSpec] = {spec.name: spec for spec in _ALL}
#: The methods of the paper's Tables 1-2 (plus the constant predictor), in table order.
MAIN_METHODS: tuple[str, ...] = tuple(s.name for s in _ALL if not s.ablation)
#: The RNN-TDQC ablations (TD(lambda), categorical TD) and the two they are read against.
ABLATION_METHODS: tuple[str, ...] = ("RNN-BCE", "RNN-TDQC") + tuple(s.name for s in _ALL if s.ablation)


def _normalise(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


_ALIASES: dict[str, str] = {}
for _spec in _ALL:
    for _alias in (_spec.name, _spec.display, _spec.display.replace(" (Ours)", "")):
        _ALIASES[_normalise(_alias)] = _spec.name


def register_methods(*specs: MethodSpec) -> None:
    """Adds ``specs`` to :data:`METHODS`, so that configs and :func:`resolve_methods` name them.

    For methods that need a layer the registry cannot import (a benchmark's own inputs, defined
    in ``envs/``). Registering the same spec again is a no-op; another spec under a taken name
    is refused.

    Raises:
        ValueError: a spec that is not a :class:`MethodSpec`, or a name or alias already taken.
    """
    for spec in specs:
        if not isinstance(spec, MethodSpec):
            raise ValueError(f"register_methods: {spec!r} is a {type(spec).__name__}, not a MethodSpec")
        if METHODS.get(spec.name) == spec:
            continue
        aliases = {_normalise(a) for a in (spec.name, spec.display, spec.display.replace(" (Ours)", ""))}
        taken = sorted(a for a in aliases if a in _ALIASES)
        if spec.name in METHODS or taken:
            raise ValueError(f"register_methods: {spec.name!r} (or its display name) is already a method "
                             f"({[_ALIASES.get(a, spec.name) for a in taken] or [spec.name]})")
        METHODS[spec.name] = spec
        for alias in aliases:
            _ALIASES[alias] = spec.name


def resolve_methods(names: Iterable[str]) -> list[MethodSpec]:
    """The specs of ``names`` (registry or paper names, case and punctuation ignored), in order.

    Raises:
        ValueError: naming every unknown method and listing the known ones.

    Examples:
        >>> [s.name for s in resolve_methods(["RNN-TDQC", "Max prob.", "safe-rnn"])]
        ['RNN-TDQC', 'max_prob', 'SAFE-RNN']
    """
    if isinstance(names, str):
        names = [names]
    names = list(names)
    if not names:
        raise ValueError(f"methods: the list is empty; choose from {list(METHODS)}")
    unknown = [n for n in names if _normalise(str(n)) not in _ALIASES]
    if unknown:
        raise ValueError(
            f"methods: unknown method name(s) {unknown}; known methods are {list(METHODS)} "
            "(the paper's display names, e.g. 'Max prob.', are accepted too)"
        )
    specs, seen = [], set()
    for n in names:
        spec = METHODS[_ALIASES[_normalise(str(n))]]
        if spec.name in seen:
            raise ValueError(f"methods: {spec.name!r} is listed twice")
        seen.add(spec.name)
        specs.append(spec)
    return specs


def paired_methods(specs: Iterable[MethodSpec]) -> list[tuple[str, str]]:
    """``(TDQC method, its BCE twin)`` pairs with both present, for the paired test over seeds."""
    names = {s.name for s in specs}
    return [(s.name, s.twin) for s in specs if s.twin is not None and s.twin in names]


def selection_metric(spec: MethodSpec, override: Metric | str | None = None) -> Metric:
    """The validation metric that selects ``spec``'s hyperparameters and its early-stopping epoch.

    ``override`` (a config's ``train.select_by``) replaces the method's own metric, except one
    that needs a probability (the Brier) for a method without one (SAFE-MLP keeps its ROC-AUC).
    The metrics and their direction are :data:`~torchrl_tdqc.metrics.SELECTION_METRICS`.

    Examples:
        >>> selection_metric(METHODS["RNN-TDQC"]).name, selection_metric(METHODS["SAFE-MLP"], "brier").name
        ('brier', 'roc_auc')
        >>> selection_metric(METHODS["RNN-TDQC"], "roc_auc_task_mean").key
        'roc_auc_task_mean'
    """
    metric = resolve_metric(override or spec.select_by, where="train.select_by", expected="null (the method's own) or ")
    if metric.needs_probability and not spec.has_brier:
        return resolve_metric(spec.select_by, where=f"{spec.name}: select_by")
    return metric


def build_predictor(spec: MethodSpec, input_shape: Sequence[int], model: Mapping[str, Any]) -> torch.nn.Module:
    """The method's network, sized by ``model`` (``rnn_hidden``, ``safe_hidden``, ``mlp_hidden``, ``head_hidden``).

    Args:
        spec: a learned method.
        input_shape: the per-step shape of ``spec.in_key`` (``[B, T, *input_shape]`` episodes).
        model: the sizes.

    Examples:
        >>> net = build_predictor(METHODS["RNN-TDQC"], [7, 5], {"rnn_hidden": 8, "head_hidden": 8})
        >>> net.in_keys[0], net.out_keys[-1]
        ('token_probs', 'state_value')
    """
    shape = tuple(int(s) for s in input_shape)
    if spec.predictor in ("mlp", "linear"):
        linear = spec.predictor == "linear"  # no hidden layer: its width is unused
        return MLPSuccessPredictor(spec.in_key, shape, hidden_size=1 if linear else int(model["mlp_hidden"]),
                                   num_layers=0 if linear else 2, num_bins=spec.num_bins)
    if spec.predictor == "lstm":
        hidden = int(model["safe_hidden"])
        return RecurrentSuccessPredictor(
            spec.in_key, shape, hidden_size=hidden, rnn="lstm", projection_layers=spec.projection_layers,
            head_hidden=0 if spec.linear_head else int(model["head_hidden"]), num_bins=spec.num_bins,
        )
    if spec.predictor == "gru":
        return RecurrentSuccessPredictor(
            spec.in_key, shape, hidden_size=int(model["rnn_hidden"]), rnn="gru",
            projection_layers=spec.projection_layers, head_hidden=int(model["head_hidden"]), num_bins=spec.num_bins,
        )
    raise ValueError(f"build_predictor: method {spec.name!r} has no predictor")


def build_loss(spec: MethodSpec, predictor: torch.nn.Module, *, class_weights: str | None) -> torch.nn.Module:
    """``TDQCLoss`` with the spec's estimator (gamma = 1) and distance, or ``SafeCumulativeLoss``.

    The Monte-Carlo target (``estimator="td1"``, the BCE baselines) is TorchRL's TD(lambda)
    estimator at lambda = 1: every episode ends terminated, so it equals the TD(1) return
    bit for bit. It needs no target network, and ``TDQCLoss`` computes it without one: at
    gamma = 1 on whole episodes it is the reverse cumulative sum of the rewards, the same
    bits as the estimator's recursion (tests/test_objectives.py), with no next-value pass.
    """
    if spec.loss == "safe_cumulative":
        return SafeCumulativeLoss(predictor, class_weights=class_weights)
    loss = TDQCLoss(
        predictor, loss_function=spec.loss_function, class_weights=class_weights,
        delay_value=spec.estimator != "td1", sigma_ratio=spec.sigma_ratio,
    )
    if spec.estimator == "td0":
        loss.make_value_estimator(ValueEstimators.TD0, gamma=1.0)
    else:
        lmbda = 1.0 if spec.estimator == "td1" else float(spec.lmbda)
        loss.make_value_estimator(ValueEstimators.TDLambda, gamma=1.0, lmbda=lmbda, vectorized=False)
    return loss
