"""A small deterministic image + state env in TorchRL's VLA schema, with an exact lookahead.

Test and tutorial material for VLA monitoring and steering without a simulator or
downloaded weights: a point moves on the plane by ``speed * action`` and the episode
succeeds (and terminates) when it comes within ``radius`` of the episode's goal. It
speaks the canonical VLA layout (``("observation", "image")`` uint8 ``[3, H, W]`` with
the point drawn red and the goal green, ``("observation", "state")`` ``[4]`` = point and
goal, ``"language_instruction"``) so any :class:`~torchrl.modules.vla.VLAWrapperBase`
(e.g. ``TinyVLA``) can act in it. Its own reward is a dense shaping term (minus the
distance to the goal, as robot simulators give); append
:class:`~torchrl.envs.transforms.SuccessReward` to make it the sparse success reward.

Episode ``i`` after :meth:`~torchrl.envs.EnvBase.set_seed` ``(s)`` starts from a point
and goal drawn from a generator seeded ``(s, i)``: a seed fixes every episode, and the
same actions always give the same episode. :meth:`GoalImageEnv.lookahead` steps a copy
of the simulator state once per candidate action and leaves the env untouched (the
``lookahead(td, actions)`` callable of :class:`~torchrl_tdqc.search.ValueGuidedPolicy`).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

__all__ = ["GoalImageEnv"]


class GoalImageEnv(EnvBase):
    """A point reaching a goal, seen by a camera: deterministic, with save/restore lookahead.

    Keyword Args:
        image_size (int): the square image's side. Defaults to 16.
        max_steps (int): steps before truncation. Defaults to 20.
        speed (float): the move per unit action. Defaults to 0.2.
        radius (float): success distance to the goal. Defaults to 0.3.
        instruction (str): the constant language instruction. Defaults to
            ``"move the red dot onto the green dot"``.
        seed (int): the seed of the episodes. Defaults to 0.

    Observations (batch ``[]``): ``("observation", "image")`` uint8 ``[3, H, W]``,
    ``("observation", "state")`` float32 ``[4]`` (point, goal), ``"language_instruction"``
    (str), ``"success"`` bool ``[1]``; ``"reward"`` ``[1]`` is minus the distance to the
    goal; the episode is ``terminated`` on success and ``truncated`` after ``max_steps`` steps.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = GoalImageEnv(max_steps=5)
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["observation", "image"].shape, td["observation", "state"].shape
        (torch.Size([3, 16, 16]), torch.Size([4]))
        >>> preview = env.lookahead(td, torch.zeros(3, 2))
        >>> bool((preview["observation", "state"] == td["observation", "state"]).all())
        True
    """

    def __init__(
        self,
        *,
        image_size: int = 16,
        max_steps: int = 20,
        speed: float = 0.2,
        radius: float = 0.3,
        instruction: str = "move the red dot onto the green dot",
        seed: int = 0,
    ) -> None:
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 4:
            raise ValueError(f"GoalImageEnv: image_size={image_size!r}; expected an int >= 4")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"GoalImageEnv: max_steps={max_steps!r}; expected an int >= 1")
        if not (float(speed) > 0 and float(radius) > 0):
            raise ValueError(f"GoalImageEnv: speed={speed!r}, radius={radius!r}; expected positive floats")
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"GoalImageEnv: instruction={instruction!r}; expected a non-empty str")
        super().__init__(batch_size=torch.Size([]))
        self.image_size = image_size
        self.max_steps = max_steps
        self.speed = float(speed)
        self.radius = float(radius)
        self.instruction = instruction
        self.observation_spec = Composite(
            observation=Composite(
                image=Bounded(0, 255, shape=(3, image_size, image_size), dtype=torch.uint8),
                state=Unbounded(shape=(4,)),
            ),
            language_instruction=NonTensor(shape=(), example_data=instruction),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self._seed = int(seed)
        self._episode = -1
        self._point = torch.zeros(2)
        self._goal = torch.zeros(2)
        self._t = 0

    # -- simulator state ---------------------------------------------------------------
    def get_sim_state(self) -> tuple[torch.Tensor, torch.Tensor, int]:
        """The simulator state ``(point, goal, t)`` (copies)."""
        return self._point.clone(), self._goal.clone(), self._t

    def set_sim_state(self, state: tuple[torch.Tensor, torch.Tensor, int]) -> None:
        """Puts the simulator back in a state from :meth:`get_sim_state`."""
        point, goal, t = state
        self._point, self._goal, self._t = point.clone(), goal.clone(), int(t)

    # -- rendering ---------------------------------------------------------------------
    def _pixel(self, xy: torch.Tensor) -> tuple[int, int]:
        cell = ((xy.clamp(-1, 1) + 1) / 2 * (self.image_size - 1)).round().long()
        return int(cell[1]), int(cell[0])

    def _observation(self) -> TensorDict:
        image = torch.zeros(3, self.image_size, self.image_size, dtype=torch.uint8)
        gy, gx = self._pixel(self._goal)
        image[1, max(gy - 1, 0) : gy + 2, max(gx - 1, 0) : gx + 2] = 255
        py, px = self._pixel(self._point)
        image[0, py, px] = 255
        return TensorDict(
            {
                "observation": {"image": image, "state": torch.cat([self._point, self._goal])},
                "language_instruction": self.instruction,
            },
            [],
        )

    # -- EnvBase -----------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode += 1
        generator = torch.Generator().manual_seed(self._seed * 1_000_003 + self._episode)
        self._point = torch.rand(2, generator=generator) * 1.2 - 0.6
        self._goal = torch.rand(2, generator=generator) * 1.2 - 0.6
        self._t = 0
        out = self._observation()
        false = torch.zeros(1, dtype=torch.bool)
        out.update({"success": false.clone(), "done": false.clone(), "terminated": false.clone(),
                    "truncated": false.clone()})
        return out

    def _advance(self, action: torch.Tensor) -> TensorDict:
        self._point = (self._point + self.speed * action.clamp(-1, 1).to(self._point.dtype)).clamp(-1, 1)
        self._t += 1
        distance = float((self._point - self._goal).norm())
        success = distance < self.radius
        truncated = self._t >= self.max_steps and not success
        out = self._observation()
        out.update(
            {
                "success": torch.tensor([success]),
                "reward": torch.tensor([-distance]),
                "terminated": torch.tensor([success]),
                "truncated": torch.tensor([truncated]),
                "done": torch.tensor([success or truncated]),
            }
        )
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._advance(tensordict.get("action"))

    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self._episode = -1

    def lookahead(self, td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        """The next step ``[M]`` for each of ``M`` candidate actions ``[M, 2]``; the env is left as it was."""
        actions = torch.as_tensor(actions)
        if actions.dim() != 2 or actions.shape[-1] != 2:
            raise ValueError(f"GoalImageEnv.lookahead: actions shape {tuple(actions.shape)}; expected (M, 2)")
        saved = self.get_sim_state()
        previews = []
        try:
            for action in actions:
                previews.append(self._advance(action))
                self.set_sim_state(saved)
        finally:
            self.set_sim_state(saved)
        return torch.stack(previews, 0)
