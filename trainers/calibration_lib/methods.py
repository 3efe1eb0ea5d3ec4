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
- ``"reference"``: the first-step reference (:mod:`calibration_lib.reference`), a per-task
  scikit-learn classifier on step 0's inputs, a yardstick for the within-task table;
- ``"learned"``: a predictor trained on the training episodes, with a loss described by
  ``estimator`` (``"td0"``: TDQC, ``"td1"``: Monte-Carlo, the BCE baselines,
  ``"td_lambda"``), ``loss_function`` and ``num_bins`` (categorical TD), or
  ``loss="safe_cumulative"`` (SAFE-MLP, whose score is not a probability: ROC-AUC only).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Literal

__all__ = [
    "MethodSpec",
    "METHODS",
    "REFERENCE_GROUP",
    "MAIN_METHODS",
    "ABLATION_METHODS",
    "resolve_methods",
    "paired_methods",
]


@dataclass(frozen=True)
class MethodSpec:
    """One method of the paper's tables.

    Attributes:
        name: registry name (used in configs, file names and ``results.json``).
        display: the paper's name, used in tables and figures.
        family: ``"constant"``, ``"static"``, ``"reference"`` or ``"learned"``.
        group: the table section the method sits in.
        in_key: the per-step signal the method reads (``None`` for the constant predictor).
        predictor: ``"gru"``, ``"lstm"`` or ``"mlp"`` for learned methods.
        static_kind: the static score (one of ``torchrl_tdqc.modules.STATIC_SCORES``).
        reference_model: the first-step reference's classifier (``"logistic"`` or ``"forest"``).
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
    """

    name: str
    display: str
    family: Literal["constant", "static", "reference", "learned"]
    group: str
    in_key: str | None = None
    predictor: Literal["gru", "lstm", "mlp"] | None = None
    static_kind: str | None = None
    reference_model: str | None = None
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

    @property
    def trained(self) -> bool:
        return self.family == "learned"


_STATIC = "Static Predictors"
#: The table group of the first-step references (never bold: they are yardsticks, not monitors).
REFERENCE_GROUP = "Reference (per task, first step only)"
_WHITE = "Learned Predictors (white box)"
_BLACK = "Learned predictors (black box)"
_ABLATION = "Ablations of RNN-TDQC (black box)"


def _static(name: str, display: str) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="static", group=_STATIC, in_key="token_probs", static_kind=name)


def _reference(name: str, display: str, in_key: str, model: str) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="reference", group=REFERENCE_GROUP, in_key=in_key,
                      reference_model=model)


def _safe_rnn(name: str, display: str, **kwargs) -> MethodSpec:
    # SAFE-LSTM: a linear projection, a 1-layer LSTM, a linear head (reference-notes §1).
    return MethodSpec(
        name=name, display=display, family="learned", group=_WHITE, in_key="features", predictor="lstm",
        loss="tdqc", projection_layers=1, linear_head=True, **kwargs,
    )


def _mlp(name: str, display: str, **kwargs) -> MethodSpec:
    return MethodSpec(name=name, display=display, family="learned", group=_WHITE, in_key="features", predictor="mlp", **kwargs)


def _black(name: str, display: str, group: str = _BLACK, **kwargs) -> MethodSpec:
    return MethodSpec(
        name=name, display=display, family="learned", group=group, in_key="token_probs", predictor="gru", loss="tdqc",
        **kwargs,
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
    _safe_rnn("SAFE-RNN", "SAFE-RNN", estimator="td1", loss_function="bce"),
    _safe_rnn("SAFE-RNN-TDQC", "SAFE-RNN-TDQC (Ours)", estimator="td0", loss_function="l2", twin="SAFE-RNN"),
    _mlp("SAFE-MLP", "SAFE-MLP", loss="safe_cumulative", has_brier=False, select_by="roc_auc"),
    _mlp("SAFE-MLP-BCE", "SAFE-MLP-BCE", loss="tdqc", estimator="td1", loss_function="bce"),
    _mlp("SAFE-MLP-TDQC", "SAFE-MLP-TDQC (Ours)", loss="tdqc", estimator="td0", loss_function="l2", twin="SAFE-MLP-BCE"),
    _black("RNN-BCE", "RNN-BCE", estimator="td1", loss_function="bce"),
    _black("RNN-TDQC", "RNN-TDQC (Ours)", estimator="td0", loss_function="l2", twin="RNN-BCE"),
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
MAIN_METHODS: tuple[str, ...] = tuple(s.name for s in _ALL if s.group != _ABLATION)
#: The RNN-TDQC ablations (TD(lambda), categorical TD) and the two they are read against.
ABLATION_METHODS: tuple[str, ...] = ("RNN-BCE", "RNN-TDQC") + tuple(s.name for s in _ALL if s.group == _ABLATION)


def _normalise(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


_ALIASES: dict[str, str] = {}
for _spec in _ALL:
    for _alias in (_spec.name, _spec.display, _spec.display.replace(" (Ours)", "")):
        _ALIASES[_normalise(_alias)] = _spec.name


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
