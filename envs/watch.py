"""Watching the monitor work: rendered MetaWorld episodes beside their live success probability.

``trainers/watch_episode.py`` and the docs tutorial use these: :func:`play_episode` plays one
seeded task variation with the token policy and an
:class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor` after it (the TorchRL rollout, the
predictor's primer on the env), rendering the scene off-screen; :func:`draw_frames` puts
each rendered scene beside the probability curve so far, the conformal threshold, the alarm
step and the true outcome; :func:`write_video` writes an MP4 and a GIF;
:func:`pick_variations` chooses the watched variations by their outcome alone.

Rendering needs an OpenGL that works without a display: ``MUJOCO_GL=osmesa`` and the
system library ``libosmesa6`` (Debian/Ubuntu: ``apt-get install libosmesa6``);
:func:`~envs.offscreen.use_osmesa` chooses it (before MuJoCo's first import, which
``import torchrl`` already makes) and :func:`~envs.offscreen.rendering_available` says
whether it is there.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Collection, Sequence

import numpy as np
import torch
from tensordict.nn import TensorDictSequential

from envs.factory import make_env
from envs.lookahead import schedule_of
from envs.offscreen import rendering_available, use_osmesa
from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.search import SamplingTokenPolicy

__all__ = ["WatchedEpisode", "Video", "use_osmesa", "rendering_available", "play_episode", "pick_variations",
           "draw_frames", "write_video"]


@dataclass
class WatchedEpisode:
    """One monitored episode.

    Attributes:
        task, variation: the MetaWorld task and its variation seed.
        success: the true outcome (the env's success flag at the last step).
        success_prob: ``[T]`` the monitor's ``"state_value"`` at each step.
        band: ``[T]`` the monitor's ``"band"`` (``delta_t``): it alarms when ``1 - success_prob > band``.
        stop: ``[T]`` bool, the monitor's ``"stop"``.
        frames: ``[N, H, W, 3]`` uint8 scenes (``None`` when not rendered).
        frame_steps: ``[N]`` the step each scene shows (the state the monitor read at that step).
    """

    task: str
    variation: int
    success: bool
    success_prob: np.ndarray
    band: np.ndarray
    stop: np.ndarray
    frames: np.ndarray | None = None
    frame_steps: np.ndarray | None = None

    @property
    def alarm_step(self) -> int | None:
        """The monitor's first alarm (``None``: none)."""
        hits = np.flatnonzero(self.stop)
        return int(hits[0]) if hits.size else None


@dataclass
class Video:
    """Frames drawn by :func:`draw_frames` and the values they were drawn from.

    Attributes:
        frames: ``[F, H, W, 3]`` uint8.
        steps: ``[F]`` the step of each frame.
        plotted: per episode, the ``[T]`` probabilities the curve of the last frame holds
            (read back from the plot, not from the episode).
        alarms: per episode, the step where the alarm line is drawn (read back from the plot;
            ``None``: no alarm line is ever shown).
        alarm_shown: ``[F, E]`` bool, whether frame ``f`` shows episode ``e``'s alarm line.
    """

    frames: np.ndarray
    steps: np.ndarray
    plotted: list[np.ndarray] = field(default_factory=list)
    alarms: list[int | None] = field(default_factory=list)
    alarm_shown: np.ndarray | None = None


def play_episode(
    policy,
    monitor: EarlyStoppingMonitor,
    task: str,
    variation: int,
    *,
    max_steps: int,
    render: bool = True,
    size: int = 240,
    frame_every: int = 1,
) -> WatchedEpisode:
    """Plays one greedy episode of ``policy`` on ``(task, variation)`` with ``monitor`` after it.

    Args:
        policy: the token policy (``envs.policy.TokenPolicy``).
        monitor: the monitor (its predictor reads the policy's outputs).
        task: a MetaWorld v3 task.
        variation: the variation seed.

    Keyword Args:
        max_steps: the episode cap.
        render: render the scene (``size`` x ``size`` pixels) at steps ``0, frame_every, ...`` and the last.
        size: frame height and width in pixels.
        frame_every: render every ``frame_every``-th step.
    """
    if isinstance(size, bool) or not isinstance(size, int) or size < 16:
        raise ValueError(f"play_episode: size={size!r}; expected an int >= 16 (pixels)")
    if isinstance(frame_every, bool) or not isinstance(frame_every, int) or frame_every < 1:
        raise ValueError(f"play_episode: frame_every={frame_every!r}; expected an int >= 1")
    if render:
        ok, why = rendering_available()
        if not ok:
            raise RuntimeError(f"play_episode: cannot render: {why}")
    env = make_env(task, variation, max_steps=max_steps)
    env.append_transform(monitor.make_tensordict_primer())
    frames, frame_steps = [], []
    try:
        td = env.reset()
        raw = schedule_of(env).current.unwrapped
        if render:
            # MetaWorld builds its renderer whatever the render mode; the mode only gates render()
            raw.render_mode = "rgb_array"
            raw.mujoco_renderer.width = raw.mujoco_renderer.height = size

        def capture(t: int) -> None:
            if render and (t % frame_every == 0):
                frames.append(raw.render().copy())
                frame_steps.append(t)

        capture(0)
        step = [0]

        def after_step(_env, _td) -> None:
            step[0] += 1
            capture(step[0])

        actor = TensorDictSequential(SamplingTokenPolicy(policy=policy), monitor)
        with torch.no_grad():
            rollout = env.rollout(max_steps, actor, tensordict=td, auto_reset=False, callback=after_step)
    finally:
        env.close()
    steps = rollout.batch_size[0]
    if render and frame_steps[-1] >= steps:  # the state after the last action: the monitor never read it
        frames.pop(), frame_steps.pop()
    return WatchedEpisode(
        task=task, variation=int(variation), success=bool(rollout["next", "success"][-1].item()),
        success_prob=rollout["state_value"].reshape(steps).numpy().astype(np.float64),
        band=rollout["band"].reshape(steps).numpy().astype(np.float64),
        stop=rollout["stop"].reshape(steps).numpy(),
        frames=np.stack(frames) if render else None,
        frame_steps=np.asarray(frame_steps, dtype=np.int64) if render else None,
    )


def pick_variations(
    outcome_of: Callable[[int], bool],
    seeds: Sequence[int],
    *,
    dataset_seeds: Collection[int],
) -> dict[bool, int]:
    """The first successful and the first failed variation among ``seeds``, tried in order.

    The rule reads each episode's true outcome and nothing else (not the monitor's alarms), so
    the failure shown is the first one met, whether the monitor catches it or not.

    Args:
        outcome_of: plays variation ``seed`` and returns whether it succeeded.
        seeds: the variation seeds to try, in order; trying stops once both outcomes are found.

    Keyword Args:
        dataset_seeds: the variation seeds of the dataset the predictor and band came from;
            a watched variation among them would show an episode the predictor may have
            trained on, so one is refused.

    Returns:
        ``{True: seed, False: seed}``, without the outcome never met.

    Raises:
        ValueError: when a seed to try is one of ``dataset_seeds``.
    """
    dataset_seeds = {int(s) for s in dataset_seeds}
    reused = sorted({int(s) for s in seeds} & dataset_seeds)
    if reused:
        raise ValueError(f"pick_variations: variation seeds {reused} are the dataset's; watched episodes must be "
                         "held out (change variation_seed_offset)")
    found: dict[bool, int] = {}
    for seed in seeds:
        found.setdefault(bool(outcome_of(int(seed))), int(seed))
        if len(found) == 2:
            break
    return found


LEGEND_WIDTH = 0.2  # share of the frame's width right of the curve, for its legend


def draw_frames(episodes: Sequence[WatchedEpisode], *, title: str = "") -> Video:
    """One frame per rendered step: each episode's scene beside its probability curve so far.

    Episodes are drawn one per row (a success and a failure: the side-by-side view); a
    shorter episode holds its last frame. The curve is ``P(success)``, the dashed line the
    conformal threshold ``1 - delta_t`` (the monitor alarms below it), the red line the
    monitor's first alarm once reached, and each row's title the true outcome.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    if not episodes or any(ep.frames is None for ep in episodes):
        raise ValueError("draw_frames: expected rendered episodes (play_episode(render=True))")
    size = episodes[0].frames.shape[1]
    rows = len(episodes)
    # Pixel sizes in multiples of 16: MP4 encoders want them, and no resize blurs the frames.
    width_px, height_px = 16 * round(2.8 * size / 16), 16 * round(1.0 * size * rows / 16 + (1 if title else 0))
    dpi = 100
    fig = plt.figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    font = max(5.0, size / 30)
    if title:
        fig.suptitle(title, fontsize=font + 1)
    panels = []
    for row, ep in enumerate(episodes):
        top = 1 - (row + 1) / rows
        scene = fig.add_axes((0.0, top, size / width_px, 1 / rows * (0.88 if title else 1)))
        scene.set_axis_off()
        image = scene.imshow(ep.frames[0])
        # the legend gets a column of its own right of the curve: inside the axes, any corner is
        # crossed by some episode's curve once it is drawn to the end
        curve_left = size / width_px + 0.08
        curve_ax = fig.add_axes((curve_left, top + 0.18 / rows, 1 - curve_left - LEGEND_WIDTH, 0.62 / rows))
        T = len(ep.success_prob)
        curve_ax.set_xlim(0, max(T - 1, 1))
        curve_ax.set_ylim(0, 1)
        curve_ax.tick_params(labelsize=font - 1)
        curve_ax.set_xlabel("step", fontsize=font, labelpad=1)
        curve_ax.set_ylabel("P(success)", fontsize=font, labelpad=1)
        curve_ax.plot(np.arange(T), 1 - ep.band, "--", color="gray", lw=0.8, label="threshold 1 - $\\delta_t$")
        (line,) = curve_ax.plot([], [], color="tab:blue", lw=1.2, label="P(success)")
        alarm = curve_ax.axvline(ep.alarm_step if ep.alarm_step is not None else 0, color="tab:red", lw=1.0,
                                 visible=False, label="alarm")
        # the alarm's entry drawn from a visible stand-in: the line itself is hidden until the alarm
        handles = [*curve_ax.get_lines()[:2], Line2D([], [], color="tab:red", lw=1.0, label="alarm")]
        curve_ax.legend(handles=handles, fontsize=font - 1.5, loc="center left", bbox_to_anchor=(1.01, 0.5),
                        frameon=False, borderaxespad=0, handlelength=1.5)
        outcome = "success" if ep.success else "failure"
        curve_ax.set_title(f"{ep.task}  (true outcome: {outcome})", fontsize=font, pad=2)
        panels.append((ep, image, line, alarm))
    # every rendered step, and each episode's last step (its whole curve, beside its last scene)
    all_steps = sorted({int(s) for ep in episodes for s in ep.frame_steps} | {len(ep.success_prob) - 1 for ep in episodes})
    frames, alarm_rows = [], []
    for step in all_steps:
        for ep, image, line, alarm in panels:
            shown = min(step, len(ep.success_prob) - 1)
            image.set_data(ep.frames[int(np.searchsorted(ep.frame_steps, shown, side="right")) - 1])
            line.set_data(np.arange(shown + 1), ep.success_prob[: shown + 1])
            alarm.set_visible(ep.alarm_step is not None and ep.alarm_step <= shown)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        alarm_rows.append([alarm.get_visible() for _, _, _, alarm in panels])
    plotted = [np.asarray(line.get_ydata(), dtype=np.float64) for _, _, line, _ in panels]
    # where the red line stands, read back from the plot: what a viewer sees, to compare with the monitor
    alarm_shown = np.asarray(alarm_rows, dtype=bool).reshape(len(all_steps), len(panels))
    alarms = [int(round(alarm.get_xdata()[0])) if alarm_shown[:, k].any() else None
              for k, (_, _, _, alarm) in enumerate(panels)]
    plt.close(fig)
    return Video(frames=np.stack(frames), steps=np.asarray(all_steps, dtype=np.int64), plotted=plotted,
                 alarms=alarms, alarm_shown=alarm_shown)


def write_video(video: Video, stem: str | os.PathLike, *, fps: int = 10, mp4: bool = True, gif: bool = True) -> list[Path]:
    """``<stem>.mp4`` (H.264 through imageio-ffmpeg) and ``<stem>.gif``; returns the paths written.

    Each file is written next to its final name and moved there whole (a failed write removes
    its partial file), so an interrupted run leaves no half-written video and keeps a previous one.
    """
    import imageio.v3 as iio

    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"write_video: fps={fps!r}; expected an int >= 1")
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for wanted, suffix in ((mp4, ".mp4"), (gif, ".gif")):
        if not wanted:
            continue
        final = stem.with_suffix(suffix)
        partial = final.with_name(final.name + ".partial" + suffix)
        try:
            if suffix == ".mp4":
                iio.imwrite(partial, video.frames, plugin="FFMPEG", extension=".mp4", fps=fps, codec="libx264")
            else:
                iio.imwrite(partial, video.frames, plugin="pillow", extension=".gif", duration=int(1000 / fps), loop=0)
        except BaseException:  # Ctrl-C or a full disk: no half-written file left behind
            partial.unlink(missing_ok=True)
            raise
        os.replace(partial, final)
        written.append(final)
    return written

