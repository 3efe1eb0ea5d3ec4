"""TDQC: temporal-difference value learning of P(success) as a TorchRL loss."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator
from torchrl.objectives.value import TD0Estimator, TD1Estimator, TDLambdaEstimator, ValueEstimatorBase

from torchrl_tdqc.objectives.hl_gauss import hl_gauss_projection
from torchrl_tdqc.objectives.weights import check_class_weights, masked_mean, rollout_class_weights

__all__ = ["TDQCLoss"]

_EPS = 1e-6
_ESTIMATOR_CLASSES = {
    TD0Estimator: ValueEstimators.TD0,
    TD1Estimator: ValueEstimators.TD1,
    TDLambdaEstimator: ValueEstimators.TDLambda,
}


def _estimator_enum(value_type) -> ValueEstimators:
    """A ``ValueEstimators`` member from itself or its name, any case (``"tdlambda"``, ``"TD0"``)."""
    if isinstance(value_type, ValueEstimators):
        return value_type
    if isinstance(value_type, str):
        for member in ValueEstimators:
            if value_type.lower() in (member.name.lower(), str(member.value).lower()):
                return member
        raise ValueError(
            f"TDQCLoss.make_value_estimator: unknown estimator {value_type!r}; expected one of "
            "'td0', 'td1', 'tdlambda' (or a ValueEstimators member, an estimator class or instance)"
        )
    raise TypeError(
        f"TDQCLoss.make_value_estimator: value_type is a {type(value_type).__name__}; expected a ValueEstimators "
        "member, its name, an estimator class or an estimator instance"
    )


def _check_estimator_class(cls: type) -> ValueEstimators:
    for known, kind in _ESTIMATOR_CLASSES.items():
        if issubclass(cls, known):
            return kind
    raise NotImplementedError(
        f"TDQCLoss: estimator {cls.__name__} is not supported; use TD0Estimator, TD1Estimator or TDLambdaEstimator"
    )


def _check_gamma_lmbda(gamma, lmbda) -> None:
    for name, value, low_open in (("gamma", gamma, True), ("lmbda", lmbda, False)):
        if value is None:
            continue
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue  # a per-sample tensor is TorchRL's business
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"TDQCLoss.make_value_estimator: {name}={value!r}; expected a float")
        ok = (0 < value <= 1) if low_open else (0 <= value <= 1)
        if not ok:
            interval = "(0, 1]" if low_open else "[0, 1]"
            raise ValueError(f"TDQCLoss.make_value_estimator: {name}={value}; expected a float in {interval}")


def _scalar(value) -> float | None:
    if isinstance(value, torch.Tensor):
        return float(value) if value.numel() == 1 else None
    return None if value is None else float(value)


def _is_monte_carlo(estimator: ValueEstimatorBase) -> bool:
    """TD(1), or TD(lambda) with one lambda equal to 1 (the BCE baselines' target)."""
    if isinstance(estimator, TD1Estimator):
        return True
    return isinstance(estimator, TDLambdaEstimator) and _scalar(getattr(estimator, "lmbda", None)) == 1.0


def _is_plain_return(estimator: ValueEstimatorBase) -> bool:
    """gamma = 1 and the rewards used as they are (no ``average_rewards`` standardisation)."""
    return _scalar(getattr(estimator, "gamma", None)) == 1.0 and not getattr(estimator, "average_rewards", False)


class TDQCLoss(LossModule):
    """Regresses P(success | history) on temporal-difference targets of a sparse terminal reward.

    With ``gamma = 1`` and the label as the only reward (on the last step), the value of
    the policy is P(success | h_t), the Brier-optimal sequential predictor; TD(0)
    (``ValueEstimators.TD0``, the default) is TDQC, ``TDLambda`` TD(lambda) and ``TD1`` the
    Monte-Carlo target (with ``loss_function="bce"`` the paper's RNN-BCE / SAFE-LSTM
    baselines). A predictor with ``num_bins`` (categorical head) is trained by
    cross-entropy against HL-Gauss projections of the target.

    The loss reads ``[B, T]`` batches of whole (or leading parts of) episodes, padded at
    the end and masked (``to_padded_episodes`` / ``episode_replay_buffer``). Bootstrapped
    values come from the target network run over each row's *whole* sequence (so a
    recurrent critic sees the history; TorchRL's own next-value path would evaluate
    ``("next", obs)`` alone from a zero state), extended by the row's final
    ``("next", <obs>)`` where present. They are passed to the estimator as ``next_value``
    and zeroed where terminated or padded; padding gets reward 0 and ``done = True``, so no
    target crosses an episode end or reads padding, and padded steps contribute exactly
    nothing (``torch.where``, not multiplication). A Monte-Carlo target (``TD1``, or
    ``TDLambda`` at ``lmbda = 1``) on rows that all end terminated reads no bootstrapped
    value, so the target network is not run; at ``gamma = 1`` with no reset inside a row
    it is the sum of the rewards still to come (a reverse cumulative sum: the estimator's
    numbers, without its step-by-step recursion).

    An action-conditioned predictor Q(h_t, a) (:class:`~torchrl_tdqc.modules.RecurrentQGuide`)
    trains through the same path once the loss reads its value keys
    (``loss.set_keys(value="state_action_value", value_logits="state_action_value_logits")``):
    the executed action is one of the network's per-step inputs, so the bootstrapped value
    of step ``t`` is ``Q(h_{t+1}, a_{t+1})`` at the action actually taken next (SARSA), and
    the terminal target is the label; the value learned is that of the rollouts' policy.

    Args:
        value_network (TensorDictModule): a success predictor writing ``"state_value"``
            ``[B, T, 1]`` (and ``"state_value_logits"``); e.g.
            :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor`. Its ``num_bins``
            attribute, if not ``None``, selects the categorical loss. A network writing
            elsewhere (a Q-guide) needs :meth:`set_keys` (``value``, ``value_logits``).

    Keyword Args:
        loss_function (str): ``"l2"`` (default, squared error) or ``"bce"`` (binary
            cross-entropy against the soft target). Ignored with a categorical network.
        class_weights (str, Tensor or None): ``"balanced"`` (default, as the paper):
            rollout-level inverse frequency in the batch, ``w_c = N / (n_c + 1)``; a float
            tensor ``[w_fail, w_succ]`` of finite weights >= 0, not both 0; or ``None``.
            Anything else (a list, a tuple, a number) raises ``TypeError``. Weights change
            the minimiser away from P(success) when the classes are unbalanced: use ``None``
            for calibration studies.
        delay_value (bool): keep a target network (``create_target_params=True``), moved
            by ``HardUpdate``/``SoftUpdate``. Defaults to ``True``; ``False`` bootstraps
            from the online parameters (detached).
        sigma_ratio (float): HL-Gauss ``sigma / bin width``, > 0. Defaults to 0.75.

    Reads (``[B, T]`` and per-step shape), all listed in :attr:`in_keys`:
        ``value_network.in_keys`` (``"is_init"`` ``[B, T, 1]`` resets a recurrent state),
        ``("next", "reward"|"done"|"terminated")`` ``[B, T, 1]``, ``"mask"`` ``[B, T]``,
        ``"success"`` ``[B, T, 1]`` (class weights), ``("next", <obs key>)`` (bootstrapping
        rows that end without terminating) and, if present, ``"episode"`` ``[B, T]`` (named
        in errors). ``done``, ``terminated``, ``mask`` (and ``is_init`` where read) are
        ``torch.bool``; a bool or integer reward (0/1) is converted to the value network's
        float dtype, so its targets are the float reward's. Like TorchRL's losses, it can be
        called with keyword tensors instead of a tensordict (``loss(features=...,
        next_reward=..., mask=...)``, nested keys joined by ``"_"``); it then returns the
        tuple of :attr:`out_keys`.

    Raises:
        ValueError: in the constructor, for a hyperparameter out of range; in
            :meth:`forward`, naming the key and the episode, for a batch with no real step,
            a NaN or inf on a real step, a reward or target outside [0, 1], or a feature of
            the wrong per-step shape (naming the expected and the found shape), or a key
            the loss reads missing (``"success"`` with class weights).
        TypeError: a feature of the wrong dtype (an integer feature included), or a
            ``done``/``terminated``/``is_init`` flag that is not ``torch.bool``.

    Returns:
        a TensorDict with ``"loss_value"`` (differentiable) and the detached diagnostics
        ``"td_error"`` (mean ``|value - target|`` over real steps), ``"value_mean"``,
        ``"target_mean"``.

    Examples:
        >>> import torch
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl.objectives.utils import ValueEstimators
        >>> from torchrl_tdqc.data import build_dataset, to_padded_episodes
        >>> from torchrl_tdqc.modules import RecurrentSuccessPredictor
        >>> from tensordict import TensorDict
        >>> eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
        ...        for t in (5, 3)]
        >>> batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
        >>> loss = TDQCLoss(RecurrentSuccessPredictor("features", 3, hidden_size=8), class_weights=None)
        >>> _ = loss.make_value_estimator(ValueEstimators.TDLambda, lmbda=0.8)  # returns the loss
        >>> updater = SoftUpdate(loss, tau=0.05)
        >>> out = loss(batch)
        >>> out["loss_value"].backward()
        >>> updater.step()
        >>> sorted(out.keys())
        ['loss_value', 'target_mean', 'td_error', 'value_mean']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads.

        Attributes:
            value (NestedKey): P(success) ``[B, T, 1]`` written by the network. Defaults to ``"state_value"``.
            value_logits (NestedKey): logits ``[B, T, 1]`` or ``[B, T, m]``. Defaults to ``"state_value_logits"``.
            value_target (NestedKey): the estimator's target key. Defaults to ``"value_target"``.
            reward (NestedKey): under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): under ``"next"``. Defaults to ``"terminated"``.
            mask (NestedKey): real (not padded) steps ``[B, T]``. Defaults to ``"mask"``.
            success (NestedKey): the episode label ``[B, T, 1]``, for class weights. Defaults to ``"success"``.
            is_init (NestedKey): first steps ``[B, T, 1]``, to count rollouts. Defaults to ``"is_init"``.
        """

        value: NestedKey = "state_value"
        value_logits: NestedKey = "state_value_logits"
        value_target: NestedKey = "value_target"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        mask: NestedKey = "mask"
        success: NestedKey = "success"
        is_init: NestedKey = "is_init"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = ["loss_value", "td_error", "value_mean", "target_mean"]

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: TensorDictModule,
        *,
        loss_function: Literal["l2", "bce"] = "l2",
        class_weights: Literal["balanced"] | torch.Tensor | None = "balanced",
        delay_value: bool = True,
        sigma_ratio: float = 0.75,
    ) -> None:
        if loss_function not in ("l2", "bce"):
            raise ValueError(f"TDQCLoss: loss_function={loss_function!r}; expected 'l2' or 'bce'")
        class_weights = check_class_weights(class_weights, "TDQCLoss")
        if isinstance(sigma_ratio, bool) or not isinstance(sigma_ratio, (int, float)) or not (
            math.isfinite(sigma_ratio) and sigma_ratio > 0
        ):
            raise ValueError(f"TDQCLoss: sigma_ratio={sigma_ratio!r}; expected a finite float > 0")
        if not isinstance(delay_value, bool):
            raise TypeError(f"TDQCLoss: delay_value={delay_value!r}; expected a bool")
        if not hasattr(value_network, "in_keys"):
            raise TypeError(f"TDQCLoss: value_network must be a TensorDict module, got {type(value_network).__name__}")
        super().__init__()
        self.loss_function = loss_function
        self.class_weights = class_weights
        self.delay_value = delay_value
        self.sigma_ratio = float(sigma_ratio)
        self.input_shape = getattr(value_network, "input_shape", None)
        self.num_bins = getattr(value_network, "num_bins", None)
        support = getattr(value_network, "support", None)
        self.register_buffer("support", None if support is None else support.detach().clone())
        self._recurrent_keys = self._state_keys(value_network)
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self._in_keys = None

    @staticmethod
    def _state_keys(network) -> set:
        keys = set()
        for module in getattr(network, "module", []) or []:
            if hasattr(module, "make_tensordict_primer"):
                keys.update(k for k in module.in_keys[1:])
        return keys

    # ------------------------------------------------------------------ estimator
    def make_value_estimator(self, value_type=None, **hyperparams) -> "TDQCLoss":
        """Builds the target estimator (``TD0`` by default) with ``gamma = 1`` unless given.

        ``value_type`` is what :meth:`torchrl.objectives.LossModule.make_value_estimator`
        takes: a :class:`~torchrl.objectives.utils.ValueEstimators` member or its name
        (``"td0"``, ``"td1"``, ``"tdlambda"``, any case), an estimator class (built with
        ``hyperparams``) or an estimator instance (used as it is). Only TD(0), TD(1) and
        TD(lambda) are supported. ``TDLambda`` defaults to ``lmbda = 0.8`` (the paper) and
        falls back to the non-vectorised recursion when ``gamma * lmbda < 1e-7`` (TorchRL's
        vectorised version fails there), whichever way it is named. The network is never
        called by the estimator (next values are passed in), so ``deactivate_vmap=True``.

        Raises:
            ValueError: an unknown name, ``gamma`` outside (0, 1] or ``lmbda`` outside [0, 1].
            NotImplementedError: an estimator other than TD(0), TD(1) or TD(lambda).

        Returns:
            self, for chaining.
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase):
            _check_estimator_class(type(value_type))
            _check_gamma_lmbda(value_type.gamma, getattr(value_type, "lmbda", None))
            LossModule.make_value_estimator(self, value_type)
            self._forward_value_estimator_keys()
            return self
        if isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase):
            kind = _check_estimator_class(value_type)
        else:
            kind = _estimator_enum(value_type)
            if kind not in self.SUPPORTED_VALUE_ESTIMATORS:
                raise NotImplementedError(
                    f"TDQCLoss: value estimator {kind.name} is not supported; use one of "
                    f"{[v.name for v in self.SUPPORTED_VALUE_ESTIMATORS]}"
                )
        hyperparams.setdefault("gamma", 1.0)
        hyperparams.setdefault("deactivate_vmap", True)
        if kind == ValueEstimators.TDLambda:
            hyperparams.setdefault("lmbda", 0.8)
        _check_gamma_lmbda(hyperparams["gamma"], hyperparams.get("lmbda"))
        if kind == ValueEstimators.TDLambda and float(hyperparams["gamma"]) * float(hyperparams["lmbda"]) < 1e-7:
            hyperparams.setdefault("vectorized", False)
        if isinstance(value_type, type):
            hyperparams.setdefault("value_network", None)
            LossModule.make_value_estimator(self, value_type, **hyperparams)
            self._forward_value_estimator_keys()
            return self
        dispatch_value_estimator(
            self,
            kind,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value_target": self.tensor_keys.value_target,
                "value": self.tensor_keys.value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            **hyperparams,
        )
        return self

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value_target=self.tensor_keys.value_target,
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._in_keys = None

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = [
                *self.value_network.in_keys,
                *[("next", key) for key in self._obs_keys()],
                ("next", self.tensor_keys.reward),
                ("next", self.tensor_keys.done),
                ("next", self.tensor_keys.terminated),
                self.tensor_keys.mask,
            ]
            if self.class_weights is not None:
                keys.append(self.tensor_keys.success)
            if isinstance(self.class_weights, str):
                keys.append(self.tensor_keys.is_init)
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    def _obs_keys(self) -> list[NestedKey]:
        """The network's observation keys (not ``is_init`` nor a recurrent state)."""
        return [k for k in self.value_network.in_keys if k != "is_init" and k not in self._recurrent_keys]

    # ------------------------------------------------------------------ helpers
    def _check_batch(self, tensordict: TensorDictBase) -> torch.Tensor:
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"TDQCLoss: expected a [B, T] batch of episodes, got batch_size {tuple(tensordict.batch_size)}"
            )
        keys = tensordict.keys(include_nested=True)
        needed = [self.tensor_keys.mask] + [
            ("next", k) for k in (self.tensor_keys.reward, self.tensor_keys.done, self.tensor_keys.terminated)
        ]
        for key in needed:
            if key not in keys:
                raise ValueError(f"TDQCLoss: key {key!r} not found in the batch (see set_keys)")
        if self.class_weights is not None and self.tensor_keys.success not in keys:
            raise ValueError(
                f"TDQCLoss: key {self.tensor_keys.success!r} (the episode label) not found in the batch; "
                f"class_weights={self._class_weights_name()} weighs each step by it (class_weights=None "
                "trains without it)"
            )
        flags = [("next", self.tensor_keys.done), ("next", self.tensor_keys.terminated)]
        if isinstance(self.class_weights, str) and self.tensor_keys.is_init in keys:
            flags.append(self.tensor_keys.is_init)
        for key in flags:
            dtype = tensordict.get(key).dtype
            if dtype != torch.bool:
                # `|` with a float flag fails deep in torch, and a float 0.5 has no meaning as a flag
                raise TypeError(f"TDQCLoss: key {key!r} has dtype {dtype}; expected torch.bool (True/False flags)")
        mask = tensordict.get(self.tensor_keys.mask).reshape(tensordict.batch_size)
        if mask.dtype != torch.bool:
            raise TypeError(f"TDQCLoss: key {self.tensor_keys.mask!r} has dtype {mask.dtype}; expected torch.bool")
        lengths = mask.sum(-1)
        steps = torch.arange(mask.shape[-1], device=mask.device)
        if not torch.equal(mask, steps < lengths.unsqueeze(-1)):
            raise ValueError(f"TDQCLoss: key {self.tensor_keys.mask!r}: padding must come after each row's real steps")
        if not bool(mask.any()):
            raise ValueError(
                f"TDQCLoss: key {self.tensor_keys.mask!r} is False everywhere: the batch of "
                f"{tuple(mask.shape)} holds no real step (all padding), so there is nothing to learn from"
            )
        self._check_inputs(tensordict, mask, keys)
        return mask

    def _float_dtype(self) -> torch.dtype:
        """The value network's float dtype (the default dtype for a network without parameters)."""
        return next(
            (p.dtype for p in self.value_network_params.values(True, True) if p.is_floating_point()),
            torch.get_default_dtype(),
        )

    def _class_weights_name(self) -> str:
        return repr(self.class_weights) if isinstance(self.class_weights, str) else "[w_fail, w_succ]"

    def _episode_name(self, tensordict: TensorDictBase, bad: torch.Tensor) -> str:
        """``"episode <id>"`` (or ``"row <b>"``) of the first True of a ``[B, T]`` boolean."""
        row, step = (int(i) for i in bad.nonzero()[0])
        if "episode" in tensordict.keys():
            return f"episode {int(tensordict.get('episode').reshape(bad.shape)[row, step])} (row {row}, step {step})"
        return f"row {row}, step {step}"

    def _check_inputs(self, tensordict: TensorDictBase, mask: torch.Tensor, keys) -> None:
        """Per-step shapes, dtypes and values of the real steps, each error naming key and episode."""
        batch = tuple(mask.shape)
        obs_keys = self._obs_keys()
        expected_dtype = next((p.dtype for p in self.value_network_params.values(True, True)), None)
        for key in obs_keys:
            if key not in keys:
                raise ValueError(f"TDQCLoss: key {key!r} (read by the value network) not found in the batch")
            value = tensordict.get(key)
            if (
                self.input_shape is not None
                and len(obs_keys) == 1
                and tuple(value.shape[2:]) != tuple(self.input_shape)
            ):
                raise ValueError(
                    f"TDQCLoss: key {key!r} has per-step shape {tuple(value.shape[2:])} (batch shape "
                    f"{tuple(value.shape)}); the value network expects {tuple(self.input_shape)}, i.e. "
                    f"{(*batch, *self.input_shape)}"
                )
            if not value.is_floating_point() and self.input_shape is not None and len(obs_keys) == 1:
                raise TypeError(
                    f"TDQCLoss: key {key!r} has dtype {value.dtype}; the value network expects floating-point "
                    f"features ({expected_dtype or torch.get_default_dtype()}), e.g. value.float()"
                )
            if value.is_floating_point() and expected_dtype is not None and value.dtype != expected_dtype:
                raise TypeError(
                    f"TDQCLoss: key {key!r} has dtype {value.dtype}; the value network expects {expected_dtype}"
                )
        for key in [*obs_keys, ("next", self.tensor_keys.reward)]:
            value = tensordict.get(key)
            if not value.is_floating_point():
                continue
            bad = ~torch.isfinite(value.reshape(*batch, -1)).all(-1) & mask
            if bad.any():
                raise ValueError(f"TDQCLoss: key {key!r} is NaN or inf in {self._episode_name(tensordict, bad)}")
        reward = tensordict.get(("next", self.tensor_keys.reward)).reshape(*batch, -1)
        bad = ((reward < 0) | (reward > 1)).any(-1) & mask
        if bad.any():
            found = float(reward.reshape(*batch, -1)[bad][0, 0])
            raise ValueError(
                f"TDQCLoss: key {('next', self.tensor_keys.reward)!r} is {found} in "
                f"{self._episode_name(tensordict, bad)}; a success reward lies in [0, 1]"
            )

    def _network_input(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select(*self.value_network.in_keys, strict=False)

    def _next_values(
        self, tensordict: TensorDictBase, net_in: TensorDictBase, mask: torch.Tensor, row_end: torch.Tensor
    ) -> torch.Tensor:
        """Target-network values of each step's next observation ``[B, T, 1]`` (not yet zeroed)."""
        batch, time = mask.shape
        lengths = mask.sum(-1)
        extended = torch.cat([net_in, net_in[:, -1:].clone().zero_()], 1)
        rows = torch.arange(batch, device=mask.device)
        has_rows = lengths > 0
        rows, last = rows[has_rows], lengths[has_rows] - 1
        keys = tensordict.keys(include_nested=True)
        obs_keys = [k for k in self.value_network.in_keys if k != "is_init" and k not in self._recurrent_keys]
        terminated = tensordict.get(("next", self.tensor_keys.terminated)).reshape(batch, time)
        open_end = (row_end & ~terminated).any()
        for key in obs_keys:
            if ("next", key) in keys:
                extended.get(key)[rows, last + 1] = tensordict.get(("next", key))[rows, last].to(
                    extended.get(key).dtype
                )
            elif open_end:
                raise ValueError(
                    f"TDQCLoss: a row ends on a step that is not terminated, and ('next', {key!r}) is "
                    "missing to bootstrap from"
                )
        params = self.target_value_network_params if self.delay_value else self.value_network_params.detach()
        with torch.no_grad(), set_recurrent_mode(True), params.to_module(
            self.value_network, preserve_module_state=False
        ):
            out = self.value_network(extended)
        return self._read_value(out)[:, 1:]

    def _read_value(self, out: TensorDictBase) -> torch.Tensor:
        """The network's P(success) at ``tensor_keys.value``, or an error saying which key it wrote."""
        value = out.get(self.tensor_keys.value, None)
        if value is None:
            # typically a Q-guide (it writes "state_action_value") whose keys were not set
            written = [k for k in getattr(self.value_network, "out_keys", []) if "value" in str(k)]
            raise ValueError(
                f"TDQCLoss: the value network wrote no {self.tensor_keys.value!r}; its value outputs are {written}. "
                "Point the loss at them: loss.set_keys(value=..., value_logits=...)"
            )
        return value

    def _weights(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor | None:
        if self.class_weights is None:
            return None
        success = tensordict.get(self.tensor_keys.success).reshape(mask.shape)
        if isinstance(self.class_weights, torch.Tensor):
            w_fail, w_succ = self.class_weights.to(success)
        else:
            keys = tensordict.keys(include_nested=True)
            first = (
                tensordict.get(self.tensor_keys.is_init).reshape(mask.shape)
                if self.tensor_keys.is_init in keys
                else torch.zeros_like(mask).index_fill_(-1, torch.tensor([0], device=mask.device), True)
            )
            w_fail, w_succ = rollout_class_weights(success[first & mask])
        return torch.where(success > 0.5, w_succ, w_fail)

    # ------------------------------------------------------------------ forward
    def _clean_input(self, tensordict: TensorDictBase, mask: torch.Tensor) -> TensorDictBase:
        """The network's inputs with padded steps zeroed, so garbage there cannot reach a gradient."""
        net_in = self._network_input(tensordict)
        for key, value in list(net_in.items(include_nested=True, leaves_only=True)):
            if value.is_floating_point():
                keep = mask.reshape(*mask.shape, *([1] * (value.ndim - 2)))
                net_in.set(key, torch.where(keep, value, torch.zeros_like(value)))
        return net_in

    def _targets(self, tensordict: TensorDictBase, net_in: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        batch, time = mask.shape
        lengths = mask.sum(-1)
        row_end = torch.arange(time, device=mask.device) == (lengths - 1).unsqueeze(-1)
        end = row_end.unsqueeze(-1)
        pad = ~mask.unsqueeze(-1)

        def nxt(key):
            return tensordict.get(("next", key)).reshape(batch, time, 1)

        raw_reward = nxt(self.tensor_keys.reward)
        if not raw_reward.is_floating_point():
            # a bool reward would turn the bootstrapped values into bools below (any value > 0
            # becoming 1) and an integer one truncate them to 0: the 0/1 reward as float instead
            raw_reward = raw_reward.to(self._float_dtype())
        reward = torch.where(pad, torch.zeros_like(raw_reward), raw_reward)
        terminated = nxt(self.tensor_keys.terminated) | pad
        done = nxt(self.tensor_keys.done) | pad | end | terminated
        estimator = self.value_estimator
        real = mask.unsqueeze(-1)
        # Monte-Carlo (TD(1), or TD(lambda) at lambda = 1) on rows that all end terminated never
        # reads a bootstrapped value: the estimator weighs it by 1 - lambda = 0 and zeroes it at
        # every done step, so the target network's pass is skipped (the targets are the same bits)
        monte_carlo = _is_monte_carlo(estimator) and bool(terminated[end].all())
        if monte_carlo and _is_plain_return(estimator) and not bool((done & ~end & real).any()):
            # ... and undiscounted, with no reset inside a row, the return is the sum of the rewards
            # still to come: a reverse cumulative sum, what the estimator's O(T) Python recursion
            # computes (r_t + G_{t+1}); exact for the contract's 0/1 terminal reward
            target = reward.flip(1).cumsum(1).flip(1)
        else:
            if monte_carlo:
                next_value = torch.zeros_like(reward)
            else:
                next_value = self._next_values(tensordict, net_in, mask, row_end).reshape(batch, time, 1)
            next_value = torch.where(terminated, torch.zeros_like(next_value), next_value.to(reward.dtype))
            estimator_in = TensorDict(
                {
                    ("next", self.tensor_keys.reward): reward,
                    ("next", self.tensor_keys.done): done,
                    ("next", self.tensor_keys.terminated): terminated,
                },
                [batch, time],
            )
            with torch.no_grad():
                target = estimator.value_estimate(estimator_in, next_value=next_value).reshape(batch, time, 1)
        bad = (~torch.isfinite(target) | (target < -1e-4) | (target > 1 + 1e-4)) & real
        if bad.any():
            found = float(target[bad][0])
            raise ValueError(
                f"TDQCLoss: key {self.tensor_keys.value_target!r} is {found} in "
                f"{self._episode_name(tensordict, bad.squeeze(-1))}; a target of P(success) lies in [0, 1] "
                "(a NaN bootstrapped value, or gamma/rewards outside the contract)"
            )
        # rounding only: values outside [0, 1] by more than 1e-4 were refused above
        return torch.where(pad, torch.zeros_like(target), target.clamp(0.0, 1.0))

    def value_targets(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The regression targets ``[B, T, 1]`` the loss uses (0 on padded steps), detached."""
        mask = self._check_batch(tensordict)
        return self._targets(tensordict, self._clean_input(tensordict, mask), mask)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss of a ``[B, T]`` batch of padded episodes (see the class docstring)."""
        mask = self._check_batch(tensordict)
        batch, time = mask.shape
        net_in = self._clean_input(tensordict, mask)
        with set_recurrent_mode(True), self.value_network_params.to_module(
            self.value_network, preserve_module_state=False
        ):
            out = self.value_network(net_in.clone(False))
        value = self._read_value(out).reshape(batch, time, 1)
        target = self._targets(tensordict, net_in, mask)
        per_step = self._distance(value, out, target).reshape(batch, time)
        loss = masked_mean(per_step, mask, self._weights(tensordict, mask))
        error = (value.detach() - target).abs().squeeze(-1)
        return TensorDict(
            {
                "loss_value": loss,
                "td_error": masked_mean(error, mask),
                "value_mean": masked_mean(value.detach().squeeze(-1), mask),
                "target_mean": masked_mean(target.squeeze(-1), mask),
            },
            [],
        )

    def _distance(self, value: torch.Tensor, out: TensorDictBase, target: torch.Tensor) -> torch.Tensor:
        logits = out.get(self.tensor_keys.value_logits, None)
        if self.num_bins is not None:
            if logits is None or logits.shape[-1] != self.num_bins:
                raise ValueError(
                    f"TDQCLoss: categorical network (num_bins={self.num_bins}) must write "
                    f"{self.tensor_keys.value_logits!r} [..., {self.num_bins}]"
                )
            probs = hl_gauss_projection(target, self.support.to(target), sigma_ratio=self.sigma_ratio)
            return -(probs * torch.log_softmax(logits.reshape(*target.shape[:-1], -1), -1)).sum(-1)
        if self.loss_function == "l2":
            return (value - target).pow(2).squeeze(-1)
        if logits is not None and logits.shape[-1] == 1:
            return F.binary_cross_entropy_with_logits(logits.reshape_as(target), target, reduction="none").squeeze(-1)
        return F.binary_cross_entropy(value.clamp(_EPS, 1 - _EPS), target, reduction="none").squeeze(-1)
