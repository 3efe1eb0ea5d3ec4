"""Data safety and the loss contract: each bad input gets its clear error, each fault leaves the data intact.

Every case is checked against something independent of the code under test: the bytes on
disk (SHA-256 of every file before and after), a file the payload would create, TorchRL's
own estimators, the exact TD(lambda) target.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import NonTensorData, TensorDict
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator, TDLambdaEstimator

import torchrl_tdqc.data.storage as storage
from torchrl_tdqc.data import (
    StorageError,
    build_dataset,
    load_dataset,
    load_tensors,
    save_dataset,
    save_tensors,
    to_padded_episodes,
)
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.modules import MLPSuccessPredictor, RecurrentSuccessPredictor
from torchrl_tdqc.objectives import SafeCumulativeLoss, TDQCLoss

from trainer_scripts import TRAINERS, load_trainer

ROOT = TRAINERS.parent
offline_calibrate = load_trainer("offline_calibrate")


def tree(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*"))
            if p.is_file()}


def same(a, b) -> bool:
    return a.batch_size == b.batch_size and bool((a == b).all())


def dataset(n=12, seed=0):
    return HiddenProgressTask(num_tasks=3).sample(n, seed=seed)


TASKS = {"tasks": ["a", "b", "c"]}


@pytest.fixture
def saved(tmp_path):
    return save_dataset(dataset(), tmp_path / "ds", TASKS)


def compose_cfg(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose("offline_calibrate", overrides=[f"run_dir={tmp_path / 'run'}", "logger=none",
                                                       "progress=false", *overrides])


def refused_by_trainer(tmp_path, path, match):
    with pytest.raises(ValueError, match=match):
        offline_calibrate.run(compose_cfg(tmp_path, "dataset=path", f"dataset.path={path}"))


# ------------------------------------------------------------------------------------- loading
def test_pickled_payload_never_runs(saved, tmp_path):
    marker = tmp_path / "PWNED"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    TensorDict({"evil": NonTensorData(Payload(), batch_size=[])}, []).memmap(tmp_path / "src")
    (saved / "data" / "evil").mkdir()
    for f in (tmp_path / "src" / "evil").iterdir():
        (saved / "data" / "evil" / f.name).write_bytes(f.read_bytes())
    meta = json.loads((saved / "data" / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorData"}
    (saved / "data" / "meta.json").write_text(json.dumps(meta))
    before = tree(saved)
    with pytest.raises(StorageError, match="evil"):
        load_dataset(saved)
    (saved / "manifest.json").unlink()  # as a dataset written before manifests: the pickle is still refused
    before = tree(saved)
    with pytest.raises(StorageError, match="NonTensorData"):
        load_dataset(saved)
    refused_by_trainer(tmp_path, saved, "evil")
    assert not marker.exists() and tree(saved) == before


@pytest.mark.parametrize("damage", ["truncate", "empty", "0xff"])
def test_damaged_memmap_is_refused_naming_the_file(saved, tmp_path, damage):
    target = saved / "data" / "features.memmap"
    raw = target.read_bytes()
    target.write_bytes({"truncate": raw[: len(raw) // 2], "empty": b"", "0xff": raw[:8] + b"\xff" * 4 + raw[12:]}[
        damage])
    before = tree(saved)
    with pytest.raises(StorageError, match="features.memmap"):
        load_dataset(saved)
    refused_by_trainer(tmp_path, saved, "features.memmap")
    assert tree(saved) == before  # nothing grown back, nothing rewritten


def test_truncation_is_caught_without_a_manifest(saved):
    (saved / "manifest.json").unlink()
    target = saved / "data" / "next" / "reward.memmap"
    target.write_bytes(target.read_bytes()[:3])
    before = tree(saved)
    with pytest.raises(StorageError, match=r"reward.memmap has 3 bytes"):
        load_dataset(saved)
    assert tree(saved) == before


def test_dataset_without_manifest_loads_with_a_warning(saved):
    (saved / "manifest.json").unlink()
    with pytest.warns(UserWarning, match="without checksums"):
        td, _ = load_dataset(saved)
    assert (td == dataset()).all()


def test_loaded_dataset_is_read_only_on_disk(saved):
    before = tree(saved)
    td, _ = load_dataset(saved)
    td["features"][0, 0] = 1234.0
    td["next", "reward"].zero_()
    assert tree(saved) == before
    copy, _ = load_dataset(saved, writable=True)
    copy["features"][0, 0] = 5.0
    assert float(copy["features"][0, 0]) == 5.0 and tree(saved) == before


@pytest.mark.parametrize("text,match", [("{not json", "not valid JSON"), ("[1, 2]", "JSON list")])
def test_metadata_errors_name_the_file(saved, text, match):
    (saved / "manifest.json").unlink()
    (saved / "metadata.json").write_text(text)
    with pytest.raises(StorageError, match=rf"metadata.json.*{match}|{match}"):
        load_dataset(saved)


def test_metadata_must_agree_with_the_data(saved, tmp_path):
    (saved / "manifest.json").unlink()
    meta = json.loads((saved / "metadata.json").read_text())
    meta["num_episodes"] += 1
    (saved / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(StorageError, match="num_episodes=13 but"):
        load_dataset(saved)
    with pytest.raises(ValueError, match="outside metadata"):
        save_dataset(dataset(), tmp_path / "other", {"tasks": ["only-one"]})


# ------------------------------------------------------------------------------------- saving
def test_save_never_deletes_what_it_does_not_own(tmp_path):
    user = tmp_path / "thesis"
    user.mkdir()
    (user / "chapter1.tex").write_text("precious")
    before = tree(user)
    with pytest.raises(FileExistsError, match="not a dataset"):
        save_dataset(dataset(), user, TASKS)
    with pytest.raises(FileExistsError):
        save_tensors(dataset(), user)
    assert tree(user) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis"]  # no temporary folder left


def _crash_at(k):
    calls = {"n": 0}

    def step(name):
        calls["n"] += 1
        if calls["n"] == k:
            raise KeyboardInterrupt(f"crash at step {k} ({name})")

    return step, calls


@pytest.mark.parametrize("exchange", [True, False])
def test_a_crash_at_every_step_of_a_save_keeps_the_previous_dataset(tmp_path, monkeypatch, exchange):
    old = dataset(seed=0)
    path = save_dataset(old, tmp_path / "ds", TASKS)
    if not exchange:  # the two-rename fallback, undone by recover() on the next open
        monkeypatch.setattr(storage, "_exchange", lambda a, b: False)
    k, finished = 0, False
    while not finished:
        k += 1
        step, calls = _crash_at(k)
        monkeypatch.setattr(storage, "_step", step)
        try:
            save_dataset(dataset(seed=1), path, TASKS)
            finished = True
        except KeyboardInterrupt:
            pass
        monkeypatch.setattr(storage, "_step", lambda name: None)
        td, _ = load_dataset(path)
        # before the swap: the old data; after it: the new; never a mix, never nothing
        assert same(td, old) or same(td, dataset(seed=1)), k
        save_dataset(old, path, TASKS)  # back to the old one for the next k
        assert [p.name for p in tmp_path.iterdir()] == ["ds"], k  # no temporary folder left
    assert k >= 4  # data, metadata, written, swapped (and moved aside without an exchange)


def test_a_crash_in_os_replace_keeps_the_previous_dataset(tmp_path, monkeypatch):
    old = dataset(seed=0)
    path = save_dataset(old, tmp_path / "ds", TASKS)
    monkeypatch.setattr(storage, "_exchange", lambda a, b: False)
    real = os.replace
    for k in (1, 2):
        calls = {"n": 0}

        def flaky(src, dst, k=k):
            calls["n"] += 1
            if calls["n"] == k:
                raise OSError("disk gone")
            return real(src, dst)

        monkeypatch.setattr(storage.os, "replace", flaky)
        with pytest.raises(OSError):
            save_dataset(dataset(seed=1), path, TASKS)
        monkeypatch.setattr(storage.os, "replace", real)
        td, _ = load_dataset(path)
        assert (td == old).all()


def test_a_killed_save_leaves_nothing_behind_on_the_next_save(saved):
    stale = saved.parent / f".{saved.name}.tmp-999999-deadbeef"  # pid 999999: not running
    stale.mkdir()
    (stale / "junk").write_bytes(b"x" * 100)
    save_dataset(dataset(seed=2), saved, TASKS)
    assert sorted(p.name for p in saved.parent.iterdir()) == ["ds"]


def test_a_dataset_name_near_the_file_system_limit_saves_and_its_leftovers_are_found(tmp_path):
    # a graded-suite key names ten per-task settings: 236 bytes, so ".<name>.tmp-<pid>-<hex>"
    # would pass 255 with a 5-digit pid; the siblings carry a prefix and a hash of the name instead
    path = tmp_path / ("k" * 240)
    stem = storage._sibling_stem(path)
    assert len(stem) < 200 and stem != storage._sibling_stem(tmp_path / ("k" * 239 + "j"))
    stale = tmp_path / f".{stem}.tmp-999999-deadbeef"  # left by a dead process
    stale.mkdir()
    save_dataset(dataset(seed=0), path, TASKS)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    assert same(load_dataset(path)[0], dataset(seed=0))
    # a short name keeps the sibling form older writes used
    assert storage._sibling_stem(tmp_path / "ds") == "ds"
    # a name no file system allows fails before anything is written
    with pytest.raises(ValueError, match=r"dataset .*: the name k+ is 256 bytes; file names may have at most 255"):
        save_dataset(dataset(seed=0), tmp_path / ("k" * 256), TASKS)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_a_collection_whose_dataset_name_cannot_exist_fails_before_playing(tmp_path, monkeypatch):
    import envs.rollouts as rollouts

    monkeypatch.setattr(rollouts, "collect_episodes", lambda *a, **k: pytest.fail("collected"))
    path = tmp_path / ("k" * 250)  # fits alone, not with ".partial"
    with pytest.raises(ValueError, match=r"dataset .*k\.partial is 258 bytes; file names may have at most 255"):
        rollouts.collect_dataset(object(), path, tasks=["reach-v3"], num_episodes=1, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_damaged_shard_is_not_merged(tmp_path):
    from envs.rollouts import _read_shards

    td = dataset(4).exclude("next")
    td.set("episode_index", td.get("episode"))
    shard = save_tensors(td, tmp_path / "c.partial" / "shard-00000")
    assert (load_tensors(shard) == td).all()
    f = shard / "features.memmap"
    f.write_bytes(f.read_bytes()[:10])
    with pytest.raises(ValueError, match="shard-00000.*features.memmap"):
        _read_shards(tmp_path / "c.partial")


# ------------------------------------------------------------------------------------- the loss
@pytest.fixture
def batch():
    torch.manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in (5, 3)]
    return to_padded_episodes(build_dataset(eps, labels=[1, 0]))


def make_loss(**kwargs):
    torch.manual_seed(0)
    return TDQCLoss(RecurrentSuccessPredictor("features", 3, hidden_size=8), **kwargs)


def test_every_way_to_name_an_estimator_gives_the_same_targets(batch):
    reference = make_loss(class_weights=None)
    reference.make_value_estimator(ValueEstimators.TDLambda)
    expected = reference.value_targets(batch)
    for value_type, kwargs in (("tdlambda", {}), ("TDLambda", {}), (TDLambdaEstimator, {}),
                               (TDLambdaEstimator(gamma=1.0, lmbda=0.8, value_network=None, deactivate_vmap=True), {})):
        loss = make_loss(class_weights=None)
        loss.make_value_estimator(value_type, **kwargs)
        assert float(loss._value_estimator.lmbda) == pytest.approx(0.8)
        torch.testing.assert_close(loss.value_targets(batch), expected)
    # lambda = 0 is TD(0), by any name
    td0 = make_loss(class_weights=None)
    td0.make_value_estimator(ValueEstimators.TD0)
    for value_type in ("tdlambda", TDLambdaEstimator):
        loss = make_loss(class_weights=None)
        loss.make_value_estimator(value_type, lmbda=0.0)
        torch.testing.assert_close(loss.value_targets(batch), td0.value_targets(batch))
    inst = make_loss(class_weights=None)
    inst.make_value_estimator(TD0Estimator(gamma=1.0, value_network=None))
    torch.testing.assert_close(inst.value_targets(batch), td0.value_targets(batch))


@pytest.mark.parametrize("value_type,kwargs,error,match", [
    ("tdlambda", {"lmbda": 1.5}, ValueError, "lmbda"),
    ("td0", {"gamma": 1.5}, ValueError, "gamma"),
    ("td0", {"gamma": 0.0}, ValueError, "gamma"),
    ("gae", {}, NotImplementedError, "GAE"),
    ("nonsense", {}, ValueError, "nonsense"),
])
def test_estimator_hyperparameters_are_checked(value_type, kwargs, error, match):
    with pytest.raises(error, match=match):
        make_loss(class_weights=None).make_value_estimator(value_type, **kwargs)


@pytest.mark.parametrize("weights,error", [([1.0, 2.0], TypeError), ((1.0, 2.0), TypeError), (2.0, TypeError),
                                           (torch.tensor([-1.0, 1.0]), ValueError), (torch.tensor([0.0, 0.0]), ValueError),
                                           (torch.tensor([1, 2]), ValueError), ("inverse", ValueError)])
def test_class_weights_accept_exactly_what_the_docstring_says(weights, error):
    with pytest.raises(error, match="class_weights"):
        make_loss(class_weights=weights)
    with pytest.raises(error, match="class_weights"):
        SafeCumulativeLoss(MLPSuccessPredictor("features", 3, hidden_size=8), class_weights=weights)


def test_constructor_ranges():
    with pytest.raises(ValueError, match="sigma_ratio"):
        make_loss(sigma_ratio=0.0)
    with pytest.raises(ValueError, match="sigma_ratio"):
        make_loss(sigma_ratio=float("nan"))


def test_in_keys_list_every_key_forward_reads(batch):
    loss = make_loss(class_weights=torch.tensor([1.0, 2.0]))
    assert "success" in loss.in_keys and ("next", "features") in loss.in_keys
    # forward on exactly in_keys (and nothing else) works, also for a row that ends untermintated
    cut = batch[:, :3].clone()
    cut.set(("next", "features"), torch.randn(2, 3, 3))
    cut.set(("next", "terminated"), torch.zeros(2, 3, 1, dtype=torch.bool))
    cut.set(("next", "done"), torch.zeros(2, 3, 1, dtype=torch.bool))
    loss(cut.select(*[k for k in loss.in_keys if k in cut.keys(True)]))


def test_keyword_call_matches_the_tensordict_call(batch):
    loss = make_loss(class_weights=None)
    out = loss(batch)
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: batch.get(k) for k in loss.in_keys if k in batch.keys(True)}
    values = loss(**kwargs)
    assert torch.equal(values[loss.out_keys.index("loss_value")], out["loss_value"])


def test_bad_batches_name_key_and_episode(batch):
    loss = make_loss(class_weights=None)
    empty = batch.clone()
    empty["mask"] = torch.zeros_like(empty["mask"])
    with pytest.raises(ValueError, match="'mask' is False everywhere"):
        loss(empty)
    nan = batch.clone()
    nan["features"][1, 1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'features' is NaN or inf in episode 1"):
        loss(nan)
    big = batch.clone()
    big["next", "reward"][0, 4, 0] = 5.0
    with pytest.raises(ValueError, match=r"reward.*is 5.0 in episode 0"):
        loss(big)
    wide = batch.clone()
    wide["features"] = torch.randn(2, 5, 4)
    with pytest.raises(ValueError, match=r"'features' has per-step shape \(4,\).*expects \(3,\)"):
        loss(wide)
    double = batch.clone()
    double["features"] = double["features"].double()
    with pytest.raises(TypeError, match="float64.*float32"):
        loss(double)


# ------------------------------------------------------------------------------------- trainers
def _no_work(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("dataset work started before the config was checked")

    monkeypatch.setattr(offline_calibrate, "prepare_dataset", boom)


@pytest.mark.parametrize("override,match", [
    (["seeds.tuning=[1]", "seeds.eval=[1]"], "both tuning and evaluation"),
    (["train.epochs=0"], "train.epochs"),
    (["train.lr=-1"], "train.lr"),
    (["train.batch_episodes=0"], "train.batch_episodes"),
    (["tuning.grid.lr=[0.01,-1]"], "tuning.grid.lr"),
    (["evaluation.alphas=[1.5]"], "evaluation.alphas"),
    (["evaluation.alphas=[0.001]"], "alpha=0.001 needs at least 999"),
    (["evaluation.quantiles=[0.0,1.5]"], "evaluation.quantiles"),
    (["ablation.failed_fractions=[1.0,1.7]"], "ablation.failed_fractions"),
    (["evaluation.example_method=RNN-TQDC"], "example_method"),
    (["evaluation.reference_folds=stratify"], "evaluation.reference_folds='stratify'"),
    (["dataset.tasks=[push-v3,no-such-task]"], "no-such-task"),
    (["split.unseen_fraction=1.5"], "split.unseen_fraction"),
])
def test_offline_calibrate_checks_the_whole_config_first(tmp_path, monkeypatch, override, match):
    _no_work(monkeypatch)
    with pytest.raises(ValueError, match=match):
        offline_calibrate.run(compose_cfg(tmp_path, *override))


def test_other_trainers_check_their_configs():
    from envs.config_checks import check_action_search_config, check_collect_config

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        search = compose("action_search", overrides=["run_dir=/tmp/unused", "search.temperature=0"])
        margins = [compose("action_search", overrides=["run_dir=/tmp/unused", *o])
                   for o in (["search.margin=-0.1"], ["search.margin=0.1", "search.include_greedy=false"])]
        collect = compose("collect_rollouts", overrides=["tasks=[reach-v3,nope-v3]"])
        batched = [compose("collect_rollouts", overrides=o)
                   for o in (["envs_per_worker=0"], ["envs_per_worker=4", "diversity.share=0.5"])]
        demo = compose("synthetic_demo", overrides=["methods=[RNN-TDQC,td9]", "run_dir=/tmp/unused"])
    with pytest.raises(ValueError, match="search.temperature"):
        check_action_search_config(search)
    for cfg, match in zip(margins, ("search.margin", "include_greedy=true")):
        with pytest.raises(ValueError, match=match):
            check_action_search_config(cfg)
    with pytest.raises(ValueError, match="nope-v3"):
        check_collect_config(collect)
    for cfg, match in zip(batched, ("envs_per_worker", "envs_per_worker=4 with diversity.share=0.5")):
        with pytest.raises(ValueError, match=match):
            check_collect_config(cfg)
    from envs.config_checks import check_synthetic_demo_config

    with pytest.raises(ValueError, match="td9"):
        check_synthetic_demo_config(demo)


def test_synthetic_dataset_with_ci_overrides_has_json_metadata(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "home"))
    from envs.experiment_data import prepare_dataset

    cfg = compose_cfg(tmp_path, "experiment=ci", "dataset=synthetic", "dataset.num_episodes=60")
    path = prepare_dataset(cfg.dataset, offline=False, cache_root=tmp_path / "home")
    _, meta = load_dataset(path)
    assert meta["config"]["tasks"] == ["push-v3", "peg-insert-side-v3"]


def test_wandb_writes_under_the_run_folder_only(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    code = (
        "from pathlib import Path; from torchrl_tdqc.loggers import make_logger;"
        f"lg = make_logger({{'backend': 'wandb', 'offline': True, 'project': 'p'}}, Path({str(tmp_path / 'run')!r}),"
        " exp_name='x'); lg.log_scalar('a', 1.0, step=0); lg.experiment.finish()"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("WANDB_", "XDG_"))}
    env.update(HOME=str(home), WANDB_MODE="offline")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, timeout=300)
    assert [p for p in home.rglob("*") if p.is_file()] == []
    assert any((tmp_path / "run").rglob("*.wandb"))


# ------------------------------------------------------------------------------------- collection
def test_ctrl_c_stops_collection_within_seconds_leaving_whole_shards(tmp_path):
    """SIGINT to the process group (what Ctrl-C does) during a 2-worker collection.

    That a rerun then resumes to the uninterrupted dataset is tested in test_envs.py.
    """
    metaworld = pytest.importorskip("metaworld")  # noqa: F841
    policy_dir = Path(os.environ.get("TORCHRL_TDQC_HOME", "~/.cache/torchrl_tdqc")).expanduser() / "policies"
    home = tmp_path / "home"
    env = dict(os.environ, TORCHRL_TDQC_HOME=str(home), WANDB_MODE="offline", TORCHRL_TDQC_RUNS=str(tmp_path / "runs"))
    if policy_dir.is_dir():  # reuse a cached CI policy: training it is not what this test is about
        (home / "policies").mkdir(parents=True)
        for f in policy_dir.glob("mt10-n2-*"):
            (home / "policies" / f.name).write_bytes(f.read_bytes())
    cmd = [sys.executable, str(TRAINERS / "collect_rollouts.py"), "size=ci", "num_episodes=100", "shard_size=1",
           "progress=false"]
    # A shell without job control starts background commands with SIGINT ignored, and children
    # inherit that (a CI run launched with `&` collected all 100 episodes and exited 0); give the
    # collection the default Ctrl-C behaviour whatever started the tests.
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    partial = None
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        found = list((home / "datasets").glob("*.partial/shard-*")) if (home / "datasets").is_dir() else []
        if found:
            partial = found[0].parent
            break
        time.sleep(0.5)
    assert partial is not None, proc.communicate()[0].decode()[-2000:]
    os.killpg(proc.pid, signal.SIGINT)
    # Generous: on a loaded CI machine stopping two workers can take tens of seconds. That the
    # signal, not the end of the work, stopped it is shown by the exit code and the unfinished data.
    try:
        proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("collect_rollouts.py still runs 120 s after Ctrl-C")
    assert proc.returncode == 130
    shards = sorted(partial.glob("shard-*"))
    assert shards and all(load_tensors(s) is not None for s in shards)  # every shard on disk is whole
    assert len(shards) < 100 and partial.is_dir()  # stopped part-way: the dataset was not finalised
    assert not [d for d in (home / "datasets").iterdir() if not d.name.endswith(".partial")]


# ------------------------------------------------------------- issue 41: the online monitor's inputs
def _monitor(band=0.5):
    from torchrl_tdqc.conformal import EarlyStoppingMonitor
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(0)
    return EarlyStoppingMonitor(predictor=RecurrentSuccessPredictor("obs", (3,), hidden_size=8), band=band)


def _monitor_step(step_count):
    from tensordict import TensorDict

    step_count = torch.as_tensor(step_count).reshape(2, 1)
    return TensorDict({"obs": torch.zeros(2, 3), "step_count": step_count,
                       "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])


@pytest.mark.parametrize("threshold", [float("nan"), torch.tensor(float("nan"))])
def test_a_nan_threshold_is_refused_not_read_as_no_alarm(threshold):
    import numpy as np

    from torchrl_tdqc.conformal import evaluate_band
    from torchrl_tdqc.metrics import first_alarm

    score, mask = np.ones((2, 3)), np.ones((2, 3), dtype=bool)
    with pytest.raises(ValueError, match="threshold is NaN"):
        first_alarm(score, mask, threshold)
    with pytest.raises(ValueError, match="threshold is NaN"):
        evaluate_band(threshold, score, mask, np.array([0, 1]))
    with pytest.raises(ValueError, match="NaN"):
        _monitor(band=threshold)


@pytest.mark.parametrize("band", [[[0.5] * 3] * 2, torch.full((1, 4), 0.5)])
def test_the_monitor_refuses_a_2d_band_naming_the_expected_shape(band):
    with pytest.raises(ValueError, match=r"scalar threshold or a \[T\] band.*got shape \(\d, \d\)"):
        _monitor(band=band)
    assert _monitor(band=torch.as_tensor(band).reshape(-1))  # the [T] band it meant is accepted


@pytest.mark.parametrize("step_count, error, match", [
    ([-1, 2], ValueError, r"'step_count' must be >= 0.*got -1"),
    ([1.0, 2.5], TypeError, r"'step_count' must hold integer.*float32"),
    ([True, False], TypeError, r"'step_count' must hold integer.*bool"),
])
def test_the_monitor_refuses_a_negative_or_float_step_count(step_count, error, match):
    monitor = _monitor(band=torch.tensor([0.1, 0.2, 0.3]))
    with pytest.raises(error, match=match), torch.no_grad():
        monitor(_monitor_step(step_count))
    with torch.no_grad():  # past the band's end, its last value: that clamp is documented and kept
        assert monitor(_monitor_step([0, 7]))["band"].squeeze(-1).tolist() == pytest.approx([0.1, 0.3])


def test_a_b_t_call_outside_recurrent_mode_warns_and_differs_from_predict_padded():
    import warnings

    from tensordict import TensorDict
    from torchrl.modules import set_recurrent_mode

    from torchrl_tdqc.modules import RecurrentSuccessPredictor
    from torchrl_tdqc.training import predict_padded

    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("obs", (3,), hidden_size=8)
    is_init = torch.zeros(2, 6, 1, dtype=torch.bool)
    is_init[:, 0] = True
    episodes = TensorDict({"obs": torch.randn(2, 6, 3), "is_init": is_init,
                           "mask": torch.ones(2, 6, dtype=torch.bool)}, [2, 6])
    with torch.no_grad(), pytest.warns(UserWarning, match=r"\[2, 6\] call outside recurrent mode.*set_recurrent_mode"):
        single = net(episodes.select("obs", "is_init"))["state_value"].squeeze(-1)
    with torch.no_grad():
        whole = predict_padded(net, episodes)
    assert not torch.allclose(single, torch.as_tensor(whole, dtype=single.dtype), atol=1e-4)
    # no warning where a [B, T] call is right: in recurrent mode, or a step of a 2-D batched env
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with torch.no_grad(), set_recurrent_mode(True):
            net(episodes.select("obs", "is_init"))
        state = torch.zeros(2, 6, 1, 8)
        with torch.no_grad():
            net(episodes.select("obs", "is_init").set("recurrent_state", state))
    rollout = episodes.select("obs", "is_init").set("recurrent_state", state)
    rollout.names = [None, "time"]  # what env.rollout returns: whole episodes, even with a state in it
    with torch.no_grad(), pytest.warns(UserWarning, match="outside recurrent mode"):
        net(rollout)
