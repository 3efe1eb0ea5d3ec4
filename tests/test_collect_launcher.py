"""A rollout collection through a launcher (a local pool, Ray) makes the default collector's dataset.

Tiny collections (two tasks, a few 20-step episodes of an untrained policy): what is
checked is that every path gives the same tensors and metadata, resumes, and refuses a
bad launcher, not the policy.
"""
from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir
from trainer_scripts import TRAINERS, load_trainer

from envs.policy import TokenPolicy
from envs.rollouts import collect_dataset
from torchrl_tdqc.data import load_dataset
from torchrl_tdqc.experiment.launchers import LocalLauncher, make_launcher
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

TINY = dict(suite="mt10", tasks=["reach-v3", "push-v3"], num_episodes=3, max_steps=20, shard_size=2, progress=False)


def _policy() -> TokenPolicy:
    torch.manual_seed(0)
    return TokenPolicy(num_tasks=10)


def assert_same_dataset(a, b) -> None:
    (td_a, meta_a), (td_b, meta_b) = load_dataset(a), load_dataset(b)
    keys = set(td_a.keys(True, True))
    assert keys == set(td_b.keys(True, True))
    for key in keys:
        assert td_a[key].dtype == td_b[key].dtype and torch.equal(td_a[key], td_b[key]), key
    strip = lambda meta: {k: v for k, v in meta.items() if k != "command"}  # noqa: E731
    assert strip(meta_a) == strip(meta_b)


@pytest.fixture(scope="module")
def default_dataset(tmp_path_factory):
    """The default path's dataset: the 2-worker TorchRL collector in this process."""
    return collect_dataset(_policy(), tmp_path_factory.mktemp("default") / "data", **TINY)


def test_the_local_pool_launcher_collects_the_default_dataset(default_dataset, tmp_path):
    launcher = LocalLauncher(num_workers=2, progress=False)
    try:
        path = collect_dataset(_policy(), tmp_path / "pool", launcher=launcher, **TINY)
    finally:
        launcher.close()
    assert_same_dataset(default_dataset, path)
    assert not (tmp_path / "pool.partial").exists()


def test_an_interrupted_launcher_collection_resumes_to_the_default_dataset(default_dataset, tmp_path):
    launcher = LocalLauncher(num_workers=1, progress=False)  # in this process: the same jobs, one after the other
    path = tmp_path / "resumed"
    assert collect_dataset(_policy(), path, launcher=launcher, max_new_episodes=1, **TINY) is None
    shards = sorted((tmp_path / "resumed.partial").glob("shard-*"))
    assert len(shards) == 1  # one chunk sent, one shard written (the others were never started)
    assert load_dataset(collect_dataset(_policy(), path, launcher=launcher, **TINY))[1]["num_episodes"] == 6
    assert_same_dataset(default_dataset, path)


def test_the_default_path_resumes_a_launcher_collection(default_dataset, tmp_path):
    path = tmp_path / "mixed"
    assert collect_dataset(_policy(), path, launcher=LocalLauncher(progress=False), max_new_episodes=3, **TINY) is None
    assert_same_dataset(default_dataset, collect_dataset(_policy(), path, **TINY))


@pytest.mark.slow
def test_a_ray_launcher_collects_the_default_dataset(default_dataset, tmp_path):
    pytest.importorskip("ray")
    from torchrl_tdqc.experiment.launchers import RayLauncher

    launcher = RayLauncher(num_cpus=2, progress=False)
    try:
        path = collect_dataset(_policy(), tmp_path / "ray", launcher=launcher, **TINY)
        assert launcher.started  # by the collection's first jobs
    finally:
        launcher.close()
    import ray

    assert not ray.is_initialized() and not launcher.started
    assert_same_dataset(default_dataset, path)


def test_a_ray_launcher_starts_nothing_until_a_job_needs_it(default_dataset, monkeypatch):
    pytest.importorskip("ray")
    import ray

    from envs import datasets
    from torchrl_tdqc.experiment.launchers import RayLauncher

    launcher = RayLauncher(num_cpus=2, progress=False)
    assert not launcher.started and not ray.is_initialized()
    # a cached dataset: rollout_dataset returns it without a job, so the cluster never starts
    monkeypatch.setattr(datasets, "dataset_path", lambda *args, **kwargs: default_dataset)
    assert datasets.rollout_dataset("mt10", tasks=TINY["tasks"], num_episodes=3, max_steps=20, progress=False,
                                    launcher=launcher) == default_dataset
    assert not launcher.started and not ray.is_initialized()
    launcher.close()  # nothing was started: nothing to stop
    assert not ray.is_initialized()


def test_a_bad_launcher_is_refused(tmp_path):
    with pytest.raises(TypeError, match="has no imap_unordered"):
        collect_dataset(_policy(), tmp_path / "bad", launcher=object(), **TINY)
    assert not (tmp_path / "bad.partial").exists()  # refused before any work
    with pytest.raises(ValueError, match="launcher.name='slurm'"):
        make_launcher({"name": "slurm"})
    from envs.configs import validate

    validate(_collect_cfg())  # no launcher: the default collector
    validate(_collect_cfg("launcher=ray", "launcher.num_cpus=2"))
    for overrides, message in ((["launcher=local", "launcher.num_workers=0"], "launcher.num_workers=0"),
                               (["launcher=local", "launcher.name=slurm"], "launcher.name='slurm'"),
                               (["launcher=ray", "launcher.num_cpus_per_job=0"], "launcher.num_cpus_per_job=0"),
                               (["launcher=ray", "launcher.num_cpus=-1"], "launcher.num_cpus=-1")):
        with pytest.raises(ValueError, match=message):
            validate(_collect_cfg(*overrides))


def _collect_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose("collect_rollouts", overrides=list(overrides))


@pytest.mark.parametrize("launcher", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_offline_calibrate_collects_on_a_ray_launcher_only(tmp_path, monkeypatch, launcher):
    if launcher == "ray":
        pytest.importorskip("ray")
    offline_calibrate = load_trainer("offline_calibrate")
    seen = {}

    class Stop(Exception):
        pass

    def record(*args, **kwargs):
        seen["launcher"] = kwargs.get("launcher")
        raise Stop

    monkeypatch.setattr(offline_calibrate, "prepare_dataset", record)
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        cfg = compose("offline_calibrate", overrides=[f"run_dir={tmp_path / 'run'}", "logger=none", "progress=false",
                                                      f"launcher={launcher}",
                                                      "launcher.num_workers=1" if launcher == "local" else
                                                      "launcher.num_cpus=1"])
    with pytest.raises(Stop):
        offline_calibrate.run(cfg)
    # locally the collector's own workers collect (the default path); on Ray the cluster does
    assert (seen["launcher"] is None) if launcher == "local" else (seen["launcher"].name == "ray")


@pytest.mark.parametrize("launcher", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_transfer_curve_collects_a_missing_dataset_on_a_ray_launcher_only(tmp_path, monkeypatch, launcher):
    if launcher == "ray":
        pytest.importorskip("ray")
    load_trainer("offline_calibrate")  # the sibling script transfer_curve imports
    transfer_curve = load_trainer("transfer_curve")
    seen = {}

    def missing(*args, offline, launcher=None, **kwargs):
        if offline:
            raise FileNotFoundError("not cached")
        seen["launcher"] = launcher
        raise KeyboardInterrupt  # stop there: nothing below is under test

    monkeypatch.setattr(transfer_curve, "prepare_dataset", missing)
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        cfg = compose("transfer_curve", overrides=[f"run_dir={tmp_path / 'run'}", "logger=none", "progress=false",
                                                   "dataset=mt10", f"launcher={launcher}",
                                                   "launcher.num_workers=1" if launcher == "local" else
                                                   "launcher.num_cpus=1"])
    with pytest.raises(KeyboardInterrupt):
        transfer_curve._dataset(cfg)
    assert (seen["launcher"] is None) if launcher == "local" else (seen["launcher"].name == "ray")
    if launcher == "ray":
        import ray

        assert not ray.is_initialized()  # closed before the points would start theirs
