"""Watch the monitor work: a rendered MetaWorld episode beside its live success probability.

    python trainers/watch_episode.py                                 # a success and a failure of push-v3
    python trainers/watch_episode.py --config-name watch_episode_ci  # CI (small frames, a few seconds)
    python trainers/watch_episode.py side_by_side=false variation=3  # one given variation
    python trainers/watch_episode.py predictor_from=<action_search run>

Rendering is off-screen: ``MUJOCO_GL=osmesa`` (set here) and the system library
``libosmesa6`` (``apt-get install libosmesa6``).

1. build or load the cached token policy and labelled dataset (the calibration experiment's,
   ``dataset`` group), split its tasks seen/unseen with ``split_by_task`` (``split.unseen_tasks``
   names the held-out tasks; the default holds out the other task, so the predictor learns the
   watched one);
2. load the predictor (``predictor_from``: an ``action_search`` run; else the cache) or train
   a small one on the split's training episodes with offline_calibrate's code and cache it;
3. fit a functional conformal band at ``alpha`` on the failure scores of the successful
   episodes outside training, and put predictor and band in an ``EarlyStoppingMonitor``;
4. play seeded variations of ``task`` greedily (unrendered) until a success and a failure
   are found (``side_by_side``: the first of each, by outcome alone, never by alarm; the
   variations are never the dataset's), then play them again rendered, the monitor stepping in
   the TorchRL rollout; draw each frame (scene, P(success) so far, threshold, alarm, true
   outcome) and write ``watch.mp4``, ``watch.gif`` and ``watch.json`` (the values drawn) in
   the run folder, and the video to the run's logger.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
import sys
import time

from envs.offscreen import rendering_available, use_osmesa

use_osmesa()  # before MuJoCo's first import (torchrl's import makes it): off-screen rendering

from omegaconf import DictConfig, OmegaConf  # noqa: E402
import torch  # noqa: E402
from torchrl.record.loggers import generate_exp_name  # noqa: E402

from envs.cache import cache_home  # noqa: E402
from envs.configs import validate  # noqa: E402
from envs.factory import variation_seed  # noqa: E402
from envs.search_experiment import load_inputs, load_predictors, save_predictors, train_predictors  # noqa: E402
from envs.suites import suite_tasks  # noqa: E402
from envs.watch import draw_frames, pick_variations, play_episode, write_video  # noqa: E402
from torchrl_tdqc.conformal import EarlyStoppingMonitor, FunctionalConformalBand  # noqa: E402
from torchrl_tdqc.data import split_by_task, to_padded_episodes  # noqa: E402
from torchrl_tdqc.experiment.cli import hydra_cli  # noqa: E402
from torchrl_tdqc.experiment.inputs import resolve_split  # noqa: E402
from torchrl_tdqc.experiment.loggers import make_logger  # noqa: E402
from torchrl_tdqc.experiment.methods import METHODS  # noqa: E402
from torchrl_tdqc.training import predict_padded  # noqa: E402


def predictor_for(cfg: DictConfig, split, dataset_path: Path) -> torch.nn.Module:
    """The watched predictor: from ``predictor_from``, else the cache, else trained and cached."""
    method, seed = str(cfg.method), int(cfg.split.seed)
    if cfg.predictor_from is not None:
        return load_predictors([method], seed, str(cfg.predictor_from))[method]
    key = json.dumps(dict(dataset=Path(dataset_path).name, split=OmegaConf.to_container(cfg.split, resolve=True),
                          train=OmegaConf.to_container(cfg.train, resolve=True), method=method), sort_keys=True)
    folder = cache_home() / "predictors" / f"watch-{hashlib.sha256(key.encode()).hexdigest()[:10]}"
    if (folder / "predictors" / f"seed{seed}" / f"{method}.pt").is_file():
        return load_predictors([method], seed, str(folder))[method]
    if cfg.offline:
        raise FileNotFoundError(f"offline=true: no cached predictor in {folder}; run once without offline=true")
    print(f"training {method} (seed {seed}) on {split.train.batch_size[0]} steps of the seen tasks' episodes")
    nets, _ = train_predictors([method], split, seed, cfg)
    save_predictors(nets, {method: split.train.get(METHODS[method].in_key).shape[1:]}, seed, cfg, folder)
    return nets[method]


def fit_band(predictor, split, alpha: float, seed: int) -> FunctionalConformalBand:
    """The band on the failure scores of the successful episodes the predictor was not trained on."""
    calibration = to_padded_episodes(torch.cat([split.val_seen, split.unseen]))
    failure = 1.0 - predict_padded(predictor, calibration)
    return FunctionalConformalBand(alpha, seed=seed).fit(
        failure, calibration["mask"], success=calibration["success"][:, 0].reshape(-1)
    )


@hydra_cli(config_name="watch_episode")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    started = time.perf_counter()
    validate(cfg)
    ok, why = rendering_available()
    if not ok:
        raise SystemExit(f"watch_episode: cannot render off-screen: {why}")
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(cfg.logger, run_dir, exp_name=generate_exp_name("watch_episode", run_dir.name))

    policy, dataset, metadata, dataset_path = load_inputs(cfg)
    suite = str(metadata.get("suite") or cfg.dataset.get("suite"))
    task = str(cfg.task)
    if task not in suite_tasks(suite):
        raise ValueError(f"task={task!r} is not a task of suite {suite!r}: {list(suite_tasks(suite))}")
    split_args = {k: v for k, v in OmegaConf.to_container(cfg.split, resolve=True).items() if k != "seed"}
    split = split_by_task(dataset, seed=int(cfg.split.seed), **resolve_split(split_args, metadata, path=dataset_path))
    names = list(metadata.get("tasks") or [])
    seen = task in names and names.index(task) in split.seen_tasks
    predictor = predictor_for(cfg, split, dataset_path).eval()
    band = fit_band(predictor, split, float(cfg.alpha), int(cfg.split.seed))
    monitor = EarlyStoppingMonitor(predictor=predictor, band=band)

    seeds = [variation_seed(int(cfg.variation_seed_offset) + int(cfg.split.seed), task, i)
             for i in range(int(cfg.max_variations) if cfg.side_by_side else int(cfg.variation) + 1)]
    max_steps = int(cfg.max_steps)
    # the dataset's variations (the predictor trained on some, the band fitted on others): never watched;
    # an imported dataset may not list them (held_out: None, unknown)
    dataset_seeds = {int(ep["variation_seed"]) for ep in metadata.get("episodes") or [] if "variation_seed" in ep}
    known = bool(dataset_seeds)
    if cfg.side_by_side:
        # greedy episodes are deterministic: found unrendered, replayed rendered
        found = pick_variations(
            lambda seed: play_episode(policy, monitor, task, seed, max_steps=max_steps, render=False).success,
            seeds, dataset_seeds=dataset_seeds)
        chosen = [found[k] for k in (True, False) if k in found]
        if len(found) < 2:
            missing = "success" if True not in found else "failure"
            print(f"side_by_side: no {missing} among the first {len(seeds)} variations of {task}; showing one episode")
    else:
        chosen = [seeds[-1]]
        pick_variations(lambda seed: True, chosen, dataset_seeds=dataset_seeds)  # refuses a dataset variation
    render = cfg.render
    episodes = [play_episode(policy, monitor, task, seed, max_steps=max_steps, size=int(render.size),
                             frame_every=int(render.frame_every)) for seed in chosen]
    video = draw_frames(episodes, title=f"{cfg.method} monitor, alpha = {float(cfg.alpha):g}")
    # the red line a viewer sees must be the monitor's first alarm (CI runs this check end to end)
    if video.alarms != [ep.alarm_step for ep in episodes]:
        raise RuntimeError(f"watch_episode: alarm lines drawn at {video.alarms}, the monitor's first alarms at "
                           f"{[ep.alarm_step for ep in episodes]}")
    written = write_video(video, run_dir / "watch", fps=int(render.fps), mp4=bool(cfg.mp4), gif=bool(cfg.gif))

    summary = dict(
        task=task, method=str(cfg.method), alpha=float(cfg.alpha), dataset=str(dataset_path),
        frames=int(video.frames.shape[0]), frame_size=list(video.frames.shape[1:3]),
        files=[p.name for p in written], seconds=round(time.perf_counter() - started, 1), command=" ".join(sys.argv),
        config=OmegaConf.to_container(cfg, resolve=True),
        task_seen=seen, calibration_successes=int(band.num_fit_ + band.num_calibration_),
        episodes=[dict(variation=ep.variation, held_out=(ep.variation not in dataset_seeds) if known else None,
                       success=ep.success, alarm_step=ep.alarm_step, alarm_step_drawn=drawn, steps=len(ep.success_prob),
                       success_prob=ep.success_prob.tolist(), band=ep.band.tolist(),
                       frame_steps=ep.frame_steps.tolist())
                  for ep, drawn in zip(episodes, video.alarms)],
    )
    (run_dir / "watch.json").write_text(json.dumps(summary, indent=2))
    if logger is not None:
        for k, ep in enumerate(episodes):
            tag = f"watch/{'success' if ep.success else 'failure'}{k}"
            for t, value in enumerate(ep.success_prob):
                logger.log_scalar(f"{tag}/success_prob", float(value), step=t)
        mp4 = run_dir / "watch.mp4"
        if type(logger).__name__ == "WandbLogger" and mp4.is_file():
            import wandb

            # a file path: wandb copies it (an array would need moviepy to encode)
            logger.experiment.log({"watch/video": wandb.Video(str(mp4), format="mp4")})
    print(f"{cfg.method} on {task} ({'a seen' if seen else 'an unseen'} task), band at alpha = {float(cfg.alpha):g} on "
          f"{summary['calibration_successes']} held-out successes")
    for ep in episodes:
        outcome = "success" if ep.success else "failure"
        print(f"{task} variation {ep.variation}{' (held out)' if known else ''}: {outcome} after "
              f"{len(ep.success_prob)} steps, first alarm at step {ep.alarm_step}")
    print(f"{video.frames.shape[0]} frames of {video.frames.shape[2]}x{video.frames.shape[1]}: "
          f"{', '.join(str(run_dir / p.name) for p in written)} ({summary['seconds']} s)")


if __name__ == "__main__":
    main()
