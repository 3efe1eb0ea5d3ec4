"""How well a guide ranks candidate actions, measured against their exact outcomes.

Value-guided search (:class:`~torchrl_tdqc.search.ValueGuidedPolicy`) can only help where
some candidate action leads to success when the greedy one does not, and only if the
guide ranks such a candidate first. When the simulator and the greedy policy are
deterministic, the outcome of "take candidate ``a`` at state ``s``, then act greedily to
the end" is an exact 0/1 number; a table of those outcomes, one row per (state,
candidate), answers three questions without running any search:

- :func:`search_headroom`: at how many states does the greedy action's continuation fail
  while some candidate's succeeds (the search's opportunity), and the reverse (its risk)?
- :func:`ranking_auc`: does the guide score succeeding candidates above failing ones *at
  the same state*? (the AUC over within-state pairs with different outcomes; 0.5 is
  chance, pairs from different states never count, so a guide is not rewarded for
  knowing which states are easy);
- :func:`deviation_success`: the episode success of deviating once, at the first probed
  state where the guide's best candidate beats the greedy action, with the guide's
  choice (or, ``score=None``, the oracle's: a candidate whose exact outcome is 1). The
  oracle's is the upper bound of any search over those candidates that deviates once.

Everything here is env-agnostic arrays; the simulator side computes the outcomes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.modules import set_recurrent_mode

__all__ = [
    "RankingAUC",
    "Headroom",
    "DeviationSuccess",
    "ranking_auc",
    "search_headroom",
    "deviation_success",
    "top_choice_success",
    "continuation_values",
    "action_values",
]


def _as_1d(name: str, value, length: int | None = None, dtype=None) -> np.ndarray:
    array = np.asarray(value, dtype=dtype)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional [N]; got shape {array.shape}.")
    if length is not None and array.shape[0] != length:
        raise ValueError(f"{name} has {array.shape[0]} entries; expected {length} (one per table row).")
    return array


def _outcomes(value, length: int | None = None) -> np.ndarray:
    outcome = _as_1d("outcome", value, length, dtype=float)
    if not np.isin(outcome, (0.0, 1.0)).all():
        raise ValueError(f"outcome must be exact 0/1 continuation outcomes; got values {np.unique(outcome)[:5]}.")
    return outcome


@dataclass(frozen=True)
class RankingAUC:
    """Within-state ranking quality of a guide.

    Attributes:
        auc: P(score of a succeeding candidate > score of a failing one at the same
            state), ties counting 1/2, pooled over all such pairs; NaN without pairs.
        pairs: the number of (succeeding, failing) candidate pairs at a shared state.
        states: the states with at least one such pair.
    """

    auc: float
    pairs: int
    states: int


@dataclass(frozen=True)
class Headroom:
    """What a search over the candidates can win or lose against greedy, per probed state.

    Attributes:
        states: probed states.
        greedy_fails: states where the greedy action's continuation fails.
        rescuable: states where greedy's continuation fails and some candidate's succeeds.
        at_risk: states where greedy's continuation succeeds and some candidate's fails.
        rescuable_share: ``rescuable / states``.
        at_risk_share: ``at_risk / states``.
        good_candidate_share: the share of candidates that succeed, over the states where
            greedy's continuation fails (how rare the rescuing actions are).
    """

    states: int
    greedy_fails: int
    rescuable: int
    at_risk: int
    rescuable_share: float
    at_risk_share: float
    good_candidate_share: float


@dataclass(frozen=True)
class DeviationSuccess:
    """Episode success of greedy and of a single deviation chosen by a rule.

    Attributes:
        episodes: episodes in the table.
        greedy: the share of episodes whose greedy outcome is 1.
        success: the share that succeed when the rule deviates once (see
            :func:`deviation_success`).
        deviated: the share of episodes where the rule deviated.
    """

    episodes: int
    greedy: float
    success: float
    deviated: float


def ranking_auc(score, outcome, state) -> RankingAUC:
    """The AUC of ``score`` over candidate pairs of the same state with different outcomes.

    Per state this is the ROC-AUC of the score for the state's candidates' outcomes;
    pooled over states, each state weighs by its number of (success, failure) pairs.

    Args:
        score: ``[N]`` the guide's score of each candidate (higher = more likely success).
        outcome: ``[N]`` exact 0/1 outcome of each candidate's greedy continuation.
        state: ``[N]`` integer id of the state each candidate was tried from.

    Returns:
        :class:`RankingAUC`.

    Examples:
        >>> r = ranking_auc([0.9, 0.1, 0.4, 0.2, 0.3], [1, 0, 0, 1, 1], [0, 0, 1, 1, 1])
        >>> r.pairs, r.states, round(r.auc, 3)  # state 0: 1 of 1 pair right; state 1: 0 of 2
        (3, 2, 0.333)
    """
    score = _as_1d("score", score, dtype=float)
    outcome = _outcomes(outcome, len(score))
    state = _as_1d("state", state, len(score))
    if np.isnan(score).any():
        raise ValueError("score has NaN entries: every candidate needs a guide score.")
    wins, pairs, states = 0.0, 0, 0
    for s in np.unique(state):
        mine = state == s
        good, bad = score[mine & (outcome == 1)], score[mine & (outcome == 0)]
        if len(good) == 0 or len(bad) == 0:
            continue
        diff = good[:, None] - bad[None, :]
        wins += float((diff > 0).sum() + 0.5 * (diff == 0).sum())
        pairs += diff.size
        states += 1
    return RankingAUC(auc=wins / pairs if pairs else float("nan"), pairs=pairs, states=states)


def search_headroom(outcome, state, is_greedy) -> Headroom:
    """Per-state opportunity and risk of searching over the candidates instead of acting greedily.

    Args:
        outcome: ``[N]`` exact 0/1 continuation outcome of each row.
        state: ``[N]`` state id of each row.
        is_greedy: ``[N]`` bool, True for the one row per state that is the greedy action's
            continuation; the others are the candidates.

    Examples:
        >>> h = search_headroom([0, 1, 0, 1, 1, 0], [0, 0, 0, 1, 1, 1], [True, False, False, True, False, False])
        >>> h.rescuable, h.at_risk, h.good_candidate_share
        (1, 1, 0.5)
    """
    outcome = _outcomes(outcome)
    state = _as_1d("state", state, len(outcome))
    is_greedy = _as_1d("is_greedy", is_greedy, len(outcome), dtype=bool)
    states = np.unique(state)
    greedy_fails = rescuable = at_risk = 0
    good = total = 0
    for s in states:
        mine = state == s
        if int((mine & is_greedy).sum()) != 1:
            raise ValueError(f"state {s}: expected exactly one greedy row (is_greedy), got {int((mine & is_greedy).sum())}.")
        greedy = outcome[mine & is_greedy][0]
        others = outcome[mine & ~is_greedy]
        if greedy == 0:
            greedy_fails += 1
            rescuable += int((others == 1).any())
            good += int((others == 1).sum())
            total += len(others)
        else:
            at_risk += int((others == 0).any())
    n = len(states)
    return Headroom(
        states=n, greedy_fails=greedy_fails, rescuable=rescuable, at_risk=at_risk,
        rescuable_share=rescuable / n if n else float("nan"), at_risk_share=at_risk / n if n else float("nan"),
        good_candidate_share=good / total if total else float("nan"),
    )


def deviation_success(outcome, state, is_greedy, episode, step, score=None, *, margin: float = 0.0) -> DeviationSuccess:
    """Episode success when a rule deviates from greedy at most once, read from the outcome table.

    The probed states of an episode are visited in ``step`` order. With ``score=None``
    (the oracle), the rule deviates at the first state where greedy's continuation fails
    and some candidate's succeeds, and the episode then succeeds. With a guide ``score``,
    it deviates at the first state where the best candidate's score exceeds the greedy
    row's score by more than ``margin``, and the episode's outcome is that candidate's
    exact outcome (ties: the first row). Without a deviation the outcome is greedy's.
    A guide whose score is the exact outcome therefore reaches the oracle's success.

    Args:
        outcome: ``[N]`` exact 0/1 continuation outcome of each row.
        state: ``[N]`` state id of each row.
        is_greedy: ``[N]`` bool, one True row per state (the greedy action).
        episode: ``[N]`` episode id of each row (constant within a state).
        step: ``[N]`` the state's time step in its episode (constant within a state).
        score: ``[N]`` the guide's score, or ``None`` for the oracle.
        margin: how much the best candidate must beat greedy by for the guide to deviate.

    Examples:
        >>> table = dict(outcome=[0, 1, 0, 0, 0, 1], state=[0, 0, 0, 1, 1, 1],
        ...              is_greedy=[True, False, False, True, False, False],
        ...              episode=[0] * 6, step=[0, 0, 0, 10, 10, 10])
        >>> deviation_success(**table).success
        1.0
        >>> deviation_success(**table, score=[0.5, 0.2, 0.9, 0.5, 0.1, 0.1]).success  # picks row 2
        0.0
    """
    outcome = _outcomes(outcome)
    n = len(outcome)
    state = _as_1d("state", state, n)
    is_greedy = _as_1d("is_greedy", is_greedy, n, dtype=bool)
    episode = _as_1d("episode", episode, n)
    step = _as_1d("step", step, n, dtype=float)
    if score is not None:
        score = _as_1d("score", score, n, dtype=float)
    successes, greedy_successes, deviations = [], [], []
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        order = {}
        for r in rows:
            order.setdefault(state[r], step[r])
        greedy_outcome, result, deviated = None, None, False
        for s in sorted(order, key=order.get):
            mine = rows[(state[rows] == s)]
            greedy_row = mine[is_greedy[mine]]
            if len(greedy_row) != 1:
                raise ValueError(f"state {s}: expected exactly one greedy row (is_greedy), got {len(greedy_row)}.")
            candidates = mine[~is_greedy[mine]]
            g = outcome[greedy_row[0]]
            greedy_outcome = g if greedy_outcome is None else greedy_outcome
            if g != greedy_outcome:
                raise ValueError(
                    f"episode {e}: greedy continuation outcomes differ between its states ({greedy_outcome} and {g}); "
                    "the table is not from one deterministic greedy episode."
                )
            if result is not None or len(candidates) == 0:
                continue
            if score is None:
                if g == 0 and (outcome[candidates] == 1).any():
                    result, deviated = 1.0, True
            else:
                best = candidates[int(np.argmax(score[candidates]))]
                if score[best] > score[greedy_row[0]] + margin:
                    result, deviated = float(outcome[best]), True
        greedy_successes.append(float(greedy_outcome))
        successes.append(float(greedy_outcome) if result is None else result)
        deviations.append(deviated)
    return DeviationSuccess(
        episodes=len(successes), greedy=float(np.mean(greedy_successes)), success=float(np.mean(successes)),
        deviated=float(np.mean(deviations)),
    )


def top_choice_success(score, outcome, state) -> tuple[float, float, int]:
    """How often a guide's top-scored candidate succeeds, against picking one at random.

    Restricted by the caller to the states that matter (e.g. those where greedy's
    continuation fails and some candidate's succeeds), this is the share of them a
    search would rescue by executing its first choice.

    Args:
        score, outcome, state: ``[N]`` as in :func:`ranking_auc` (the candidates only).

    Returns:
        ``(top, chance, states)``: the mean outcome of each state's highest-scored
        candidate (ties: the first row), the mean share of succeeding candidates per
        state (a random choice's expectation), and the number of states.

    Examples:
        >>> top_choice_success([0.1, 0.9, 0.5, 0.2], [0, 1, 0, 1], [0, 0, 1, 1])
        (0.5, 0.5, 2)
    """
    score = _as_1d("score", score, dtype=float)
    outcome = _outcomes(outcome, len(score))
    state = _as_1d("state", state, len(score))
    tops, chances = [], []
    for s in np.unique(state):
        rows = np.flatnonzero(state == s)
        tops.append(outcome[rows[int(np.argmax(score[rows]))]])
        chances.append(outcome[rows].mean())
    if not tops:
        return float("nan"), float("nan"), 0
    return float(np.mean(tops)), float(np.mean(chances)), len(tops)


@torch.no_grad()
def continuation_values(
    predictor: TensorDictModuleBase,
    history: TensorDictBase,
    candidates: TensorDictBase,
    *,
    value_key: NestedKey = "state_value",
    is_init_key: NestedKey = "is_init",
) -> torch.Tensor:
    """A guide's P(success) after each candidate's lookahead, given the episode so far.

    What :class:`~torchrl_tdqc.search.ValueGuidedPolicy` reads when it scores a
    candidate: the predictor run over the episode's steps ``0..t`` and then the
    candidate's looked-ahead step(s), the value of the last one. Here the whole sequence
    is one batched forward in TorchRL's recurrent mode (a recurrent predictor starts
    from zero at the first step, as ``"is_init"`` says); a non-recurrent predictor reads
    the last step only.

    Args:
        predictor: a TensorDict module writing ``value_key`` ``[..., 1]``.
        history: ``[t + 1]`` the predictor's inputs at steps ``0..t`` of the episode
            (``"is_init"`` is written here, True at step 0 only).
        candidates: ``[C, H]`` the predictor's inputs at the ``H`` looked-ahead steps of
            each of ``C`` candidates (``H = 1``: the candidate's next step).

    Returns:
        ``[C]`` float: the value at each candidate's last looked-ahead step.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.modules import RecurrentSuccessPredictor
        >>> net = RecurrentSuccessPredictor("features", (3,), hidden_size=4)
        >>> history = TensorDict({"features": torch.randn(5, 3)}, [5])
        >>> candidates = TensorDict({"features": torch.randn(2, 1, 3)}, [2, 1])
        >>> continuation_values(net, history, candidates).shape
        torch.Size([2])
    """
    if history.batch_dims != 1 or history.batch_size[0] < 1:
        raise ValueError(f"history must be a TensorDict [t + 1] with t >= 0; got batch_size {list(history.batch_size)}.")
    if candidates.batch_dims != 2 or candidates.batch_size[1] < 1:
        raise ValueError(f"candidates must be a TensorDict [C, H] with H >= 1; got batch_size {list(candidates.batch_size)}.")
    # The recurrent state is what this computes from the history: not an input to supply.
    out_keys = [unravel_key(k) for k in predictor.out_keys]
    state_keys = {unravel_key(k[1:]) for k in out_keys if isinstance(k, tuple) and k[0] == "next"}
    signal_keys = [k for k in map(unravel_key, predictor.in_keys) if k != unravel_key(is_init_key) and k not in state_keys]
    in_keys = [k for k in signal_keys if k in candidates.keys(True)]
    missing = [k for k in signal_keys if k not in in_keys]
    if missing or any(k not in history.keys(True) for k in in_keys):
        raise ValueError(
            f"history and candidates must both hold the predictor's inputs {in_keys + missing}; "
            f"missing from candidates: {missing}, from history: {[k for k in in_keys if k not in history.keys(True)]}."
        )
    num = candidates.batch_size[0]
    past = history.select(*in_keys).unsqueeze(0).expand(num, *history.batch_size)
    sequence = torch.cat([past.contiguous(), candidates.select(*in_keys).contiguous()], dim=1)
    is_init = torch.zeros(*sequence.batch_size, 1, dtype=torch.bool)
    is_init[:, 0] = True
    sequence.set(is_init_key, is_init)
    with set_recurrent_mode(True):
        values = predictor(sequence).get(value_key)
    return values[:, -1].reshape(num).float()


def action_values(
    q_guide: TensorDictModuleBase,
    history: TensorDictBase,
    actions: torch.Tensor,
    *,
    action_key: NestedKey | None = None,
    value_key: NestedKey = "state_action_value",
    is_init_key: NestedKey = "is_init",
) -> torch.Tensor:
    """An action-conditioned guide's Q(h_t, a) for each of ``C`` candidate actions at the last history step.

    What :class:`~torchrl_tdqc.search.ValueGuidedPolicy` reads with ``selection="q"``: the
    guide run over the episode's steps ``0..t`` (one batched forward in TorchRL's recurrent
    mode, the state from zero at step 0), with candidate ``c`` as the action. No lookahead:
    the guide's recurrent state reads the history only
    (:class:`~torchrl_tdqc.modules.RecurrentQGuide`), so the candidate is placed at every
    step and only the value at step ``t`` is kept.

    Args:
        q_guide: a TensorDict module writing ``value_key`` ``[..., 1]`` from its history keys and
            ``action_key``.
        history: ``[t + 1]`` the guide's history inputs at steps ``0..t``.
        actions: ``[C, *action_shape]`` candidates (e.g. token ids ``[C, 1, D]``, or ``[C, D]``
            reshaped to the guide's ``action_shape`` when it has one).

    Keyword Args:
        action_key: where the guide reads the action; ``None``: its ``tensor_keys.action``.
        value_key, is_init_key: key names.

    Returns:
        ``[C]`` float: Q(h_t, a_c).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.modules import RecurrentQGuide
        >>> q = RecurrentQGuide(history_shape=(3,), action_shape=(2,), num_tokens=5, hidden_size=4)
        >>> q = q.set_keys(history="features", action="tokens")
        >>> history = TensorDict({"features": torch.randn(6, 3)}, [6])
        >>> action_values(q, history, torch.randint(5, (4, 2))).shape
        torch.Size([4])
    """
    if history.batch_dims != 1 or history.batch_size[0] < 1:
        raise ValueError(f"history must be a TensorDict [t + 1] with t >= 0; got batch_size {list(history.batch_size)}.")
    if action_key is None:
        keys = getattr(q_guide, "tensor_keys", None)
        if keys is None or not hasattr(keys, "action"):
            raise ValueError("q_guide has no tensor_keys.action: name the key it reads the candidate from (action_key=...).")
        action_key = keys.action
    action_key = unravel_key(action_key)
    shape = getattr(q_guide, "action_shape", None)
    num = actions.shape[0]
    if shape is not None:
        actions = actions.reshape(num, *shape)
    out_keys = [unravel_key(k) for k in q_guide.out_keys]
    state_keys = {unravel_key(k[1:]) for k in out_keys if isinstance(k, tuple) and k[0] == "next"}
    in_keys = [k for k in map(unravel_key, q_guide.in_keys)
               if k not in (unravel_key(is_init_key), action_key) and k not in state_keys]
    missing = [k for k in in_keys if k not in history.keys(True)]
    if missing:
        raise ValueError(f"history lacks the Q-guide's history inputs {missing} (it holds {sorted(map(str, history.keys(True)))}).")
    length = history.batch_size[0]
    sequence = history.select(*in_keys).unsqueeze(0).expand(num, length).contiguous()
    sequence.set(action_key, actions.unsqueeze(1).expand(num, length, *actions.shape[1:]).contiguous())
    is_init = torch.zeros(num, length, 1, dtype=torch.bool)
    is_init[:, 0] = True
    sequence.set(is_init_key, is_init)
    with set_recurrent_mode(True), torch.no_grad():
        values = q_guide(sequence).get(value_key)
    return values[:, -1].reshape(num).float()
