"""Value-guided test-time action search (paper Algorithm 3) as TensorDict policy modules.

A frozen success predictor steers a token policy: at each step the policy's candidate
actions are tried one step ahead in the simulator (save state, step, restore), the
policy is queried greedily at each resulting observation, and the candidate whose
continuation the predictor rates most likely to succeed is executed. When the
predictor is confident enough in the greedy action, the search is skipped and its
compute saved.

Everything here is env-agnostic: the simulator is reached only through a
``lookahead(td, actions) -> TensorDict`` callable supplied by the caller. With
``selection="q"`` it is not reached at all: an action-conditioned guide Q(h_t, a)
(:class:`~torchrl_tdqc.modules.RecurrentQGuide`) scores the candidates at the current
step, with zero simulator steps -- the mode a real robot, which has no simulator, can run.
"""
from __future__ import annotations

import math
from typing import Callable, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import GRUModule, LSTMModule, set_recurrent_mode
from torchrl.modules.vla import VLAWrapperBase

from torchrl_tdqc.modules.vla import VLATokenSignals, check_token_vla, token_signals

__all__ = [
    "Lookahead",
    "ValueGuidedPolicy",
    "SamplingTokenPolicy",
    "SELECTIONS",
    "candidate_tokens",
    "exact_outcome_scores",
]

#: Candidate selection rules of :class:`ValueGuidedPolicy` (``"q"``: the simulator-free Q-guide).
SELECTIONS = ("value", "entropy", "q")

#: What a Q-guide reads as its candidate action: the token ids or the decoded env action.
Q_CANDIDATES = ("tokens", "action")

Lookahead = Callable[[TensorDictBase, torch.Tensor], TensorDictBase]
"""``lookahead(td, actions) -> next_td``: ``td`` is the current step (batch ``[]``),
``actions`` is ``[M, A]``; the result is a TensorDict ``[M]`` with, for each candidate,
the observation keys the policy reads at the next step, exactly as the env would emit
them. A lookahead ``H`` steps deep (the candidate, then ``H - 1`` greedy steps) returns
``[M, H]`` instead, with ``"done"`` ``[M, H, 1]`` where a continuation ended early (the
entries after it are ignored). The simulator must be left exactly as it was."""


def _check_temperature(temperature: float, name: str = "temperature") -> float:
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)):
        raise TypeError(f"{name} must be a positive float; got {temperature!r}.")
    if not math.isfinite(temperature) or temperature <= 0:
        raise ValueError(f"{name} must be a finite float > 0; got {temperature!r}.")
    return float(temperature)


def _check_unbatched(td: TensorDictBase, owner: str) -> None:
    if td.batch_dims != 0:
        raise ValueError(
            f"{owner} acts on one simulator: expected a tensordict with batch_size [] "
            f"(a single, unbatched env), got batch_size {list(td.batch_size)}."
        )


def _sample_tokens(
    logits: torch.Tensor, num: int, temperature: float, generator: torch.Generator | None
) -> torch.Tensor:
    """Draw ``num`` token vectors from per-dimension categoricals.

    Args:
        logits: ``[D, K]``.

    Returns:
        int64 ``[num, D]``, each dimension sampled independently from
        ``softmax(logits / temperature)``.
    """
    probs = torch.softmax(logits.float() / temperature, dim=-1)
    return torch.multinomial(probs, num, replacement=True, generator=generator).T.contiguous()


def candidate_tokens(
    logits: torch.Tensor,
    num: int,
    temperature: float,
    *,
    generator: torch.Generator | None = None,
    include_greedy: bool = False,
    dedupe: bool = False,
) -> torch.Tensor:
    """The candidate token vectors of one searched step, as :class:`ValueGuidedPolicy` draws them.

    ``num`` vectors are sampled per dimension from ``softmax(logits / temperature)``;
    with ``include_greedy`` the first is replaced by the greedy (argmax) vector; with
    ``dedupe`` repeated vectors are dropped, keeping first occurrences in order (so the
    greedy vector stays first), and fewer than ``num`` may remain.

    Args:
        logits: ``[D, K]`` the policy's token logits at this step.

    Returns:
        int64 ``[M, D]``, ``M = num`` (``M <= num`` with ``dedupe``).

    Examples:
        >>> import torch
        >>> logits = torch.tensor([[5.0, 0.0], [0.0, 5.0]])
        >>> candidate_tokens(logits, 6, 0.1, include_greedy=True, dedupe=True).tolist()
        [[0, 1]]
    """
    if logits.dim() != 2:
        raise ValueError(f"candidate_tokens: logits must be [D, K]; got shape {tuple(logits.shape)}.")
    tokens = _sample_tokens(logits, num, temperature, generator)
    if include_greedy:
        tokens[0] = logits.argmax(-1)
    if dedupe:
        kept: dict[tuple[int, ...], int] = {}
        for i, row in enumerate(tokens.tolist()):
            kept.setdefault(tuple(row), i)
        tokens = tokens[sorted(kept.values())]
    return tokens


def exact_outcome_scores(values: torch.Tensor, *, succeeded: torch.Tensor, ended: torch.Tensor) -> torch.Tensor:
    """A guide's scores of looked-ahead candidates, with the outcomes the lookahead saw put in.

    A lookahead that reached success scores 1 and one that ended without success scores
    0: under the sparse terminal reward those are the exact values the guide estimates.
    The others keep the guide's score. :class:`ValueGuidedPolicy` scores its candidates
    this way, and the action-ranking diagnostic scores its probes the same way.

    Args:
        values: ``[M]`` the guide's P(success) at each candidate's last looked-ahead step.
        succeeded: ``[M]`` bool, the lookahead reached success.
        ended: ``[M]`` bool, the lookahead reached the end of the episode.

    Returns:
        ``[M]``, the dtype of ``values``.

    Examples:
        >>> import torch
        >>> exact_outcome_scores(torch.tensor([0.3, 0.6, 0.8]), succeeded=torch.tensor([True, False, False]),
        ...                      ended=torch.tensor([True, True, False]))
        tensor([1.0000, 0.0000, 0.8000])
    """
    return torch.where(succeeded, 1.0, torch.where(ended, 0.0, values)).to(values.dtype)


class _TokenVLA:
    """What the search needs from a token-head VLA: a greedy step, its logits, decoding.

    Any :class:`~torchrl.modules.vla.VLAWrapperBase` with a token head, chunk size 1 and
    an ``action_tokenizer`` works. It is run greedily (TorchRL's
    ``ExplorationType.DETERMINISTIC``) with its logits written; when it does not write
    the env action and the predictors' signals itself, a
    :class:`~torchrl_tdqc.modules.VLATokenSignals` after it does.

    When a token vector other than the greedy one is executed, the action, the tokens,
    the chunk, the chosen-token probabilities and the log-probabilities must describe
    that vector, while the distribution-level entries (top-K probs, entropy, features,
    logits) are action-independent and stay.
    """

    def __init__(
        self,
        policy: VLAWrapperBase,
        *,
        owner: str,
        top_k: int,
        action_key: NestedKey,
        entropy_key: NestedKey,
        chosen_token_probs_key: NestedKey,
    ) -> None:
        policy = check_token_vla(policy, owner)
        if not policy.return_logits:
            policy = policy.get_new_version(return_logits=True)
        self.vla = policy
        keys = policy.tensor_keys
        self.action_key = unravel_key(action_key)
        self.chosen_token_probs_key = unravel_key(chosen_token_probs_key)
        self.logits_key = unravel_key(keys.action_logits)
        self.tokens_key = unravel_key(keys.action_tokens)
        self.chunk_key = unravel_key(keys.action_chunk)
        self.log_probs_key = unravel_key(keys.log_probs) if policy.return_log_probs else None
        vla_out = [unravel_key(k) for k in policy.out_keys]
        wanted = [self.action_key, unravel_key(entropy_key), self.chosen_token_probs_key]
        self.signals = None
        if not all(key in vla_out for key in wanted):
            self.signals = VLATokenSignals.from_vla(
                policy, top_k=top_k, write_action=self.action_key not in vla_out
            ).set_keys(action=action_key, token_entropy=entropy_key, chosen_token_probs=chosen_token_probs_key)
        self.in_keys = [unravel_key(k) for k in policy.in_keys]
        extra = [] if self.signals is None else [k for k in self.signals.out_keys if k not in vla_out]
        self.out_keys = vla_out + extra

    def act(self, td: TensorDictBase) -> TensorDictBase:
        """The greedy step: the VLA (and its signals) on ``td``."""
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self.vla(td)
        return td if self.signals is None else self.signals(td)

    def logits(self, td: TensorDictBase) -> torch.Tensor:
        """``[..., D, V]``: the logits of the (only) chunk step, after :meth:`act`."""
        return td.get(self.logits_key)[..., 0, :, :]

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Actions ``[..., A]`` for tokens ``[..., D]``."""
        return self.vla.action_tokenizer.decode(tokens)

    def write(self, td: TensorDictBase, tokens: torch.Tensor, logits: torch.Tensor) -> None:
        """Makes ``td`` describe the executed ``tokens`` ``[D]`` (``logits``: ``[D, V]`` at this step)."""
        action = self.decode(tokens)
        greedy_action = td.get(self.action_key)
        td.set(self.action_key, action.to(greedy_action.dtype).reshape(greedy_action.shape))
        all_tokens = td.get(self.tokens_key).clone()
        all_tokens[..., 0, :] = tokens.to(all_tokens.dtype)
        td.set(self.tokens_key, all_tokens)
        chunk = td.get(self.chunk_key, None)
        if chunk is not None:
            chunk = chunk.clone()
            chunk[..., 0, :] = action.to(chunk.dtype)
            td.set(self.chunk_key, chunk)
        if self.chosen_token_probs_key in td.keys(True):
            chosen = token_signals(logits, tokens, top_k=1).chosen_token_probs
            td.set(self.chosen_token_probs_key, chosen.to(td.get(self.chosen_token_probs_key).dtype))
        if self.log_probs_key is not None:
            self.vla.log_prob(td)


def _require_inputs(td: TensorDictBase, keys: list, state_keys: list, name: str, owner: str) -> None:
    """Refuses ``td`` without every one of ``keys``, naming the transform that provides a missing state."""
    missing = [k for k in keys if k not in td.keys(True)]
    if missing:
        hint = (
            f" Recurrent state keys come from the {owner}'s make_tensordict_primer() "
            "and 'is_init' from an InitTracker on the env."
            if any(k in state_keys or k == "is_init" for k in missing)
            else ""
        )
        raise ValueError(f"{name} input keys {missing} missing from the tensordict.{hint}")


class ValueGuidedPolicy(TensorDictModuleBase):
    """Value-guided test-time action search (Algorithm 3 of the TDQC paper).

    At each step:

    1. the wrapped token policy acts greedily on the current observation, and the frozen
       predictor scores the step (``"state_value"`` = P(success); predicted failure is
       ``1 - state_value``);
    2. if ``threshold`` is not ``None`` and the predicted failure is ``<= threshold``,
       the greedy action is executed (no search);
    3. otherwise ``num_candidates`` (M) token vectors are sampled at ``temperature``
       from the policy's logits, each is tried one step ahead with ``lookahead``, the
       policy is queried greedily at each of the M next observations (one batched
       forward), and each candidate is scored (one batched forward):

       - ``selection="value"``: the predictor's ``"state_value"`` at the next step,
         advanced from a copy of its current recurrent state;
       - ``selection="entropy"`` (the paper's "probs entropy" baseline): minus the
         policy's mean token entropy at the next observation;

       the best-scoring candidate is executed (ties: the first).

    With ``selection="q"`` (simulator-free) step 3 has no lookahead: the ``q_guide``
    scores the M candidates at the current step, Q(h_t, a_m) = P(success | history, take
    a_m now), in one call on a batch ``[M]`` of the current history (its recurrent state
    copied) with the M candidate actions; ``lookahead`` is never called and
    ``"extra_sim_steps"`` is 0. The threshold reads the ``predictor``'s ``"state_value"``
    when one is given, else the Q-guide's value of the greedy action (the value of acting
    greedily now). The Q-guide's recurrent state is carried in the tensordict like the
    predictor's (its ``make_tensordict_primer()`` on the env), advanced on the executed
    action, and its Q of the executed action is written at ``q_value_key``.

    The policy's and the predictor's forwards at the executed candidate's next observation
    are kept and serve as step 1 of the next call when its inputs are exactly those (the
    same observation, recurrent state and ``"is_init"``), so after the first step a searched
    step runs the policy once and the predictor once, each batched over the M candidates.

    The lookahead may also look ``H`` steps deep (the candidate, then ``H - 1`` greedy
    steps), returning ``[M, H]``: the predictor is then advanced through the ``H`` steps
    and read at the last one (or at the first step whose ``"done"`` is set, when the
    lookahead reports one), and every looked-ahead step up to there counts in
    ``"extra_sim_steps"``. The policy runs once over all ``M x H`` looked-ahead steps; a
    predictor whose state is carried by one TorchRL ``GRUModule``/``LSTMModule`` reads steps
    ``2..H`` as one sequence in ``set_recurrent_mode(True)`` (other recurrent predictors:
    one call per step).

    A recurrent predictor (TorchRL ``GRUModule``/``LSTMModule`` conventions: reads
    ``"is_init"`` and its state keys, writes ``("next", <state>)``) advances its state
    in the tensordict on the executed step only: the candidates are scored from a copy,
    so lookahead never leaks into the history. The env needs the predictor's
    ``make_tensordict_primer()`` and an ``InitTracker`` for the state to be carried.
    The current step's predictor input is the policy's greedy forward at this step;
    token-distribution keys (``"token_probs"``, ``"token_entropy"``, ``"features"``)
    do not depend on the executed action, so the history is exact for predictors that
    read them. Predictors that read ``"chosen_token_probs"`` see the greedy tokens' here.

    Args:
        (keyword only)
        policy: any token-head :class:`~torchrl.modules.vla.VLAWrapperBase` with
            ``chunk_size=1`` and an ``action_tokenizer`` (e.g. ``TinyVLA(action_head="tokens",
            chunk_size=1, output_mode="both", action_tokenizer=...)``). It is run greedily
            (``set_exploration_type(ExplorationType.DETERMINISTIC)``) with its logits
            (``return_logits=True`` is set on a shallow copy if needed); the env action and
            the predictors' signals (:class:`~torchrl_tdqc.modules.VLATokenSignals`) are
            written after it unless the VLA writes them itself. Its keys are its own
            (``policy.set_keys(...)``).
        lookahead: ``lookahead(td, actions [M, A]) -> TensorDict [M]`` of next
            observations, the simulator left exactly as before (see :data:`Lookahead`).
            Required except with ``selection="q"``, which never calls it.
        predictor: a frozen TensorDict module writing ``value_key`` ``[..., 1]`` in
            (0, 1). Required for ``selection="value"`` and for a ``threshold``.
        num_candidates: M >= 1. Default 10 (the paper).
        temperature: candidate sampling temperature tau > 0. Default 1.5 (the paper).
        threshold: search only when ``1 - state_value > threshold``; ``None`` searches
            at every step. Default ``None``.
        selection: ``"value"``, ``"entropy"`` or ``"q"`` (the simulator-free Q-guide).
        include_greedy: make the greedy action the first of the M candidates (M - 1
            are sampled), so the search departs from the greedy policy only when another
            candidate scores strictly higher. Default ``False`` (the paper: all M sampled).
        dedupe: drop repeated candidate token vectors before the lookahead (fewer than M
            may be tried; see :func:`candidate_tokens`). Default ``False``.
        margin: with ``include_greedy``, leave the greedy action only for a candidate
            whose score exceeds the greedy one's by more than ``margin`` (for value
            selection, a difference of predicted P(success)). A guide's small score
            differences are mostly noise, and every departure from the greedy policy is
            taken at the next step too, so near-ties should stay greedy. Default ``0.0``
            (strictly higher wins).
        search_until_step: search only while the step count (``step_count_key``, a
            TorchRL ``StepCounter``'s) is ``<= search_until_step``; ``None``: at every step.
        search_every: search only at steps whose step count is a multiple of
            ``search_every`` (0, k, 2k, ...); the steps between are greedy. A deep
            lookahead costs ``M x H`` simulator steps, so searching every step is rarely
            worth it. Default 1 (every step).
        generator: optional ``torch.Generator`` for candidate sampling (else the global
            RNG, which ``torch.manual_seed`` fixes).
        top_k: probabilities kept in ``"token_probs"`` when the signals are derived here.
            Default 10.
        success_key: where the lookahead says the task succeeded (``None``: never read).
            A value-selected candidate whose looked-ahead steps reach success scores 1,
            and one whose lookahead ends (``done_key``) without success scores 0, instead
            of the guide's estimate: those outcomes are exact. This is the sparse
            terminal reward the guide's value estimates; it matters once the lookahead is
            deep enough to reach the end of the task. Default ``"success"``; a lookahead
            that does not write it leaves the scores as the guide's.
        q_guide: for ``selection="q"`` (only), a frozen action-conditioned TensorDict module
            writing ``q_value_key`` ``[..., 1]`` = P(success | history, action), e.g. a
            trained :class:`~torchrl_tdqc.modules.RecurrentQGuide`. It reads its history
            keys from the step (the policy's outputs, ``"is_init"``, its recurrent state)
            and the candidate at ``q_action_key``.
        q_value_key: what the Q-guide writes. Default ``"state_action_value"``.
        q_action_key: where the Q-guide reads the candidate action; ``None`` (default): its
            ``tensor_keys.action``.
        q_candidates: ``"tokens"`` (int64 token ids ``[M, D]``) or ``"action"`` (the decoded
            env actions ``[M, A]``); reshaped to the guide's ``action_shape`` when it has one
            (``[M, 1, D]`` for a VLA's ``("vla_action", "tokens")``). ``None`` (default):
            ``"tokens"`` for a guide with ``num_tokens`` set, ``"action"`` for one with
            ``num_tokens=None``; a guide without that attribute needs it named.
        value_key, entropy_key, action_key, chosen_token_probs_key, searched_key, extra_sim_steps_key, step_count_key, done_key:
            key names.

    Reads: the policy's and the predictor's in-keys (e.g. ``"observation"``,
    ``"task_onehot"``, ``"is_init"``, ``"recurrent_state"``).

    Writes (batch ``[]``): the policy's outputs (``"action"`` ``[A]`` replaced by the
    executed candidate's, with ``("vla_action", "tokens")`` ``[1, D]``,
    ``("vla_action", "chunk")``, ``("vla_action", "log_probs")`` and
    ``"chosen_token_probs"`` ``[D]`` to match), the predictor's outputs for the
    executed step (``"state_value"`` ``[1]``, ``("next", <state>)``), with ``selection="q"``
    the Q-guide's (``"state_action_value"`` ``[1]`` of the executed action, ``("next",
    <its state>)``), ``"searched"`` bool ``[1]`` and ``"extra_sim_steps"`` int64 ``[1]``
    (the looked-ahead steps: M for a one-step lookahead when searched, else 0; always 0
    with ``selection="q"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from torchrl.modules.vla import VLAWrapperBase
        >>> class Policy(VLAWrapperBase):  # a linear token head on "observation"
        ...     def __init__(self):
        ...         super().__init__(input_mode="preprocessed", observation_key="observation",
        ...                          action_dim=2, chunk_size=1, action_head="tokens", vocab_size=5,
        ...                          output_mode="both", return_logits=True,
        ...                          action_tokenizer=UniformActionTokenizer(5, low=-1.0, high=1.0))
        ...         self.head = torch.nn.Linear(2, 2 * 5)
        ...     def _predict(self, td):
        ...         return self.head(td["observation"])
        >>> def lookahead(td, actions):  # a simulator where next obs = obs + action
        ...     return TensorDict({"observation": td["observation"] + actions}, [actions.shape[0]])
        >>> predictor = TensorDictModule(
        ...     lambda obs: torch.sigmoid(-obs.norm(dim=-1, keepdim=True)),
        ...     ["observation"], ["state_value"])
        >>> search = ValueGuidedPolicy(policy=Policy(), lookahead=lookahead, predictor=predictor,
        ...                            num_candidates=4, temperature=1.5, top_k=3)
        >>> out = search(TensorDict({"observation": torch.ones(2)}, []))
        >>> out["searched"], out["extra_sim_steps"]
        (tensor([True]), tensor([4]))

        Simulator-free, with an action-conditioned guide that prefers small first action
        components (no lookahead: nothing is simulated):

        >>> q_guide = TensorDictModule(
        ...     lambda a: torch.sigmoid(-3.0 * a[..., :1]), ["action"], ["state_action_value"])
        >>> q_search = ValueGuidedPolicy(policy=Policy(), q_guide=q_guide, selection="q",
        ...                              q_action_key="action", q_candidates="action", num_candidates=4, top_k=3)
        >>> out = q_search(TensorDict({"observation": torch.ones(2)}, []))
        >>> out["searched"], out["extra_sim_steps"], out["state_action_value"].shape
        (tensor([True]), tensor([0]), torch.Size([1]))
    """

    def __init__(
        self,
        *,
        policy: VLAWrapperBase,
        lookahead: Lookahead | None = None,
        predictor: TensorDictModuleBase | None = None,
        num_candidates: int = 10,
        temperature: float = 1.5,
        threshold: float | None = None,
        selection: str = "value",
        include_greedy: bool = False,
        dedupe: bool = False,
        margin: float = 0.0,
        search_until_step: int | None = None,
        search_every: int = 1,
        generator: torch.Generator | None = None,
        top_k: int = 10,
        value_key: NestedKey = "state_value",
        entropy_key: NestedKey = "token_entropy",
        action_key: NestedKey = "action",
        chosen_token_probs_key: NestedKey = "chosen_token_probs",
        searched_key: NestedKey = "searched",
        extra_sim_steps_key: NestedKey = "extra_sim_steps",
        step_count_key: NestedKey = "step_count",
        done_key: NestedKey = "done",
        success_key: NestedKey | None = "success",
        q_guide: TensorDictModuleBase | None = None,
        q_value_key: NestedKey = "state_action_value",
        q_action_key: NestedKey | None = None,
        q_candidates: Literal["tokens", "action"] | None = None,
    ) -> None:
        super().__init__()
        vla = _TokenVLA(
            policy,
            owner=type(self).__name__,
            top_k=top_k,
            action_key=action_key,
            entropy_key=entropy_key,
            chosen_token_probs_key=chosen_token_probs_key,
        )
        if search_until_step is not None and (
            isinstance(search_until_step, bool) or not isinstance(search_until_step, int) or search_until_step < 0
        ):
            raise ValueError(f"search_until_step must be an int >= 0 or None; got {search_until_step!r}.")
        if isinstance(search_every, bool) or not isinstance(search_every, int) or search_every < 1:
            raise ValueError(f"search_every must be an int >= 1; got {search_every!r}.")
        # the Q-guide needs no simulator: its lookahead may be absent (and is never called)
        if not callable(lookahead) and not (lookahead is None and selection == "q"):
            raise TypeError(f"lookahead must be callable (td, actions) -> TensorDict; got {lookahead!r}.")
        if isinstance(num_candidates, bool) or not isinstance(num_candidates, int):
            raise TypeError(f"num_candidates must be an int >= 1; got {num_candidates!r}.")
        if num_candidates < 1:
            raise ValueError(f"num_candidates (M) must be >= 1; got {num_candidates}.")
        self.temperature = _check_temperature(temperature)
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite float >= 0; got {margin!r}.")
        if margin > 0 and not include_greedy:
            raise ValueError(
                f"margin={margin} is measured against the greedy candidate: it needs include_greedy=True."
            )
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}; got {selection!r}.")
        if threshold is not None:
            if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or math.isnan(threshold):
                raise ValueError(f"threshold must be a float (failure level) or None; got {threshold!r}.")
            threshold = float(threshold)
        self.value_key = unravel_key(value_key)
        if predictor is None and (selection == "value" or (threshold is not None and selection != "q")):
            raise ValueError(
                f"a predictor is required for selection='value' or a threshold "
                f"(got selection={selection!r}, threshold={threshold!r}, predictor=None)."
            )
        self._state_keys: list[NestedKey] = []
        self._sequence_predictor = False
        if predictor is not None:
            out_keys = [unravel_key(k) for k in getattr(predictor, "out_keys", ())]
            if self.value_key not in out_keys:
                raise ValueError(
                    f"predictor must write {self.value_key!r} (P(success)); its out_keys are {out_keys}."
                )
            # TorchRL recurrent modules write their next state under ("next", key) and
            # read it back under key: those are the state entries to copy for candidates.
            self._state_keys = [
                unravel_key(k[1:]) for k in out_keys if isinstance(k, tuple) and k[0] == "next"
            ]
            self._predictor_in_keys = [unravel_key(k) for k in predictor.in_keys]
            rnns = [m for m in predictor.modules() if isinstance(m, (GRUModule, LSTMModule))]
            rnn_states = [unravel_key(k[1:]) for m in rnns for k in m.out_keys if isinstance(k, tuple) and k[0] == "next"]
            # One TorchRL recurrent module carrying all the state: a deep lookahead's steps can
            # then be scored as one sequence (recurrent mode) rather than one call per step.
            self._sequence_predictor = len(rnns) == 1 and sorted(map(str, rnn_states)) == sorted(
                map(str, self._state_keys)
            )
            # Only P(success) and the carried state go back into the step: intermediate
            # activations would bloat every collected batch.
            self._predictor_out_keys = [self.value_key] + [
                unravel_key(("next", k)) for k in self._state_keys
            ]

        self._setup_q_guide(vla, q_guide, selection, q_value_key, q_action_key, q_candidates)
        self._vla = vla
        self._next_step: tuple[TensorDictBase, TensorDictBase] | None = None
        self.policy = vla.vla
        self.predictor = predictor
        self.lookahead = lookahead
        self.num_candidates = num_candidates
        self.threshold = threshold
        self.selection = selection
        self.include_greedy = bool(include_greedy)
        self.dedupe = bool(dedupe)
        self.margin = float(margin)
        self.search_until_step = search_until_step
        self.search_every = search_every
        self.step_count_key = unravel_key(step_count_key)
        self.done_key = unravel_key(done_key)
        self.success_key = None if success_key is None else unravel_key(success_key)
        self.generator = generator
        self.entropy_key = unravel_key(entropy_key)
        self.searched_key = unravel_key(searched_key)
        self.extra_sim_steps_key = unravel_key(extra_sim_steps_key)
        self._policy_in_keys = vla.in_keys
        in_keys = list(vla.in_keys)
        out_keys = list(vla.out_keys)
        if predictor is not None:
            in_keys += [k for k in self._predictor_in_keys if k not in in_keys and k not in vla.out_keys]
            out_keys += [k for k in self._predictor_out_keys if k not in out_keys]
        if q_guide is not None:
            in_keys += [k for k in self._q_in_keys if k not in in_keys and k not in vla.out_keys]
            out_keys += [k for k in self._q_out_keys if k not in out_keys]
        if (search_until_step is not None or search_every > 1) and self.step_count_key not in in_keys:
            in_keys.append(self.step_count_key)
        out_keys += [self.searched_key, self.extra_sim_steps_key]
        self.in_keys = in_keys
        self.out_keys = out_keys

    def _setup_q_guide(
        self,
        vla: _TokenVLA,
        q_guide: TensorDictModuleBase | None,
        selection: str,
        q_value_key: NestedKey,
        q_action_key: NestedKey | None,
        q_candidates: str | None,
    ) -> None:
        """Checks the Q-guide against the policy and sets its keys (``selection="q"`` only)."""
        self.q_guide = q_guide
        self.q_value_key = unravel_key(q_value_key)
        self._q_state_keys: list[NestedKey] = []
        self._q_in_keys: list[NestedKey] = []
        self._q_out_keys: list[NestedKey] = []
        self.q_action_key = None
        self.q_candidates = None
        self._q_action_shape: tuple[int, ...] | None = None
        if selection == "q" and q_guide is None:
            raise ValueError("selection='q' scores the candidates with a Q-guide: pass q_guide=... (e.g. a RecurrentQGuide).")
        if q_guide is None:
            return
        if selection != "q":
            # it would be silently ignored: the lookahead modes score next states, not actions
            raise ValueError(f"q_guide is read by selection='q' only; got selection={selection!r}.")
        out_keys = [unravel_key(k) for k in getattr(q_guide, "out_keys", ())]
        if self.q_value_key not in out_keys:
            raise ValueError(
                f"q_guide must write {self.q_value_key!r} (P(success | history, action)); its out_keys are "
                f"{out_keys} (see q_value_key)."
            )
        if q_action_key is None:
            keys = getattr(q_guide, "tensor_keys", None)
            if keys is None or not hasattr(keys, "action"):
                raise ValueError(
                    "q_guide has no tensor_keys.action: name the key it reads the candidate action from (q_action_key=...)."
                )
            q_action_key = keys.action
        self.q_action_key = unravel_key(q_action_key)
        in_keys = [unravel_key(k) for k in q_guide.in_keys]
        if self.q_action_key not in in_keys:
            raise ValueError(f"q_guide does not read q_action_key={self.q_action_key!r}; its in_keys are {in_keys}.")
        if q_candidates is None:
            if not hasattr(q_guide, "num_tokens"):
                raise ValueError(
                    f"q_guide has no num_tokens attribute: say what it reads as a candidate, q_candidates='tokens' "
                    f"(token ids [M, D]) or 'action' (env actions [M, A]); one of {Q_CANDIDATES}."
                )
            q_candidates = "action" if q_guide.num_tokens is None else "tokens"
        if q_candidates not in Q_CANDIDATES:
            raise ValueError(f"q_candidates must be one of {Q_CANDIDATES} or None; got {q_candidates!r}.")
        self.q_candidates = q_candidates
        # A guide that declares its action layout must match the policy's candidates: found
        # here rather than as a reshape error at the first searched step.
        shape = getattr(q_guide, "action_shape", None)
        self._q_action_shape = None if shape is None else tuple(shape)
        if shape is not None and math.prod(shape) != vla.vla.action_dim:
            raise ValueError(
                f"q_guide's action_shape {tuple(shape)} holds {math.prod(shape)} entries; the policy's candidates "
                f"have {vla.vla.action_dim} ({'token ids' if q_candidates == 'tokens' else 'action dims'})."
            )
        num_tokens = getattr(q_guide, "num_tokens", None)
        if q_candidates == "tokens" and num_tokens is not None and num_tokens != vla.vla.vocab_size:
            raise ValueError(
                f"q_guide's num_tokens={num_tokens} differs from the policy's vocab_size={vla.vla.vocab_size}."
            )
        self._q_state_keys = [unravel_key(k[1:]) for k in out_keys if isinstance(k, tuple) and k[0] == "next"]
        clash = [k for k in self._q_state_keys if k in self._state_keys]
        if clash:
            raise ValueError(
                f"the predictor and the q_guide both carry recurrent state at {clash}: give the Q-guide its own "
                "recurrent_state_key."
            )
        # the candidate is written by the search: not an input of the step
        self._q_in_keys = [k for k in in_keys if k != self.q_action_key]
        self._q_out_keys = [self.q_value_key] + [unravel_key(("next", k)) for k in self._q_state_keys]

    def _q_values(self, td: TensorDictBase, tokens: torch.Tensor) -> TensorDictBase:
        """The Q-guide's outputs ``[N]`` for the ``N`` token vectors ``tokens`` ``[N, D]`` at step ``td``.

        One call on ``N`` copies of the step's history (inputs and recurrent state), each with
        its candidate at ``q_action_key``: no simulator step.
        """
        _require_inputs(td, self._q_in_keys, self._q_state_keys, "q_guide", "Q-guide")
        num = tokens.shape[0]
        candidates = tokens if self.q_candidates == "tokens" else self._vla.decode(tokens)
        if self._q_action_shape is not None:
            candidates = candidates.reshape(num, *self._q_action_shape)
        step = td.select(*self._q_in_keys).expand(num).clone()
        step.set(self.q_action_key, candidates)
        return self.q_guide(step)

    def _q_step(self, tensordict: TensorDictBase) -> tuple[bool, TensorDictBase]:
        """A simulator-free step on ``tensordict`` (the policy's greedy forward done): whether it
        searched, and the Q-guide's outputs (batch ``[]``) for the action it executes."""
        def greedy_q() -> TensorDictBase:
            # the policy's greedy tokens [1, D] (chunk step 0), as one candidate
            return self._q_values(tensordict, tensordict.get(self._vla.tokens_key)[..., 0, :].reshape(1, -1))[0]

        greedy = None
        value = None
        if self.predictor is not None:
            value = tensordict.get(self.value_key)
        elif self.threshold is not None:
            # no state-value predictor: the failure predicted for acting greedily now
            greedy = greedy_q()
            value = greedy.get(self.q_value_key)
        if not self._search_needed(tensordict, value):
            return False, greedy if greedy is not None else greedy_q()
        logits = self._vla.logits(tensordict)
        tokens = candidate_tokens(
            logits, self.num_candidates, self.temperature, generator=self.generator,
            include_greedy=self.include_greedy, dedupe=self.dedupe,
        )
        out = self._q_values(tensordict, tokens)
        scores = out.get(self.q_value_key).reshape(len(tokens))
        best = int(torch.argmax(scores))
        if self.include_greedy and float(scores[best] - scores[0]) <= self.margin:
            best = 0  # the greedy candidate (candidate_tokens keeps it first)
        self._vla.write(tensordict, tokens[best], logits)
        return True, out[best]

    def _predict(self, td: TensorDictBase) -> TensorDictBase:
        """Run the predictor on a copy holding only its inputs (it writes intermediates)."""
        _require_inputs(td, self._predictor_in_keys, self._state_keys, "predictor", "predictor")
        return self.predictor(td.select(*self._predictor_in_keys))

    def _search_needed(self, td: TensorDictBase, value: torch.Tensor | None) -> bool:
        if self.search_until_step is not None or self.search_every > 1:
            step = td.get(self.step_count_key, None)
            if step is None:
                raise ValueError(
                    f"search_until_step and search_every need the step count {self.step_count_key!r} in the "
                    f"tensordict (a TorchRL StepCounter on the env)."
                )
            step = int(step.reshape(-1)[0])
            if self.search_until_step is not None and step > self.search_until_step:
                return False
            if step % self.search_every:
                return False
        if self.threshold is None or value is None:
            return True
        failure = 1.0 - float(value.reshape(-1)[0])
        return failure > self.threshold

    def _last_steps(self, candidates: TensorDictBase) -> torch.Tensor:
        """Per candidate of ``[M, H]``, the index of its last looked-ahead step ``[M]``."""
        num, depth = candidates.batch_size
        done = candidates.get(self.done_key, None)
        if done is None or depth == 1:
            return torch.full((num,), depth - 1, dtype=torch.int64)
        done = done.reshape(num, depth).bool().clone()
        done[:, -1] = True
        return done.int().argmax(-1)

    def _candidate_scores(
        self, td: TensorDictBase, predicted: TensorDictBase | None, candidates: TensorDictBase, last: torch.Tensor
    ) -> tuple[torch.Tensor, TensorDictBase, TensorDictBase | None]:
        """Score the M looked-ahead candidates ``[M, H]``, ``[M]``; higher is better.

        Also returns the policy's and the predictor's outputs ``[M]`` at each candidate's
        first looked-ahead step (the predictor's is ``None`` for entropy selection).
        """
        num, depth = candidates.batch_size
        rows = torch.arange(num)
        if self.selection == "entropy":
            final = self._vla.act(candidates[rows, last])
            first = final if depth == 1 else self._vla.act(candidates[:, 0])
            return -final.get(self.entropy_key).float().mean(-1), first, None
        # The policy is stateless: one forward over all M x H looked-ahead steps.
        acted = self._vla.act(candidates.reshape(num * depth)).reshape(num, depth)
        acted.set("is_init", torch.zeros(num, depth, 1, dtype=torch.bool))  # the candidates continue the episode
        if not self._state_keys:
            out = self._predict(acted.reshape(num * depth)).reshape(num, depth)
            values = out.get(self.value_key).reshape(num, depth)
            first = (acted[:, 0], out[:, 0])
            return self._terminal_outcomes(candidates, last, values[rows, last]), *first
        states = {key: predicted.get(unravel_key(("next", key))) for key in self._state_keys}
        states = {key: state.expand(num, *state.shape).clone() for key, state in states.items()}
        step = acted[:, 0].clone()
        step.update(states)
        out = self._predict(step)
        first = (step, out)
        values = [out.get(self.value_key).reshape(num, 1)]
        states = {key: out.get(unravel_key(("next", key))) for key in self._state_keys}
        if depth > 1 and self._sequence_predictor:
            # TorchRL's recurrent modules take a [M, H - 1] sequence at once in recurrent mode,
            # starting from the state at its first step: one call instead of H - 1.
            rest = acted[:, 1:].clone()
            for key, state in states.items():
                rest.set(key, state.unsqueeze(1).expand(num, depth - 1, *state.shape[1:]))
            with set_recurrent_mode(True):
                values.append(self._predict(rest).get(self.value_key).reshape(num, depth - 1))
        else:
            for h in range(1, depth):
                step = acted[:, h].clone()
                step.update(states)
                out = self._predict(step)
                values.append(out.get(self.value_key).reshape(num, 1))
                states = {key: out.get(unravel_key(("next", key))) for key in self._state_keys}
        values = torch.cat(values, -1)
        return self._terminal_outcomes(candidates, last, values[rows, last]), *first

    def _terminal_outcomes(self, candidates: TensorDictBase, last: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``values`` ``[M]`` with each candidate whose lookahead ended replaced by its exact 0/1 outcome."""
        keys = candidates.keys(True)
        if self.success_key is None or self.success_key not in keys or self.done_key not in keys:
            return values
        num, depth = candidates.batch_size
        rows = torch.arange(num)
        ended = candidates.get(self.done_key).reshape(num, depth)[rows, last].bool()
        looked = torch.arange(depth) <= last.unsqueeze(-1)
        success = ((candidates.get(self.success_key).reshape(num, depth) > 0) & looked).any(-1)
        return exact_outcome_scores(values, succeeded=success, ended=ended)

    def _remember_next_step(self, policy_out: TensorDictBase, predictor_out: TensorDictBase | None) -> None:
        """Keeps the executed candidate's next-step forwards, with the inputs they were computed from.

        The executed candidate's first looked-ahead step is the env's next step, where the
        policy and the predictor would otherwise run again on the same inputs (the policy
        and the predictor are functions of their in-keys).
        """
        input_keys = list(self._policy_in_keys)
        outputs = policy_out.select(*self._vla.out_keys, strict=False)
        if predictor_out is not None:
            input_keys += [k for k in self._predictor_in_keys if k not in self._vla.out_keys and k not in input_keys]
            outputs.update(predictor_out.select(*self._predictor_out_keys))
        self._next_step = (policy_out.select(*input_keys), outputs)

    def _recall_next_step(self, td: TensorDictBase) -> TensorDictBase | None:
        """The outputs kept by :meth:`_remember_next_step` if ``td`` holds exactly their inputs, else ``None``."""
        kept, self._next_step = self._next_step, None
        if kept is None:
            return None
        inputs, outputs = kept
        for key, value in inputs.items(True, True):
            current = td.get(key, None)
            if current is None or current.shape != value.shape or not torch.equal(current, value):
                return None
        return outputs

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _check_unbatched(tensordict, type(self).__name__)
        kept = self._recall_next_step(tensordict)
        predicted = None
        if kept is not None:
            # Computed by the last searched step's lookahead from exactly these inputs.
            tensordict.update(kept)
            if self.predictor is not None:
                predicted = kept.select(*self._predictor_out_keys)
        else:
            tensordict = self._vla.act(tensordict)
            if self.predictor is not None:
                predicted = self._predict(tensordict)
                tensordict.update(predicted.select(*self._predictor_out_keys))
        if self.selection == "q":
            search, executed = self._q_step(tensordict)
            tensordict.update(executed.select(*self._q_out_keys))
            tensordict.set(self.searched_key, torch.tensor([search]))
            tensordict.set(self.extra_sim_steps_key, torch.zeros(1, dtype=torch.int64))  # no simulator
            return tensordict
        search = self._search_needed(tensordict, None if predicted is None else predicted.get(self.value_key))
        extra_steps = 0
        if search:
            logits = self._vla.logits(tensordict)
            tokens = candidate_tokens(
                logits, self.num_candidates, self.temperature, generator=self.generator,
                include_greedy=self.include_greedy, dedupe=self.dedupe,
            )
            actions = self._vla.decode(tokens)
            candidates = self.lookahead(tensordict, actions)
            self._check_candidates(candidates, len(tokens))
            if candidates.batch_dims == 1:
                candidates = candidates.unsqueeze(1)
            last = self._last_steps(candidates)
            scores, policy_out, predictor_out = self._candidate_scores(tensordict, predicted, candidates, last)
            best = int(torch.argmax(scores))
            if self.include_greedy and float(scores[best] - scores[0]) <= self.margin:
                best = 0  # the greedy candidate (candidate_tokens keeps it first)
            self._vla.write(tensordict, tokens[best], logits)
            self._remember_next_step(policy_out[best], None if predictor_out is None else predictor_out[best])
            extra_steps = int((last + 1).sum())
        tensordict.set(self.searched_key, torch.tensor([search]))
        tensordict.set(self.extra_sim_steps_key, torch.tensor([extra_steps], dtype=torch.int64))
        return tensordict

    def _check_candidates(self, candidates: TensorDictBase, num: int) -> None:
        if not isinstance(candidates, TensorDictBase) or candidates.batch_dims not in (1, 2) or (
            candidates.batch_size[0] != num
        ):
            found = (
                f"batch_size {list(candidates.batch_size)}"
                if isinstance(candidates, TensorDictBase)
                else type(candidates).__name__
            )
            raise ValueError(
                f"lookahead must return a TensorDict with batch_size [{num}] (one next observation per "
                f"candidate) or [{num}, H] (H looked-ahead steps per candidate); got {found}."
            )
        missing = [k for k in self._policy_in_keys if k not in candidates.keys(True)]
        if missing:
            raise ValueError(f"lookahead output lacks the policy's input keys {missing}.")


class SamplingTokenPolicy(TensorDictModuleBase):
    """A token VLA acting by plain temperature sampling (or greedily), no search.

    The search experiment's unguided baselines: it writes the same
    ``"searched"`` (always False) and ``"extra_sim_steps"`` (always 0) entries as
    :class:`ValueGuidedPolicy`, so every method is read by the same code. The VLA's
    greedy forward supplies its usual outputs; with a temperature, the executed
    tokens are then drawn from ``softmax(logits / temperature)`` per dimension with
    this module's own ``generator`` (so each baseline's draws are reproducible whatever
    else uses the global RNG), and the action, tokens, chunk, log-probs and
    ``"chosen_token_probs"`` rewritten to match.

    Args:
        (keyword only)
        policy: a token-head VLA (see :class:`ValueGuidedPolicy`).
        temperature: ``None`` for greedy argmax, else a float > 0.
        generator: optional ``torch.Generator`` for sampling.
        top_k: probabilities kept in ``"token_probs"`` when the signals are derived here.
        action_key, entropy_key, chosen_token_probs_key, searched_key, extra_sim_steps_key:
            key names.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from torchrl.modules.vla import VLAWrapperBase
        >>> class Policy(VLAWrapperBase):  # a linear token head on "observation"
        ...     def __init__(self):
        ...         super().__init__(input_mode="preprocessed", observation_key="observation",
        ...                          action_dim=2, chunk_size=1, action_head="tokens", vocab_size=5,
        ...                          output_mode="both", return_logits=True,
        ...                          action_tokenizer=UniformActionTokenizer(5, low=-1.0, high=1.0))
        ...         self.head = torch.nn.Linear(2, 2 * 5)
        ...     def _predict(self, td):
        ...         return self.head(td["observation"])
        >>> sampler = SamplingTokenPolicy(policy=Policy(), temperature=1.5, top_k=3)
        >>> out = sampler(TensorDict({"observation": torch.ones(2)}, []))
        >>> out["action"].shape, out["extra_sim_steps"]
        (torch.Size([2]), tensor([0]))
    """

    def __init__(
        self,
        *,
        policy: VLAWrapperBase,
        temperature: float | None = None,
        generator: torch.Generator | None = None,
        top_k: int = 10,
        action_key: NestedKey = "action",
        entropy_key: NestedKey = "token_entropy",
        chosen_token_probs_key: NestedKey = "chosen_token_probs",
        searched_key: NestedKey = "searched",
        extra_sim_steps_key: NestedKey = "extra_sim_steps",
    ) -> None:
        super().__init__()
        self._vla = _TokenVLA(
            policy,
            owner=type(self).__name__,
            top_k=top_k,
            action_key=action_key,
            entropy_key=entropy_key,
            chosen_token_probs_key=chosen_token_probs_key,
        )
        self.temperature = None if temperature is None else _check_temperature(temperature)
        self.policy = self._vla.vla
        self.generator = generator
        self.searched_key = unravel_key(searched_key)
        self.extra_sim_steps_key = unravel_key(extra_sim_steps_key)
        self.in_keys = list(self._vla.in_keys)
        self.out_keys = list(self._vla.out_keys) + [self.searched_key, self.extra_sim_steps_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _check_unbatched(tensordict, type(self).__name__)
        tensordict = self._vla.act(tensordict)
        if self.temperature is not None:
            logits = self._vla.logits(tensordict)
            tokens = _sample_tokens(logits, 1, self.temperature, self.generator)[0]
            self._vla.write(tensordict, tokens, logits)
        tensordict.set(self.searched_key, torch.tensor([False]))
        tensordict.set(self.extra_sim_steps_key, torch.zeros(1, dtype=torch.int64))
        return tensordict
