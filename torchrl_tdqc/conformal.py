"""Conformal alarm rules: split-conformal thresholds, functional bands, an online monitor.

All alarms compare a *failure score* (``1 - state_value``, higher = more likely to fail) with a
threshold: an alarm is raised at step ``t`` when ``failure_score[t] > delta_t``.

* :func:`split_conformal_threshold`: one scalar threshold from per-episode scores, with the
  finite-sample ``(n + 1)`` quantile.
* :class:`FunctionalConformalBand`: the paper's one-sided functional band (appendix
  "Functional Conformal Prediction", after Diquigiovanni et al. 2021) with two corrections
  to the authors' code (see the docs' :ref:`evaluation-conventions`): deviations
  ``D_j = max_t (x_j(t) - mu(t)) / s(t)`` (failure scores *above* the mean are what an
  alarm is about) and the finite-sample
  ``ceil((|B| + 1)(1 - alpha))``-th smallest ``D_j``.
* :class:`EarlyStoppingMonitor`: a TensorDict module that runs a success predictor step by
  step and writes ``"stop"`` when the failure score crosses the band (paper Algorithm 2).
* :func:`evaluate_band` and :func:`sweep_alpha`: offline alarms and detection rates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_tdqc._keys import KeyedModuleMixin, direct_access, key_tuple, read_entry, write_entry
from torchrl_tdqc.metrics.detection import DetectionMetrics, detection_metrics, first_alarm
from torchrl_tdqc.metrics.indexing import pad_with_last
from torchrl_tdqc.metrics.validation import ArrayLike, check_seed, to_numpy, validate_episodes

__all__ = [
    "FIT_FRACTION",
    "conformal_rank",
    "min_calibration_size",
    "split_conformal_threshold",
    "functional_band_arrays",
    "FunctionalConformalBand",
    "evaluate_band",
    "AlphaSweep",
    "sweep_alpha",
    "EarlyStoppingMonitor",
]

#: The share of successful calibration episodes a functional band fits its mean and modulation on
#: (the rest set its threshold); every default of ``fit_fraction`` is this one.
FIT_FRACTION = 0.5

# (n + 1)(1 - alpha) is often an integer in exact arithmetic (n = 19, alpha = 0.05); without
# the slack, float rounding would push ceil() one rank up and make the band needlessly wide.
_RANK_SLACK = 1e-9


def _check_alpha(alpha: float, where: str) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.floating)):
        raise TypeError(f"{where}alpha: expected a float in (0, 1), got {type(alpha).__name__}")
    alpha = float(alpha)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"{where}alpha: must lie in the open interval (0, 1), got {alpha}")
    return alpha


def conformal_rank(n: int, alpha: float) -> int:
    """The finite-sample rank ``ceil((n + 1)(1 - alpha))`` (1-based); may exceed ``n``."""
    return int(math.ceil((n + 1) * (1.0 - alpha) - _RANK_SLACK))


def min_calibration_size(alpha: float) -> int:
    """Smallest ``n`` with ``ceil((n + 1)(1 - alpha)) <= n``, i.e. a finite conformal quantile.

    Examples:
        >>> min_calibration_size(0.1), min_calibration_size(0.05)
        (9, 19)
    """
    alpha = _check_alpha(alpha, "min_calibration_size: ")
    n = max(1, int(math.floor((1.0 - alpha) / alpha)) - 1)
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


def split_conformal_threshold(
    scores: ArrayLike,
    alpha: float,
    *,
    calibrate_on: str = "success",
) -> float:
    """A scalar alarm threshold on per-episode failure scores, finite-sample valid.

    Args:
        scores: ``[N]`` per-episode failure scores of calibration episodes of *one* class
            (e.g. the max failure score before the task's minimum length).
        alpha: miscoverage level in (0, 1).

    Keyword Args:
        calibrate_on: which class ``scores`` come from.

            * ``"success"``: the ``ceil((N + 1)(1 - alpha))``-th smallest score, so that a new
              exchangeable *successful* episode has ``score <= threshold`` (no false alarm)
              with probability ``>= 1 - alpha``.
            * ``"failure"``: the ``floor((N + 1) alpha)``-th smallest score, so that a new
              *failed* episode has ``score >= threshold`` with probability ``>= 1 - alpha``
              (flag with ``score >= threshold`` for this guarantee).

    Raises:
        ValueError: when ``N`` is too small for ``alpha`` (the rank falls outside ``1..N``).

    Examples:
        >>> import numpy as np
        >>> split_conformal_threshold(np.arange(1.0, 20.0), 0.1)
        18.0
        >>> split_conformal_threshold(np.arange(1.0, 20.0), 0.1, calibrate_on="failure")
        2.0
    """
    where = "split_conformal_threshold: "
    alpha = _check_alpha(alpha, where)
    values = to_numpy("scores", scores).astype(np.float64)
    if values.ndim != 1 or values.shape[0] == 0:
        raise ValueError(f"{where}scores: expected a non-empty [N] array, got shape {tuple(values.shape)}")
    if not np.isfinite(values).all():
        raise ValueError(f"{where}scores: non-finite values")
    n = values.shape[0]
    if calibrate_on == "success":
        rank = conformal_rank(n, alpha)
    elif calibrate_on == "failure":
        rank = int(math.floor((n + 1) * alpha + _RANK_SLACK))
    else:
        raise ValueError(f"{where}calibrate_on: expected 'success' or 'failure', got {calibrate_on!r}")
    if not 1 <= rank <= n:
        raise ValueError(
            f"{where}{n} calibration episodes are too few for alpha={alpha}: need at least "
            f"{min_calibration_size(alpha)}"
        )
    return float(np.sort(values)[rank - 1])


def functional_band_arrays(
    curves_a: np.ndarray,
    curves_b: np.ndarray,
    alpha: float,
    *,
    min_modulation: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The functional band on already padded curves, vectorised over leading batch dims.

    Args:
        curves_a: ``[..., N_A, T]`` failure-score curves of split A (mean and modulation).
        curves_b: ``[..., N_B, T]`` curves of split B (the band width).
        alpha: miscoverage level in (0, 1).

    Keyword Args:
        min_modulation: floor of the modulation ``s(t)``. Where every A-curve equals the mean,
            ``s(t) = 0`` would divide by zero; any positive modulation fitted on A alone keeps
            the guarantee, so the floor only trades width, never validity.

    Returns:
        ``(mu [..., T], s [..., T], h [...])``; the band is ``mu + h[..., None] * s``.

    Algorithm (paper appendix, corrected): ``mu(t)`` = mean of A;
    ``M_k = max_t |x_k(t) - mu(t)|``; with ``r_A = ceil((N_A + 1)(1 - alpha))``, the trimmed set
    ``H`` is all of A if ``r_A > N_A``, else the A-curves with ``M_k <= `` the ``r_A``-th smallest
    ``M``; ``s(t) = max_{k in H} |x_k(t) - mu(t)|``; ``D_j = max_t (x_j(t) - mu(t)) / s(t)`` over B;
    ``h`` = the ``ceil((N_B + 1)(1 - alpha))``-th smallest ``D_j``.
    """
    where = "functional_band_arrays: "
    alpha = _check_alpha(alpha, where)
    curves_a = np.asarray(curves_a, dtype=np.float64)
    curves_b = np.asarray(curves_b, dtype=np.float64)
    if curves_a.ndim < 2 or curves_b.ndim != curves_a.ndim or curves_a.shape[-1] != curves_b.shape[-1]:
        raise ValueError(
            f"{where}curves_a {tuple(curves_a.shape)} and curves_b {tuple(curves_b.shape)} must be "
            "[..., N, T] with the same leading dims and T"
        )
    n_a, n_b = curves_a.shape[-2], curves_b.shape[-2]
    rank_b = conformal_rank(n_b, alpha)
    if n_a < 1 or rank_b > n_b:
        raise ValueError(
            f"{where}{n_b} curves in split B are too few for alpha={alpha}: need at least "
            f"{min_calibration_size(alpha)} (and split A needs at least 1, got {n_a})"
        )
    mu = curves_a.mean(axis=-2)
    deviation_a = np.abs(curves_a - mu[..., None, :])
    sup_a = deviation_a.max(axis=-1)
    rank_a = conformal_rank(n_a, alpha)
    if rank_a > n_a:
        keep = np.ones(sup_a.shape, dtype=bool)
    else:
        gamma = np.sort(sup_a, axis=-1)[..., rank_a - 1]
        keep = sup_a <= gamma[..., None]
    modulation = np.where(keep[..., None], deviation_a, -np.inf).max(axis=-2)
    modulation = np.maximum(modulation, min_modulation)
    scores_b = ((curves_b - mu[..., None, :]) / modulation[..., None, :]).max(axis=-1)
    width = np.sort(scores_b, axis=-1)[..., rank_b - 1]
    return mu, modulation, width


def _band_tail(band: np.ndarray, length: int) -> np.ndarray:
    return band[np.minimum(np.arange(length), band.shape[0] - 1)]


class FunctionalConformalBand:
    """One-sided functional conformal band ``delta_t`` for failure-score curves.

    Fit on the failure-score curves of *successful* calibration episodes. Under
    exchangeability, a new successful episode's curve stays at or below ``delta_t`` at every
    step with probability ``>= 1 - alpha`` (marginally over calibration and test draws).
    Curves of different lengths are padded to the longest by repeating their last value, and
    the band extends past its fitted horizon with its last value, so a test episode of any
    length is judged consistently.

    Args:
        alpha: miscoverage level in (0, 1).

    Keyword Args:
        fit_fraction: share of the calibration episodes in split A (mean and modulation);
            the rest (split B) sets the width. Defaults to 0.5 (SAFE's evaluation code uses
            0.3: pass ``fit_fraction=0.3`` for its convention).
        seed: seed of the A/B split.
        min_modulation: floor of the modulation ``s(t)`` (see :func:`functional_band_arrays`).

    Attributes:
        mean_ (np.ndarray): ``[T]`` mean curve ``mu(t)`` of split A (this and the rest: after :meth:`fit`).
        modulation_ (np.ndarray): ``[T]`` modulation ``s(t)``.
        width_ (float): ``h``.
        horizon_ (int): ``T``, the longest calibration episode.
        num_fit_, num_calibration_ (int): ``|A|`` and ``|B|``.

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> curves = rng.uniform(0, 0.3, size=(60, 20))
        >>> band = FunctionalConformalBand(0.1, seed=0).fit(curves, np.ones((60, 20), dtype=bool))
        >>> band.band(25).shape, band.num_fit_, band.num_calibration_
        ((25,), 30, 30)
        >>> bool((band.band() >= band.mean_).all())
        True
    """

    def __init__(
        self,
        alpha: float,
        *,
        fit_fraction: float = FIT_FRACTION,
        seed: int = 0,
        min_modulation: float = 1e-6,
    ) -> None:
        where = "FunctionalConformalBand: "
        self.alpha = _check_alpha(alpha, where)
        for name, value in (("fit_fraction", fit_fraction), ("min_modulation", min_modulation)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
                raise TypeError(f"{where}{name}={value!r}; expected a float")
        if not 0.0 < float(fit_fraction) < 1.0:
            raise ValueError(f"{where}fit_fraction must lie in (0, 1), got {fit_fraction}")
        if not float(min_modulation) > 0.0:
            raise ValueError(f"{where}min_modulation must be > 0, got {min_modulation}")
        self.fit_fraction = float(fit_fraction)
        self.seed = check_seed(seed, "FunctionalConformalBand")
        self.min_modulation = float(min_modulation)
        self.mean_: np.ndarray | None = None
        self.modulation_: np.ndarray | None = None
        self.width_: float | None = None
        self.horizon_: int | None = None
        self.num_fit_: int | None = None
        self.num_calibration_: int | None = None

    def __repr__(self) -> str:
        fitted = "" if self.width_ is None else f", horizon={self.horizon_}, width={self.width_:.4g}"
        return f"{type(self).__name__}(alpha={self.alpha}, fit_fraction={self.fit_fraction}, seed={self.seed}{fitted})"

    @property
    def fitted(self) -> bool:
        return self.width_ is not None

    def split_sizes(self, num_episodes: int) -> tuple[int, int]:
        """``(|A|, |B|)`` for ``num_episodes`` calibration episodes."""
        n_a = int(round(self.fit_fraction * num_episodes))
        n_a = min(max(n_a, 1), num_episodes - 1)
        return n_a, num_episodes - n_a

    def fit(
        self,
        failure_score: ArrayLike,
        mask: ArrayLike,
        success: ArrayLike | None = None,
    ) -> "FunctionalConformalBand":
        """Fits the band on successful calibration episodes.

        Args:
            failure_score: ``[B, T]`` (or ``[B, T, 1]``) failure-score curves.
            mask: ``[B, T]`` bool padding mask.
            success: ``[B]`` labels; when given, only episodes with label 1 are used.
                Without it every episode is taken as successful.

        Raises:
            ValueError: on malformed input, or when split B is too small for ``alpha``
                (the message says how many successful episodes are needed).
        """
        where = "FunctionalConformalBand.fit: "
        curves, _, lengths, labels, _ = validate_episodes(
            "FunctionalConformalBand.fit", "failure_score", failure_score, mask, success, None, False
        )
        if labels is not None:
            keep = labels == 1
            curves, lengths = curves[keep], lengths[keep]
        n = curves.shape[0]
        needed = min_calibration_size(self.alpha)
        n_a, n_b = self.split_sizes(n) if n >= 2 else (n, 0)
        if n < 2 or n_b < needed:
            total = needed + max(1, int(math.ceil(needed * self.fit_fraction / (1 - self.fit_fraction))))
            raise ValueError(
                f"{where}{n} successful calibration episodes give {n_b} in split B, too few for "
                f"alpha={self.alpha}: split B needs at least {needed} (about {total} episodes with "
                f"fit_fraction={self.fit_fraction})"
            )
        horizon = int(lengths.max())
        curves = pad_with_last(curves[:, :horizon], lengths)
        order = np.random.default_rng(self.seed).permutation(n)
        mu, modulation, width = functional_band_arrays(
            curves[order[:n_a]], curves[order[n_a:]], self.alpha, min_modulation=self.min_modulation
        )
        self.mean_, self.modulation_, self.width_ = mu, modulation, float(width)
        self.horizon_, self.num_fit_, self.num_calibration_ = horizon, n_a, n_b
        return self

    def _require_fit(self, what: str) -> None:
        if not self.fitted:
            raise RuntimeError(f"FunctionalConformalBand.{what}: call fit() first")

    def band(self, length: int | None = None) -> np.ndarray:
        """``delta_t = mu(t) + h s(t)`` for ``t < length`` (``[length]``); past the fitted
        horizon the last value repeats. ``length=None`` gives the fitted horizon."""
        self._require_fit("band")
        values = self.mean_ + self.width_ * self.modulation_
        if length is None:
            return values
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)):
            # band(2.7) once gave 2 steps: a length is a count of steps, not a level (see alpha)
            raise TypeError(f"FunctionalConformalBand.band: length={length!r}; expected an int >= 1 (steps) or None")
        if length < 1:
            raise ValueError(f"FunctionalConformalBand.band: length must be >= 1, got {length}")
        return _band_tail(values, int(length))

    def alarms(self, failure_score: ArrayLike, mask: ArrayLike) -> np.ndarray:
        """First step with ``failure_score > delta_t`` per episode ``[B]`` (``-1``: none)."""
        self._require_fit("alarms")
        return first_alarm(failure_score, mask, self.band())

    def covered(self, failure_score: ArrayLike, mask: ArrayLike) -> np.ndarray:
        """``[B]`` True where the whole curve stays at or below the band."""
        return self.alarms(failure_score, mask) < 0


def evaluate_band(
    band: FunctionalConformalBand | ArrayLike | float,
    failure_score: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    horizon: str = "episode",
    task_min_length: Mapping[int, int] | None = None,
) -> tuple[np.ndarray, DetectionMetrics]:
    """Applies a band (or a scalar threshold) to offline failure-score curves.

    Args:
        band: a fitted :class:`FunctionalConformalBand`, a ``[T']`` array ``delta_t``
            (last value repeats), or a scalar threshold.
        failure_score: ``[B, T]`` failure scores of test episodes.
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids for per-task rates (and for each task's ``T_k``).

    Keyword Args:
        horizon, task_min_length: which alarms count, as in
            :func:`~torchrl_tdqc.metrics.detection_metrics` (``"stop"``: SAFE's "by earliest
            stop", alarms cut at each task's minimum length ``T_k``).

    Returns:
        ``(alarm_step [B], metrics)``: the first alarm step (``-1``: none) and the detection
        rates (failure = positive; detection time over failed episodes, 1.0 when no alarm).

    Examples:
        >>> import numpy as np
        >>> score = np.array([[0.1, 0.9], [0.1, 0.2], [0.8, 0.1], [0.1, 0.1]])
        >>> alarm, m = evaluate_band(np.array([0.5, 0.5]), score, np.ones((4, 2), dtype=bool),
        ...                          np.array([0, 0, 1, 1]))
        >>> alarm.tolist(), m.tpr, m.fpr, m.mean_detection_time
        ([1, -1, 0, -1], 0.5, 0.5, 0.75)
    """
    if isinstance(band, FunctionalConformalBand):
        band._require_fit("evaluate_band")
        band = band.band()
    alarm = first_alarm(failure_score, mask, band)
    return alarm, detection_metrics(alarm, mask, success, task_id, horizon=horizon, task_min_length=task_min_length)


@dataclass
class AlphaSweep:
    """Detection rates against the miscoverage level (arrays aligned with ``alphas``).

    Attributes:
        alphas, tpr, fpr, tnr, fnr, balanced_accuracy, mean_detection_time: ``[A]`` arrays.
        bands: ``[A]`` fitted bands.
    """

    alphas: np.ndarray
    tpr: np.ndarray
    fpr: np.ndarray
    tnr: np.ndarray
    fnr: np.ndarray
    balanced_accuracy: np.ndarray
    mean_detection_time: np.ndarray
    bands: list[FunctionalConformalBand]


def sweep_alpha(
    calibration_score: ArrayLike,
    calibration_mask: ArrayLike,
    test_score: ArrayLike,
    test_mask: ArrayLike,
    test_success: ArrayLike,
    *,
    alphas: Sequence[float] = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3),
    calibration_success: ArrayLike | None = None,
    test_task_id: ArrayLike | None = None,
    fit_fraction: float = FIT_FRACTION,
    seed: int = 0,
    horizon: str = "episode",
    test_task_min_length: Mapping[int, int] | None = None,
) -> AlphaSweep:
    """Fits one band per ``alpha`` on calibration curves and measures TPR/FPR on test curves.

    Args:
        calibration_score: ``[B_c, T_c]`` failure-score curves of calibration episodes
            (successful ones, or filtered by ``calibration_success``).
        calibration_mask: ``[B_c, T_c]`` padding mask.
        test_score: ``[B, T]`` failure-score curves to judge (e.g. unseen tasks).
        test_mask: ``[B, T]`` padding mask.
        test_success: ``[B]`` labels in {0, 1}.

    Keyword Args:
        alphas: miscoverage levels; all are checked before any fit.
        calibration_success: ``[B_c]`` labels; only successes are used when given.
        test_task_id: ``[B]`` task ids (for per-task rates inside each band's metrics).
        fit_fraction, seed: passed to :class:`FunctionalConformalBand` (same split for every alpha).
            ``fit_fraction`` is the share of calibration episodes in split A (mean and
            modulation): 0.5 here; SAFE's evaluation code uses 0.3.
        horizon, test_task_min_length: which alarms count on the test curves, see
            :func:`evaluate_band` (``"stop"`` with ``test_task_id``: SAFE's "by earliest stop").

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> cal = rng.uniform(0, 0.5, size=(100, 10))
        >>> test = np.concatenate([rng.uniform(0, 0.5, (50, 10)), rng.uniform(0.3, 1, (50, 10))])
        >>> labels = np.r_[np.ones(50), np.zeros(50)].astype(int)
        >>> ones = np.ones((100, 10), dtype=bool)
        >>> sweep = sweep_alpha(cal, ones, test, ones, labels, alphas=(0.1, 0.3))
        >>> bool(sweep.fpr[0] <= sweep.fpr[1]), bool(sweep.tpr[0] <= sweep.tpr[1])
        (True, True)
    """
    alphas = [_check_alpha(a, "sweep_alpha: ") for a in alphas]
    if not alphas:
        raise ValueError("sweep_alpha: alphas is empty")
    rows = []
    bands = []
    for alpha in alphas:
        band = FunctionalConformalBand(alpha, fit_fraction=fit_fraction, seed=seed)
        bands.append(band.fit(calibration_score, calibration_mask, calibration_success))
    for band in bands:
        _, metrics = evaluate_band(band, test_score, test_mask, test_success, test_task_id, horizon=horizon,
                                   task_min_length=test_task_min_length)
        rows.append(metrics)
    column = lambda name: np.array([getattr(r, name) for r in rows], dtype=np.float64)  # noqa: E731
    return AlphaSweep(
        alphas=np.asarray(alphas, dtype=np.float64),
        tpr=column("tpr"),
        fpr=column("fpr"),
        tnr=column("tnr"),
        fnr=column("fnr"),
        balanced_accuracy=column("balanced_accuracy"),
        mean_detection_time=column("mean_detection_time"),
        bands=bands,
    )


class EarlyStoppingMonitor(KeyedModuleMixin, TensorDictModuleBase):
    """Online early stopping: a success predictor plus a band, step by step (paper Alg. 2).

    At each step it runs ``predictor`` (any TensorDict module writing ``"state_value"`` =
    P(success), ``[..., 1]``), and writes

    * ``"failure_score"`` ``[..., 1]`` = ``1 - state_value``;
    * ``"band"`` ``[..., 1]`` = ``delta_t`` at ``t = step_count`` (past the band's length its
      last value);
    * ``"stop"`` bool ``[..., 1]`` = ``failure_score > band`` at this step.

    Recurrent predictors (TorchRL ``GRUModule``/``LSTMModule`` inside) work as in any TorchRL
    recurrent policy: the env needs ``InitTracker`` (``"is_init"``), ``StepCounter``
    (``"step_count"``) and the predictor's primer, which :meth:`make_tensordict_primer`
    returns; the recurrent state travels through ``("next", <state>)`` and ``step_mdp``.
    Put the monitor after the policy in a ``TensorDictSequential`` (it reads the step's
    policy signals); ending the episode on ``"stop"`` is the caller's choice (e.g. an env
    transform reading it).

    Any token-head TorchRL VLA (:class:`~torchrl.modules.vla.VLAWrapperBase`, e.g.
    ``TinyVLA(action_head="tokens", return_logits=True)``) can be monitored by black-box
    predictors: pass ``signals=VLATokenSignals.from_vla(vla)``
    (:class:`~torchrl_tdqc.modules.VLATokenSignals`), which derives ``"token_probs"``,
    ``"token_entropy"`` and ``"chosen_token_probs"`` from the VLA's logits before the
    predictor runs.

    With a GRU :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` outside recurrent
    mode, the step runs on plain tensors (:meth:`RecurrentSuccessPredictor.step`: the same
    numbers, without TensorDict plumbing around the GRU cell); it writes the predictor's
    ``"state_value_logits"``, ``"state_value"`` and next state, not its scratch entries
    (``"tdqc_embedding"``, ``"tdqc_rnn_output"``). Other predictors run as TensorDict modules.
    On a plain ``TensorDict`` the step reads and writes its entries directly (keys resolved
    once, at construction and :meth:`set_keys`), without the public ``get``/``set`` checks that
    cost about as much as the network at batch 1; every check of the inputs above still runs at
    every step, before any work. For one env (``[1]`` batch) the ``"band"`` entry is a view of
    the monitor's band: read it, do not write into it. ``benchmarks/bench_monitor.py`` measures
    the step against a bare GRU cell.

    With ``fused=True`` the step of a GRU :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor`
    (sigmoid head, float32 on the CPU) runs as one compiled call
    (:class:`~torchrl_tdqc.modules.fused.FusedGRUStep`, numba): the network, ``1 - value`` and
    the band comparison, about a third of the eager step's time at batch 1; give it
    ``signals=VLATokenSignals(..., fused=True)`` for the same with a token head's signals. Its
    numbers equal the eager step's to about 1e-7 (float32 summed in another order), not bit for
    bit; it compiles at the first step (a few seconds, cached on disk afterwards) and refuses at
    construction a predictor it cannot run, naming why. Inside ``set_recurrent_mode(True)`` the
    monitor runs the predictor's episode pass as without it.

    With ``running_max=True`` the rule compares the running maximum of the failure score
    since the episode's first step (reset where ``"is_init"`` is True) with the band, for
    bands fitted on running-max curves (:func:`torchrl_tdqc.metrics.running_max`). The
    running maximum is carried like a recurrent state, in ``running_max_key`` and
    ``("next", running_max_key)``; :meth:`make_tensordict_primer` then includes its primer.

    Keyword Args:
        predictor (TensorDictModuleBase): the success predictor.
        band: a fitted :class:`FunctionalConformalBand`, a ``[T]`` tensor/array of ``delta_t``,
            or a scalar threshold (e.g. from :func:`split_conformal_threshold`).
        signals (TensorDictModuleBase, optional): run before the predictor to derive its
            inputs, e.g. ``VLATokenSignals.from_vla(vla)``. Defaults to ``None``.
        step_count_key (NestedKey): step counter written by ``StepCounter``. Defaults to
            ``"step_count"``.
        value_key (NestedKey): the predictor's output. Defaults to ``"state_value"``.
        failure_score_key, band_key, stop_key (NestedKey): output keys. Default to
            ``"failure_score"``, ``"band"``, ``"stop"``.
        running_max (bool): stop on the running max of the failure score. Defaults to ``False``.
        running_max_key (NestedKey): where the running max ``[..., 1]`` is kept. Defaults to
            ``"failure_score_max"``.
        fused (bool): run the step as one compiled call (see above). Defaults to ``False``.

    The keys (``step_count``, ``value``, ``failure_score``, ``band``, ``stop``,
    ``running_max``, ``is_init``) can also be renamed with :meth:`set_keys`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> predictor = TensorDictModule(
        ...     torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Sigmoid()),
        ...     in_keys=["observation"], out_keys=["state_value"])
        >>> monitor = EarlyStoppingMonitor(predictor=predictor, band=torch.tensor([0.25, 0.75]))
        >>> td = TensorDict({"observation": torch.zeros(4, 3),
        ...                  "step_count": torch.tensor([[0], [1], [2], [7]])}, [4])
        >>> monitor(td)["band"].squeeze(-1).tolist()
        [0.25, 0.75, 0.75, 0.75]
        >>> monitor(td)["stop"].shape, monitor(td)["stop"].dtype
        (torch.Size([4, 1]), torch.bool)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written (see the class docstring)."""

        step_count: NestedKey = "step_count"
        value: NestedKey = "state_value"
        failure_score: NestedKey = "failure_score"
        band: NestedKey = "band"
        stop: NestedKey = "stop"
        running_max: NestedKey = "failure_score_max"
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        predictor: TensorDictModuleBase,
        band: FunctionalConformalBand | torch.Tensor | np.ndarray | float,
        signals: TensorDictModuleBase | None = None,
        step_count_key: NestedKey = "step_count",
        value_key: NestedKey = "state_value",
        failure_score_key: NestedKey = "failure_score",
        band_key: NestedKey = "band",
        stop_key: NestedKey = "stop",
        running_max: bool = False,
        running_max_key: NestedKey = "failure_score_max",
        fused: bool = False,
    ) -> None:
        super().__init__()
        where = "EarlyStoppingMonitor: "
        if not isinstance(predictor, TensorDictModuleBase):
            raise TypeError(f"{where}predictor must be a TensorDictModuleBase, got {type(predictor).__name__}")
        if signals is not None and not isinstance(signals, TensorDictModuleBase):
            raise TypeError(f"{where}signals must be a TensorDictModuleBase or None, got {type(signals).__name__}")
        if isinstance(band, FunctionalConformalBand):
            band._require_fit("EarlyStoppingMonitor")
            band = band.band()
        array = np.asarray(to_numpy("band", band), dtype=np.float64)
        if array.ndim > 1:
            # a [B, T] array of curves is not a band; flattening it would index the wrong steps
            raise ValueError(
                f"{where}band: expected a scalar threshold or a [T] band of delta_t, got shape {tuple(array.shape)}"
            )
        values = torch.as_tensor(array).to(torch.get_default_dtype()).reshape(-1)
        if values.numel() == 0 or torch.isnan(values).any():
            raise ValueError(f"{where}band: expected a non-empty band without NaN, got {tuple(values.shape)}")
        self._fused_step = None
        if fused:
            from torchrl_tdqc.modules.fused import FusedGRUStep, fused_unsupported

            reason = fused_unsupported(predictor)
            if reason is not None:
                raise ValueError(f"{where}fused=True runs a GRU RecurrentSuccessPredictor with a sigmoid head; {reason}")
            self._fused_step = FusedGRUStep(predictor)
        self.predictor = predictor
        self.signals = signals
        self.register_buffer("band_values", values)
        self.running_max = bool(running_max)
        self._tensor_keys = self._AcceptedKeys(
            step_count=step_count_key,
            value=value_key,
            failure_score=failure_score_key,
            band=band_key,
            stop=stop_key,
            running_max=running_max_key,
        )
        self._update_keys()

    def _update_keys(self) -> None:
        keys = self._tensor_keys
        predictor = self.predictor
        if keys.value not in predictor.out_keys:
            raise ValueError(
                f"EarlyStoppingMonitor: predictor writes {predictor.out_keys}, not value_key={keys.value!r}"
            )
        # Attribute names of the first version, kept for callers that read them.
        self.step_count_key, self.value_key, self.running_max_key = keys.step_count, keys.value, keys.running_max
        self.failure_score_key, self.band_key, self.stop_key = keys.failure_score, keys.band, keys.stop
        in_keys = list(self.signals.in_keys) if self.signals is not None else []
        produced = list(self.signals.out_keys) if self.signals is not None else []
        in_keys += [key for key in predictor.in_keys if key not in in_keys and key not in produced]
        extra_in = [keys.step_count] + ([keys.is_init, keys.running_max] if self.running_max else [])
        in_keys += [key for key in extra_in if key not in in_keys]
        self.in_keys = in_keys
        self.out_keys = produced + list(predictor.out_keys) + [keys.failure_score, keys.band, keys.stop]
        if self.running_max:
            self.out_keys += [keys.running_max, ("next", keys.running_max)]
        self._fast = self._lean_step_keys()
        self._recurrent = _recurrent_inputs(predictor)
        # Unravelled once here (and at set_keys): a step reads and writes these tuples as they are.
        self._step_keys = {name: key_tuple(getattr(keys, name)) for name in keys.__dataclass_fields__}
        self._step_keys["next_running_max"] = ("next", *self._step_keys["running_max"])

    def _lean_step_keys(self) -> tuple | None:
        """The keys of the plain-tensor step of a GRU RecurrentSuccessPredictor, else ``None``."""
        from torchrl_tdqc.modules.recurrent import RecurrentSuccessPredictor

        predictor = self.predictor
        if not isinstance(predictor, RecurrentSuccessPredictor) or predictor.rnn_type != "gru":
            return None
        embed, rnn, head, value_head = predictor.module
        if value_head.out_keys[0] != self._tensor_keys.value:
            return None
        state_key = key_tuple(rnn.in_keys[1])
        return (
            key_tuple(predictor.in_key),
            embed.module[0].ndims,
            state_key,
            key_tuple(rnn.in_keys[-1]),
            key_tuple(head.out_keys[0]),
            ("next", *state_key),
            rnn,
        )

    def make_tensordict_primer(self):
        """The predictor's primer (its own ``make_tensordict_primer()``, else those of its
        submodules via ``torchrl.modules.utils.get_primers_from_module``) and the ``signals``' own
        (a stateful signal's, e.g. :class:`~torchrl_tdqc.modules.RunningSummaries`), or ``None``.

        Use this rather than ``get_primers_from_module(monitor)``, which would also find the
        predictor's submodules and add their primers twice.
        """
        if hasattr(self.predictor, "make_tensordict_primer"):
            primer = self.predictor.make_tensordict_primer()
        else:
            from torchrl.modules.utils import get_primers_from_module

            primer = get_primers_from_module(self.predictor, warn=False)
        # signals that carry a state between steps (RunningSummaries) need their entries primed too
        signals_primer = getattr(self.signals, "make_tensordict_primer", None)
        if signals_primer is not None:
            from torchrl.envs import Compose

            primer = signals_primer() if primer is None else Compose(primer, signals_primer())
        if not self.running_max:
            return primer
        from torchrl.data import Unbounded
        from torchrl.envs import Compose, TensorDictPrimer

        own = TensorDictPrimer({self.running_max_key: Unbounded(shape=(1,))}, expand_specs=True)
        return own if primer is None else Compose(primer, own)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self._tensor_keys
        band_values = self._buffers["band_values"]  # not nn.Module.__getattr__'s search, once a step
        # Every check below runs at every step, before any work: they read entries the step
        # needs anyway, so they cost a few dictionary look-ups, and a tensordict that changes
        # layout mid-episode (a lost primer, a renamed key) is caught at the step it changes.
        direct = direct_access(tensordict, band_values.device)
        step = read_entry(tensordict, self._step_keys["step_count"], direct)
        if step is None:
            raise KeyError(
                f"EarlyStoppingMonitor: {keys.step_count!r} is missing; add torchrl.envs.StepCounter to the env"
            )
        if step.dtype not in _STEP_DTYPES:
            raise TypeError(
                f"EarlyStoppingMonitor: {keys.step_count!r} must hold integer step counts (StepCounter writes "
                f"int64), got dtype {step.dtype}"
            )
        # One env's step (the usual online case) is read once as a Python int: its sign check
        # and its band look-up then need no tensor op.
        first = step.item() if step.numel() == 1 else None
        # a clamp would otherwise read a negative count as step 0
        if (first < 0) if first is not None else bool((step < 0).any()):
            raise ValueError(
                f"EarlyStoppingMonitor: {keys.step_count!r} must be >= 0 (the step within the episode), "
                f"got {int(step.min())}"
            )
        lean = self._fast is not None and not self._fast[-1].recurrent_mode
        if lean:  # its recurrent inputs, read once here, before the signals run
            is_init = read_entry(tensordict, self._fast[3], direct)
            hidden = read_entry(tensordict, self._fast[2], direct)
            if is_init is None or (hidden is None and not bool(is_init.all())):
                self._check_recurrent_inputs(tensordict)  # raises, naming InitTracker or the primer
        elif self._recurrent:
            self._check_recurrent_inputs(tensordict)
        if self.signals is not None:
            tensordict = self.signals(tensordict)
        if lean and self._fused_step is not None:
            return self._fused(tensordict, direct, is_init, hidden, step, first)
        if lean:
            value = self._lean_step(tensordict, direct, is_init, hidden)
        else:
            tensordict = self.predictor(tensordict)
            value = tensordict.get(keys.value)
        # 1 - value: a 0-dim tensor operand is a plain broadcast, a Python float is wrapped at every call
        failure = torch.sub(_ONE, value)
        finite = math.isfinite(failure.item()) if failure.numel() == 1 else bool(torch.isfinite(failure).all())
        if not finite:
            # NaN > band is False: a broken predictor would silently never stop the episode
            raise ValueError(
                f"EarlyStoppingMonitor: the predictor wrote NaN or inf to {keys.value!r}; no stop decision can "
                "be made from it"
            )
        band = self._band_at(step, first, failure.shape, failure.dtype)
        # failure and band have the shape of the predictor's value, which it wrote into this tensordict
        direct = direct and band.shape == failure.shape
        write_entry(tensordict, self._step_keys["failure_score"], failure, direct)
        write_entry(tensordict, self._step_keys["band"], band, direct)
        if self.running_max:
            failure = self._running_max(tensordict, failure, direct)
        write_entry(tensordict, self._step_keys["stop"], failure > band, direct)
        return tensordict

    def _band_at(self, step: torch.Tensor, first: int | None, shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        """``delta_t`` at ``t = step`` (past the band's end its last value), of the failure score's
        ``shape`` (``[*batch, 1]``) and ``dtype``."""
        values = self._buffers["band_values"]
        last = values.numel() - 1
        if first is not None and len(shape) == 2 and shape[0] == 1:
            # One env's [1, 1] step: the band's entry as a [1, 1] view built once, no tensor op a
            # step (a view of the buffer, as the indexing below is a copy: do not write into it).
            cached = self.__dict__.get("_band_rows")
            if cached is None or cached[0] is not values:  # built again once .to() replaces the buffer
                cached = self.__dict__["_band_rows"] = (values, values.view(-1, 1, 1).unbind(0))
            band = cached[1][min(first, last)]
        else:
            if step.dim() == len(shape) - 1:
                step = step.unsqueeze(-1)
            index = step.clamp(0, last)
            band = values[index if index.dtype == torch.int64 else index.long()]
        return band if band.dtype == dtype else band.to(dtype)

    def _check_recurrent_inputs(self, tensordict: TensorDictBase) -> None:
        """A step of a recurrent predictor needs ``is_init`` and, past an episode's first step, its state.

        Without the primer, TorchRL drops the state between steps and the predictor restarts from
        zero at every step: plausible numbers that drift from the whole-episode pass, so this is
        an error rather than a fallback (the monitor cannot add a transform to an env it does not own).
        """
        for rnn, state_keys, init_key in self._recurrent:
            if rnn.recurrent_mode:
                continue  # whole [B, T] episodes: the state starts from zero by design
            is_init = tensordict.get(init_key, None)
            if is_init is None:
                raise KeyError(
                    f"EarlyStoppingMonitor: the recurrent predictor reads {init_key!r} (where an episode starts), "
                    "which is missing; add torchrl.envs.InitTracker() to the env"
                )
            missing = [key for key in state_keys if tensordict.get(key, None) is None]
            if missing and not bool(is_init.all()):
                raise KeyError(
                    f"EarlyStoppingMonitor: the recurrent state {missing} is missing at a step that is not an "
                    "episode's first (is_init is False), so the predictor would restart from zero at every "
                    "step; the env lacks the predictor's primer: add env.append_transform("
                    "monitor.make_tensordict_primer()) (TorchRL's get_primers_from_module)"
                )

    def _lean_step(
        self, tensordict: TensorDictBase, direct: bool, is_init: torch.Tensor, hidden: torch.Tensor | None
    ) -> torch.Tensor:
        """The GRU predictor's step on plain tensors (``is_init`` and ``hidden`` checked by the
        caller); writes its logits, value and next state."""
        in_key, ndims, _, _, logits_key, next_state_key, _ = self._fast
        batch = tensordict.batch_size
        flat = len(batch) == 1  # the usual [B] step: no reshapes needed
        inputs = read_entry(tensordict, in_key, direct)
        if inputs is None:
            raise KeyError(
                f"EarlyStoppingMonitor: the predictor's input {self.predictor.in_key!r} is missing from the step"
            )
        if not flat:
            inputs = inputs.reshape(-1, *inputs.shape[inputs.dim() - ndims:])
            is_init = is_init.reshape(-1, 1)
            if hidden is not None:
                hidden = hidden.reshape(inputs.shape[0], *hidden.shape[-2:])
        logits, value, next_hidden = self.predictor.step(inputs, hidden, is_init)
        if not flat:
            logits = logits.reshape(*batch, logits.shape[-1])
            value = value.reshape(*batch, 1)
            next_hidden = next_hidden.reshape(*batch, *next_hidden.shape[-2:])
        # [*batch, ...] by construction: the step's rows are the tensordict's
        write_entry(tensordict, logits_key, logits, direct)
        write_entry(tensordict, self._step_keys["value"], value, direct)
        write_entry(tensordict, next_state_key, next_hidden, direct)
        return value

    def _fused(
        self,
        tensordict: TensorDictBase,
        direct: bool,
        is_init: torch.Tensor,
        hidden: torch.Tensor | None,
        step: torch.Tensor,
        first: int | None,
    ) -> TensorDictBase:
        """The whole step through :class:`~torchrl_tdqc.modules.fused.FusedGRUStep` (inputs checked by
        the caller, as for :meth:`_lean_step`): network, failure score, band and stop decision."""
        in_key, ndims, _, _, logits_key, next_state_key, _ = self._fast
        batch = tensordict.batch_size
        inputs = read_entry(tensordict, in_key, direct)
        if inputs is None:
            raise KeyError(
                f"EarlyStoppingMonitor: the predictor's input {self.predictor.in_key!r} is missing from the step"
            )
        expected = self.predictor.input_shape
        if inputs.shape[inputs.dim() - len(expected):] != expected:
            self.predictor._check_input_shape(inputs.shape)
        shape = (*batch, 1)  # the failure score's, as the eager step writes it
        band = self._band_at(step, first, shape, torch.float32)
        logits, value, next_hidden, failure, stop, finite = self._fused_step(
            inputs, hidden, is_init, band.numpy().reshape(-1)
        )
        if not finite:
            raise ValueError(
                f"EarlyStoppingMonitor: the predictor wrote NaN or inf to {self._tensor_keys.value!r}; no stop "
                "decision can be made from it"
            )
        if len(batch) != 1:
            logits, value, failure, stop = (t.reshape(shape) for t in (logits, value, failure, stop))
            next_hidden = next_hidden.reshape(*batch, *next_hidden.shape[-2:])
        write_entry(tensordict, logits_key, logits, direct)
        write_entry(tensordict, self._step_keys["value"], value, direct)
        write_entry(tensordict, next_state_key, next_hidden, direct)
        write_entry(tensordict, self._step_keys["failure_score"], failure, direct)
        write_entry(tensordict, self._step_keys["band"], band, direct)
        if self.running_max:
            stop = self._running_max(tensordict, failure, direct) > band
        write_entry(tensordict, self._step_keys["stop"], stop, direct)
        return tensordict

    def _running_max(self, tensordict: TensorDictBase, failure: torch.Tensor, direct: bool) -> torch.Tensor:
        keys = self._tensor_keys
        is_init = read_entry(tensordict, self._step_keys["is_init"], direct)
        if is_init is None:
            raise KeyError(
                f"EarlyStoppingMonitor(running_max=True): {keys.is_init!r} is missing; add torchrl.envs.InitTracker"
            )
        previous = read_entry(tensordict, self._step_keys["running_max"], direct)
        if previous is None:
            current = failure
        else:
            current = torch.where(is_init, failure, torch.maximum(previous.to(failure.dtype), failure))
        direct = direct and current.shape == failure.shape
        write_entry(tensordict, self._step_keys["running_max"], current, direct)
        write_entry(tensordict, self._step_keys["next_running_max"], current, direct)
        return current


_ONE = torch.ones(())  # a CPU 0-dim tensor: valid with a value on any device, and it does not promote its dtype
_STEP_DTYPES = frozenset((torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8))


def _recurrent_inputs(predictor: TensorDictModuleBase) -> tuple:
    """``(module, state keys, is_init key)`` of each TorchRL GRU/LSTM module inside ``predictor``."""
    from torchrl.modules import GRUModule, LSTMModule

    found = []
    for module in predictor.modules():
        if isinstance(module, (GRUModule, LSTMModule)):
            # in_keys: [input, *state keys, is_init]
            found.append((module, tuple(module.in_keys[1:-1]), module.in_keys[-1]))
    return tuple(found)
