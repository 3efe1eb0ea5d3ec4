"""Exact one-step lookahead in MetaWorld: save the simulator state, step, restore.

The step is taken on the unwrapped ``SawyerXYZEnv`` (stepping the gymnasium or TorchRL
wrappers would advance their counters). The saved state is MuJoCo's integration state
(``mj_getState(..., mjSTATE_INTEGRATION)``: time, positions, velocities, controls,
mocap, warm start, ...; derived quantities are recomputed by ``mj_forward`` on restore,
as MetaWorld's own ``step`` ends with one) plus the
Python attributes MetaWorld's ``step`` and ``evaluate_state`` write
(``curr_path_length``, ``_prev_obs``, ``_last_stable_obs``, ``_did_see_sim_exception``
and, where present, ``pickCompleted``, ``placeCompleted``, ``reachCompleted``,
``_target_to_obj_init``). After a restore, the env continues bit for bit as if it had
never looked.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase, GymWrapper, StepCounter, TransformedEnv

from envs.factory import MetaWorldSchedule

__all__ = ["SimState", "save_state", "restore_state", "schedule_of", "Lookahead", "Continuation"]

_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_ATTRIBUTES = (
    "curr_path_length",
    "_prev_obs",
    "_last_stable_obs",
    "_did_see_sim_exception",
    "pickCompleted",
    "placeCompleted",
    "reachCompleted",
    "_target_to_obj_init",
)


class SimState:
    """A saved MetaWorld simulator state (see :func:`save_state`)."""

    __slots__ = ("physics", "attributes")

    def __init__(self, physics: np.ndarray, attributes: dict[str, Any]) -> None:
        self.physics = physics
        self.attributes = attributes


def save_state(raw_env: Any, into: SimState | None = None) -> SimState:
    """Saves the state of an unwrapped MetaWorld env; ``into`` reuses a previous buffer."""
    if into is None:
        into = SimState(np.empty(mujoco.mj_stateSize(raw_env.model, _SPEC)), {})
    mujoco.mj_getState(raw_env.model, raw_env.data, into.physics, _SPEC)
    into.attributes = {name: copy.copy(getattr(raw_env, name)) for name in _ATTRIBUTES if hasattr(raw_env, name)}
    return into


def restore_state(raw_env: Any, state: SimState, *, forward: bool = True) -> None:
    """Puts an unwrapped MetaWorld env back in ``state``.

    ``forward=False`` restores the integration state and the attributes only, leaving
    MuJoCo's derived quantities (positions of bodies and sites, contacts) stale: exact when
    the next thing done is a MetaWorld ``step``, whose ``mj_step`` recomputes them from the
    integration state before integrating (a batch of lookaheads from one state), and
    cheaper by one ``mj_forward``.
    """
    mujoco.mj_setState(raw_env.model, raw_env.data, state.physics, _SPEC)
    if forward:
        mujoco.mj_forward(raw_env.model, raw_env.data)
        # mj_forward leaves the integration state alone in practice; setting it again makes
        # that a guarantee rather than an assumption.
        mujoco.mj_setState(raw_env.model, raw_env.data, state.physics, _SPEC)
    for name, value in state.attributes.items():
        setattr(raw_env, name, copy.copy(value))


def schedule_of(env: EnvBase) -> MetaWorldSchedule:
    """The :class:`~envs.factory.MetaWorldSchedule` inside a TorchRL env made by :func:`~envs.factory.make_env`."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, GymWrapper) or not isinstance(getattr(base, "_env", None), MetaWorldSchedule):
        raise TypeError(
            f"lookahead: expected an env from envs.factory.make_env (a GymWrapper over MetaWorldSchedule), "
            f"got {type(base).__name__}"
        )
    return base._env


@dataclass(frozen=True)
class Continuation:
    """The exact outcome of one action followed by greedy play (see :meth:`Lookahead.continuation`).

    Attributes:
        success: whether the episode reaches success before it ends.
        end_step: the env's step count when it ends (at success, or at the step limit).
        first_steps: ``[H]`` the next-step entries (``"observation"``, ``"task_onehot"``)
            of the first ``H`` steps of the continuation (fewer if it ended sooner).
    """

    success: bool
    end_step: int
    first_steps: TensorDict


class Lookahead:
    """One-step lookahead on a TorchRL MetaWorld env, leaving the env untouched.

    Args:
        env: a TorchRL env from :func:`envs.factory.make_env` or
            :func:`envs.factory.make_schedule_env`, mid-episode.

    ``lookahead(action)`` returns a TensorDict with the entries the env would write under
    ``"next"`` after ``action`` (``"observation"`` ``[39]`` float32 as after ``DoubleToFloat``,
    ``"task_onehot"``, ``"task_id"`` ``[1]``, ``"episode_index"`` ``[1]``, ``"reward"`` ``[1]``,
    ``"success"`` ``[1]``, ``"terminated"``, ``"truncated"``, ``"done"`` ``[1]``, ``"step_count"``
    ``[1]``); ``lookahead.batch(actions)`` does the same for ``[M, 4]`` actions, giving ``[M]``.

    Examples:
        >>> import torch
        >>> from envs.factory import make_env
        >>> env = make_env("reach-v3", 0, max_steps=50)
        >>> td = env.reset()
        >>> look = Lookahead(env)
        >>> preview = look(torch.tensor([0.5, 0.0, 0.0, 0.0]))
        >>> td["action"] = torch.tensor([0.5, 0.0, 0.0, 0.0])
        >>> nxt = env.step(td)["next"]
        >>> bool((preview["observation"] == nxt["observation"]).all()), bool(preview["reward"] == nxt["reward"])
        (True, True)
    """

    def __init__(self, env: EnvBase) -> None:
        self.env = env
        self.schedule = schedule_of(env)
        self._buffers: dict[str, SimState] = {}
        self._lockstep_buffers: dict[str, list[SimState]] = {}
        counters = [t for t in env.transform if isinstance(t, StepCounter)] if isinstance(env, TransformedEnv) else []
        self.max_steps = min([self.schedule.max_steps] + [int(t.max_steps) for t in counters if t.max_steps])
        self.terminate_on_success = bool(self.schedule.current.get_wrapper_attr("terminate_on_success"))

    def _save(self) -> tuple[Any, SimState]:
        raw = self.schedule.current.unwrapped
        state = save_state(raw, self._buffers.get(self.schedule.current_task))
        self._buffers[self.schedule.current_task] = state
        return raw, state

    def _policy_input(self, obs: np.ndarray) -> TensorDict:
        obs_dict = self.schedule.observation_dict(obs)
        return TensorDict(
            {
                "observation": torch.as_tensor(obs_dict["observation"]).to(torch.float32),
                "task_onehot": torch.as_tensor(obs_dict["task_onehot"]),
            },
            [],
        )

    @torch.no_grad()
    def continuation(self, action: torch.Tensor, policy: Any, *, record: int = 1) -> Continuation:
        """Take ``action``, then act greedily with ``policy`` to the episode's end; restore the env.

        MetaWorld and a greedy token policy are deterministic, so this is the exact
        outcome of deviating to ``action`` here: the same episode as stepping the TorchRL
        env with ``action`` and then ``policy`` (greedy) until done.

        Args:
            action: ``[4]`` the first action.
            policy: a token policy (``action_logits(td) -> [D, K]`` over ``"observation"``
                and ``"task_onehot"``, ``decode(tokens) -> [4]``), played by argmax.
            record: how many of the continuation's first steps to return (``H``).
        """
        action = torch.as_tensor(action)
        if action.shape != (4,):
            raise ValueError(f"Lookahead.continuation: action shape {tuple(action.shape)}; expected (4,)")
        if isinstance(record, bool) or not isinstance(record, int) or record < 1:
            raise ValueError(f"Lookahead.continuation: record={record!r}; expected an int >= 1")
        raw, state = self._save()
        recorded, success = [], False
        try:
            while True:
                obs, _, _, raw_truncated, info = raw.step(np.asarray(action, dtype=np.float64).reshape(4))
                steps = int(raw.curr_path_length)
                td = self._policy_input(obs)
                if len(recorded) < record:
                    recorded.append(td)
                # Success at any step is the episode's success (the search experiment's metric).
                success = float(info["success"]) > 0
                if success or steps >= self.max_steps or bool(raw_truncated):
                    break
                action = policy.decode(policy.action_logits(td).argmax(-1))
        finally:
            restore_state(raw, state)
        return Continuation(success=success, end_step=steps, first_steps=torch.stack(recorded, 0))

    def _step_result(self, raw: Any, raw_truncated: bool, info: dict) -> tuple[float, bool, int]:
        """``(success, truncated, step count)`` of the step just taken, as the TorchRL env would see it."""
        step = int(raw.curr_path_length)
        return float(info["success"]), step >= self.max_steps or bool(raw_truncated), step

    def _ends(self, success: float, truncated: bool) -> bool:
        return truncated or (self.terminate_on_success and success > 0)

    def _preview_batch(self, actions: torch.Tensor) -> TensorDict:
        """The next step's entries ``[M]`` of every action, each from the same saved state.

        The per-candidate TensorDicts and their stacking cost a large share of a raw
        MetaWorld step: here each entry is gathered as numbers and tensorised once.
        """
        raw, state = self._save()
        obs, successes, truncs, steps = [], [], [], []
        actions = np.asarray(actions, dtype=np.float64)
        for i, action in enumerate(actions):
            try:
                o, _, _, raw_truncated, info = raw.step(action)
            except BaseException:
                restore_state(raw, state)
                raise
            success, truncated, step = self._step_result(raw, raw_truncated, info)
            # Between candidates the next step recomputes the derived quantities itself.
            restore_state(raw, state, forward=i == len(actions) - 1)
            obs.append([o])
            successes.append([success])
            truncs.append([truncated])
            steps.append([step])
        return self._stack_entries(obs, successes, truncs, steps, 1)[:, 0]

    @torch.no_grad()
    def deep(self, action: torch.Tensor, policy: Any, depth: int) -> TensorDict:
        """``action``, then ``depth - 1`` greedy steps of ``policy``: each step's next entries ``[depth]``.

        One candidate at a time, stepping the simulator straight on (the reference that
        :meth:`deep_batch` is tested against). A continuation that ends sooner (``"done"``)
        repeats its last entry to fill ``[depth]``; the env is restored after.
        """
        raw, state = self._save()
        obs, successes, truncs, steps = [], [], [], []
        try:
            while len(obs) < depth:
                o, _, _, raw_truncated, info = raw.step(np.asarray(action, dtype=np.float64).reshape(4))
                success, truncated, step = self._step_result(raw, raw_truncated, info)
                obs.append(o)
                successes.append(success)
                truncs.append(truncated)
                steps.append(step)
                if self._ends(success, truncated):
                    break
                action = policy.decode(policy.action_logits(self._policy_input(o)).argmax(-1))
        finally:
            restore_state(raw, state)
        return self._stack_entries([obs], [successes], [truncs], [steps], depth)[0]

    @torch.no_grad()
    def deep_batch(self, actions: torch.Tensor, policy: Any, depth: int) -> TensorDict:
        """:meth:`deep` for each of ``M`` candidate actions ``[M, 4]`` at once: ``[M, depth]``.

        The candidates advance in lockstep: at each depth step every unfinished candidate's
        simulator state is restored, stepped and saved again, and the policy's greedy
        tokens for all of them come from one batched forward instead of ``M`` single ones
        (the policy's forward costs about half a MetaWorld step). A batched matrix product
        rounds differently from a single-row one, so a greedy token whose two best logits
        tie to the last bit could differ from :meth:`deep`'s; the tests check that the two
        agree step for step.
        """
        actions = np.asarray(actions, dtype=np.float64)
        num = len(actions)
        raw, start = self._save()
        buffers = self._candidate_buffers(raw, num)
        obs = [[] for _ in range(num)]
        successes = [[] for _ in range(num)]
        truncs = [[] for _ in range(num)]
        steps = [[] for _ in range(num)]
        active, current = list(range(num)), actions
        task_onehot = torch.as_tensor(self.schedule.observation_dict(np.zeros(1))["task_onehot"])
        try:
            for h in range(depth):
                going, going_obs = [], []
                for row, m in enumerate(active):
                    # The next thing done is a MetaWorld step, which recomputes the derived quantities.
                    restore_state(raw, start if h == 0 else buffers[m], forward=False)
                    o, _, _, raw_truncated, info = raw.step(current[row])
                    success, truncated, step = self._step_result(raw, raw_truncated, info)
                    obs[m].append(o)
                    successes[m].append(success)
                    truncs[m].append(truncated)
                    steps[m].append(step)
                    if h < depth - 1 and not self._ends(success, truncated):
                        save_state(raw, buffers[m])
                        going.append(m)
                        going_obs.append(o)
                active = going
                if active:
                    batch = TensorDict(
                        {
                            "observation": torch.as_tensor(np.stack(going_obs)).to(torch.float32),
                            "task_onehot": task_onehot.expand(len(active), -1),
                        },
                        [len(active)],
                    )
                    current = np.asarray(policy.decode(policy.action_logits(batch).argmax(-1)), dtype=np.float64)
        finally:
            restore_state(raw, start)
        return self._stack_entries(obs, successes, truncs, steps, depth)

    def _candidate_buffers(self, raw: Any, num: int) -> list[SimState]:
        buffers = self._lockstep_buffers.setdefault(self.schedule.current_task, [])
        while len(buffers) < num:
            buffers.append(save_state(raw))
        return buffers

    def _stack_entries(self, obs, successes, truncs, steps, depth: int) -> TensorDict:
        """Per-candidate lists of step results, as the ``[M, depth]`` entries of :meth:`deep`.

        A candidate that ended before ``depth`` steps repeats its last entry, as :meth:`deep` does.
        """
        num = len(obs)
        pad = lambda rows: [row + [row[-1]] * (depth - len(row)) for row in rows]  # noqa: E731
        first = self.schedule.observation_dict(obs[0][0])
        success = torch.tensor(pad(successes), dtype=torch.float32).unsqueeze(-1)
        terminated = (success > 0) & self.terminate_on_success
        truncated = torch.tensor(pad(truncs)).unsqueeze(-1)
        observation = np.stack([np.stack(row) for row in pad(obs)])
        shape = (num, depth)
        return TensorDict(
            {
                "observation": torch.as_tensor(observation).to(torch.float32),
                "task_onehot": torch.as_tensor(first["task_onehot"]).expand(*shape, -1).clone(),
                "task_id": torch.as_tensor(first["task_id"]).reshape(1).expand(*shape, 1).clone(),
                "episode_index": torch.as_tensor(first["episode_index"]).reshape(1).expand(*shape, 1).clone(),
                "reward": success.clone(),  # SuccessReward: the reward is the success flag
                "success": success,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
                "step_count": torch.tensor(pad(steps), dtype=torch.int64).unsqueeze(-1),
            },
            list(shape),
        )

    def __call__(self, action: torch.Tensor) -> TensorDict:
        """The next step's entries for one action ``[4]``, without changing the env."""
        action = torch.as_tensor(action)
        if action.shape != (4,):
            raise ValueError(f"Lookahead: action shape {tuple(action.shape)}; expected (4,)")
        return self._preview_batch(action.unsqueeze(0))[0]

    def batch(self, actions: torch.Tensor, *, policy: Any = None, depth: int = 1) -> TensorDict:
        """The next step's entries ``[M]`` for each of ``M`` candidate actions ``[M, 4]``.

        With ``depth > 1``, each candidate is followed by ``depth - 1`` greedy steps of
        ``policy`` (see :meth:`deep_batch`) and the result is ``[M, depth]``.
        """
        actions = torch.as_tensor(actions)
        if actions.dim() != 2 or actions.shape[-1] != 4:
            raise ValueError(f"Lookahead.batch: actions shape {tuple(actions.shape)}; expected (M, 4)")
        if depth == 1:
            return self._preview_batch(actions)
        if policy is None:
            raise ValueError(f"Lookahead.batch: depth={depth} needs the greedy policy that plays the extra steps")
        return self.deep_batch(actions, policy, depth)
