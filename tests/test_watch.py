"""Rendered monitored episodes (envs.watch, trainers/watch_episode.py).

The rendering tests need off-screen OpenGL (``libosmesa6``; conftest.py chooses it before MuJoCo's
first import): without it they skip and say why.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictSequential

from envs.factory import make_env
from envs.policy import TokenPolicy
from envs.offscreen import rendering_available
from envs.watch import draw_frames, pick_variations, play_episode, write_video
from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.search import SamplingTokenPolicy
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

RENDERING, WHY = rendering_available()
needs_rendering = pytest.mark.skipif(not RENDERING, reason=f"no off-screen rendering: {WHY}")


def make_monitor(seed=0):
    torch.manual_seed(seed)
    policy = TokenPolicy(num_tasks=10, hidden_sizes=(16,))
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8).eval()
    # a band that the untrained predictor crosses part-way, so the alarm is drawn
    return policy, EarlyStoppingMonitor(predictor=predictor, band=torch.linspace(0.2, 0.8, 6))


def test_unrendered_episode_holds_the_monitor_values_of_the_rollout():
    policy, monitor = make_monitor()
    episode = play_episode(policy, monitor, "reach-v3", 3, max_steps=7, render=False)
    # the same rollout, written out by hand
    env = make_env("reach-v3", 3, max_steps=7)
    env.append_transform(monitor.make_tensordict_primer())
    with torch.no_grad():
        rollout = env.rollout(7, TensorDictSequential(SamplingTokenPolicy(policy=policy), monitor))
    np.testing.assert_allclose(episode.success_prob, rollout["state_value"].reshape(-1).numpy(), rtol=0, atol=0)
    np.testing.assert_array_equal(episode.stop, rollout["stop"].reshape(-1).numpy())
    assert episode.frames is None and len(episode.success_prob) == 7


@needs_rendering
def test_frames_count_size_and_plotted_probability_equal_the_monitor(tmp_path):
    policy, monitor = make_monitor()
    episodes = [play_episode(policy, monitor, "reach-v3", v, max_steps=steps, size=32, frame_every=3)
                for v, steps in ((3, 8), (4, 5))]
    for ep, steps in zip(episodes, (8, 5)):
        assert ep.frames.shape == (len(range(0, steps, 3)), 32, 32, 3) and ep.frames.dtype == np.uint8
        assert ep.frame_steps.tolist() == list(range(0, steps, 3))
        assert ep.frames.std() > 0  # a scene, not a blank buffer
    video = draw_frames(episodes, title="test")
    # every rendered step of either episode, and each one's last step
    assert video.steps.tolist() == [0, 3, 4, 6, 7]
    assert video.frames.shape[0] == 5 and video.frames.shape[3] == 3
    assert video.frames.shape[1] % 16 == 0 and video.frames.shape[2] % 16 == 0
    for plotted, ep in zip(video.plotted, episodes):
        np.testing.assert_array_equal(plotted, ep.success_prob)  # what the curve holds is the monitor's reading
    assert not np.array_equal(video.frames[0], video.frames[-1])
    written = write_video(video, tmp_path / "watch", fps=5)
    assert [p.name for p in written] == ["watch.mp4", "watch.gif"]
    import imageio.v3 as iio

    gif = iio.imread(tmp_path / "watch.gif", index=None)
    assert gif.shape[:3] == video.frames.shape[:3]
    assert iio.improps(tmp_path / "watch.mp4", plugin="FFMPEG").shape[1:3] == video.frames.shape[1:3]
    assert not list(tmp_path.glob("*.partial*"))


@needs_rendering
def test_the_alarm_drawn_is_the_monitors_first_alarm():
    policy, monitor = make_monitor()
    # wide for three steps, then narrow: the untrained predictor (P near 0.5) crosses it at step 3,
    # between two rendered steps (every 2nd), so the line must stand at its own step, not a frame's
    monitor = EarlyStoppingMonitor(predictor=monitor.predictor, band=torch.tensor([0.9, 0.9, 0.9, 0.2]))
    episode = play_episode(policy, monitor, "reach-v3", 3, max_steps=9, size=32, frame_every=2)
    # the monitor's first alarm, from its own outputs: the first step where 1 - P(success) > delta_t
    first = int(np.flatnonzero(1 - episode.success_prob > episode.band)[0])
    assert first == int(np.flatnonzero(episode.stop)[0]) == episode.alarm_step
    video = draw_frames([episode])
    assert video.alarms == [first]  # where the red line stands in the plot
    # the line appears on the first frame at or after the alarm step and stays
    np.testing.assert_array_equal(video.alarm_shown[:, 0], video.steps >= first)
    assert first == 3 and video.steps.tolist() == [0, 2, 4, 6, 8]
    assert video.alarm_shown[:, 0].tolist() == [False, False, True, True, True]


@needs_rendering
def test_an_episode_without_alarm_draws_none():
    policy, _ = make_monitor()
    never = EarlyStoppingMonitor(predictor=RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8).eval(),
                                 band=torch.full((1,), 2.0))  # a failure score is at most 1: no alarm
    episode = play_episode(policy, never, "reach-v3", 3, max_steps=5, size=32, frame_every=2)
    video = draw_frames([episode])
    assert episode.alarm_step is None and video.alarms == [None] and not video.alarm_shown.any()


def test_the_watched_failure_is_the_first_held_out_one_by_outcome_alone():
    outcomes = {11: True, 12: False, 13: False, 14: True}
    played = []

    def outcome_of(seed):
        played.append(seed)
        return outcomes[seed]

    found = pick_variations(outcome_of, [11, 12, 13, 14], dataset_seeds={1, 2, 3})
    assert found == {True: 11, False: 12} and played == [11, 12]  # stops once both are found
    # a seed of the dataset (one the predictor may have trained on) is refused before any episode
    played.clear()
    with pytest.raises(ValueError, match=r"\[12\] are the dataset's"):
        pick_variations(outcome_of, [11, 12], dataset_seeds={12})
    assert played == []


def test_the_default_config_watches_variations_outside_its_dataset():
    from hydra import compose, initialize_config_dir

    from envs.factory import variation_seed
    from envs.rollouts import episode_plan
    from trainer_scripts import TRAINERS

    for name in ("watch_episode", "watch_episode_ci"):
        with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
            cfg = compose(name, overrides=["run_dir=/tmp/unused"])
        data = cfg.dataset
        plan = episode_plan(data.suite, list(data.tasks), int(data.num_episodes), int(data.seed))
        dataset_seeds = {spec.variation_seed for spec in plan}
        watched = [variation_seed(int(cfg.variation_seed_offset) + int(cfg.split.seed), cfg.task, i)
                   for i in range(int(cfg.max_variations))]
        assert len(dataset_seeds) == len(data.tasks) * int(data.num_episodes)
        assert not dataset_seeds & set(watched)  # none of them is one the predictor trained on (nor the band's)


def test_bad_settings_are_refused_before_any_work():
    policy, monitor = make_monitor()
    with pytest.raises(ValueError, match="size=8"):
        play_episode(policy, monitor, "reach-v3", 3, max_steps=5, size=8)
    with pytest.raises(ValueError, match="frame_every=0"):
        play_episode(policy, monitor, "reach-v3", 3, max_steps=5, frame_every=0)
    with pytest.raises(ValueError, match="fps=0"):
        write_video(None, "unused", fps=0)
    with pytest.raises(ValueError, match="rendered episodes"):
        draw_frames([])


@pytest.mark.parametrize("override, match", [
    (["render.size=8"], r"render.size"),
    (["render.frame_every=0"], r"render.frame_every"),
    (["alpha=1.5"], r"alpha"),
    (["method=max_prob"], r"method='max_prob'"),
    (["method=RNN-TDQC-progress"], r"method='RNN-TDQC-progress' reads 'task_progress', derived when a dataset"),
    (["task=no-such-task"], r"no-such-task"),
    (["mp4=false", "gif=false"], r"nothing to write"),
    (["train.epochs=0"], r"train.epochs"),
    (["split.unseen_tasks=[reach-v3]"], r"split.unseen_tasks: \['reach-v3'\] are not among dataset.tasks"),
])
def test_watch_episode_checks_its_config_before_any_work(override, match):
    from hydra import compose, initialize_config_dir

    from envs.configs import validate
    from trainer_scripts import TRAINERS

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        for name in ("watch_episode", "watch_episode_ci"):
            validate(compose(name, overrides=["run_dir=/tmp/unused"]))  # the shipped configs pass
        bad = compose("watch_episode", overrides=["run_dir=/tmp/unused", *override])
    with pytest.raises(ValueError, match=match):
        validate(bad)


def test_a_failed_write_keeps_the_previous_video_and_leaves_no_partial_file(tmp_path, monkeypatch):
    import imageio.v3 as iio

    from envs.watch import Video

    video = Video(frames=np.zeros((2, 16, 16, 3), dtype=np.uint8), steps=np.arange(2))
    write_video(video, tmp_path / "watch", fps=5, mp4=False)
    before = (tmp_path / "watch.gif").read_bytes()

    def full_disk(path, *args, **kwargs):
        Path(path).write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(iio, "imwrite", full_disk)
    with pytest.raises(OSError, match="No space"):
        write_video(video, tmp_path / "watch", fps=5, mp4=False)
    assert (tmp_path / "watch.gif").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["watch.gif"]
