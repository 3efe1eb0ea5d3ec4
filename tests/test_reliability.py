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
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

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
    from envs.configs import validate

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        search = compose("action_search", overrides=["run_dir=/tmp/unused", "search.temperature=0"])
        margins = [compose("action_search", overrides=["run_dir=/tmp/unused", *o])
                   for o in (["search.margin=-0.1"], ["search.margin=0.1", "search.include_greedy=false"])]
        collect = compose("collect_rollouts", overrides=["tasks=[reach-v3,nope-v3]"])
        batched = [compose("collect_rollouts", overrides=o)
                   for o in (["envs_per_worker=0"], ["envs_per_worker=4", "diversity.share=0.5"])]
        demo = compose("synthetic_demo", overrides=["methods=[RNN-TDQC,td9]", "run_dir=/tmp/unused"])
    with pytest.raises(ValueError, match="search.temperature"):
        validate(search)
    for cfg, match in zip(margins, ("search.margin", "include_greedy=true")):
        with pytest.raises(ValueError, match=match):
            validate(cfg)
    with pytest.raises(ValueError, match="nope-v3"):
        validate(collect)
    for cfg, match in zip(batched, ("envs_per_worker", "envs_per_worker=4 with diversity.share=0.5")):
        with pytest.raises(ValueError, match=match):
            validate(cfg)
    from envs.configs import validate

    with pytest.raises(ValueError, match="td9"):
        validate(demo)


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
        "from pathlib import Path; from torchrl_tdqc.experiment.loggers import make_logger;"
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


# ============================================================================ silent and unclear cases
# Issue 41: each case that was accepted silently, or failed deep inside torch / omegaconf, is a
# clear error naming the key, the value and what is expected, or a documented coercion.

# ------------------------------------------------------------------------------ the loss's inputs
@pytest.mark.parametrize("dtype", [torch.bool, torch.long])
def test_a_bool_or_integer_reward_gives_the_float_rewards_targets(batch, dtype):
    # TD(0) bootstraps from the network: a bool reward once turned the bootstrapped values into
    # bools (0.97 for 0.47), an integer one truncated them to 0
    loss = make_loss(class_weights=None)
    expected = loss.value_targets(batch)
    assert 0.0 < float(expected[batch["mask"]].mean()) < 1.0
    coded = batch.clone()
    coded["next", "reward"] = coded["next", "reward"].to(dtype)
    torch.testing.assert_close(loss.value_targets(coded), expected)
    assert torch.equal(loss(coded)["loss_value"], loss(batch)["loss_value"])


def test_integer_features_name_the_key_and_the_float_dtype(batch):
    ints = batch.clone()
    ints["features"] = ints["features"].long()
    with pytest.raises(TypeError, match=r"'features' has dtype torch.int64.*floating-point.*torch.float32"):
        make_loss(class_weights=None)(ints)


@pytest.mark.parametrize("key", [("next", "terminated"), ("next", "done")])
def test_float_episode_flags_name_the_key_and_torch_bool(batch, key):
    flags = batch.clone()
    flags[key] = flags[key].float()
    with pytest.raises(TypeError, match=rf"{key[1]}'\) has dtype torch.float32; expected torch.bool"):
        make_loss(class_weights=None)(flags)


@pytest.mark.parametrize("weights", ["balanced", torch.tensor([1.0, 2.0])])
def test_class_weights_without_success_name_the_missing_key(batch, weights):
    with pytest.raises(ValueError, match=r"key 'success' .*not found.*class_weights=None"):
        make_loss(class_weights=weights)(batch.exclude("success"))


@pytest.mark.parametrize("layers", [-1, 1.5, True])
def test_projection_layers_are_checked_at_construction(layers):
    with pytest.raises(ValueError, match=rf"projection_layers={layers!r}; expected an int >= 0"):
        RecurrentSuccessPredictor("features", 3, hidden_size=8, projection_layers=layers)
    from torchrl_tdqc.experiment.methods import MethodSpec

    with pytest.raises(ValueError, match="projection_layers"):
        MethodSpec(name="x", display="x", family="learned", group="g", projection_layers=layers)


# ------------------------------------------------------------------------------ datasets and splits
def _two_step_episodes(n=4):
    return [TensorDict({"x": torch.ones(2, 1)}, [2]) for _ in range(n)]


def test_negative_task_ids_are_refused_without_a_task_list(tmp_path):
    from torchrl_tdqc.data.writer import StreamingDatasetWriter

    with pytest.raises(ValueError, match=r"episode 1 has task id -1; expected an id >= 0"):
        build_dataset(_two_step_episodes(), labels=[1, 0, 1, 0], task_ids=[0, -1, 0, 1])
    with pytest.raises(TypeError, match=r"task_ids\[1\]=1.7; expected an int"):
        build_dataset(_two_step_episodes(), labels=[1, 0, 1, 0], task_ids=[0, 1.7, 0, 1])
    # a dataset whose ids were changed after building: saving it without "tasks" is refused
    td = dataset()
    td["task_id"] = torch.where(td["episode"] == 3, -2, td["task_id"])
    with pytest.raises(ValueError, match=r"'task_id' is -2 in episode 3; expected an id >= 0"):
        save_dataset(td, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    writer = StreamingDatasetWriter(tmp_path / "w")
    writer.append(_two_step_episodes(1)[0], label=1, task_id=0)
    with pytest.raises(ValueError, match=r"episode 1 has task id -2; expected an id >= 0"):
        writer.append(_two_step_episodes(1)[0], label=1, task_id=-2)
    writer.abort()


@pytest.mark.parametrize("seed", [1.7, "1", True, None])
def test_split_seeds_must_be_ints(seed):
    from torchrl_tdqc.data import keep_failed_fraction, split_by_task

    with pytest.raises(TypeError, match=rf"split_by_task: seed={seed!r}; expected an int"):
        split_by_task(dataset(), seed=seed)
    with pytest.raises(TypeError, match=rf"keep_failed_fraction: seed={seed!r}; expected an int"):
        keep_failed_fraction(dataset(), 0.5, seed=seed)


def test_select_episodes_names_a_missing_id():
    from torchrl_tdqc.data import select_episodes

    td = dataset()
    assert select_episodes(td, [3, 1]).get("episode").unique().tolist() == [1, 3]
    with pytest.raises(ValueError, match=r"episode id\(s\) \[999\] not in the dataset \(12 episodes, ids 0..11\)"):
        select_episodes(td, [3, 999])


@pytest.mark.parametrize("size", [0, -1, 2.5, True])
def test_a_replay_buffer_samples_at_least_one_episode(size):
    from torchrl_tdqc.data import episode_replay_buffer

    from torchrl_tdqc.training import predict_padded

    padded = to_padded_episodes(dataset())
    with pytest.raises(ValueError, match=rf"episode_replay_buffer: batch_size={size!r}; expected an int >= 1"):
        episode_replay_buffer(padded, batch_size=size)
    net = RecurrentSuccessPredictor("features", padded["features"].shape[-1], hidden_size=8)
    with pytest.raises(ValueError, match=rf"predict_padded: batch_size={size!r}; expected an int >= 1"):
        predict_padded(net, padded, batch_size=size)


# ------------------------------------------------------------------------------ conformal bands
def _fitted_band():
    import numpy as np
    from torchrl_tdqc.conformal import FunctionalConformalBand

    curves = np.random.default_rng(0).uniform(0, 0.3, size=(60, 20))
    return FunctionalConformalBand(0.1, seed=0).fit(curves, np.ones((60, 20), dtype=bool)), curves


@pytest.mark.parametrize("length", [2.7, True, "3"])
def test_band_length_is_a_step_count(length):
    band, _ = _fitted_band()
    assert band.band(3).shape == (3,)
    with pytest.raises(TypeError, match=rf"band: length={length!r}; expected an int >= 1"):
        band.band(length)


@pytest.mark.parametrize("kwargs,error,match", [
    ({"alpha": 2.7}, ValueError, "alpha: must lie in the open interval"),
    ({"alpha": 0.1, "seed": 1.7}, TypeError, "seed=1.7; expected an int"),
    ({"alpha": 0.1, "fit_fraction": "0.5"}, TypeError, "fit_fraction='0.5'; expected a float"),
    ({"alpha": 0.1, "min_modulation": None}, TypeError, "min_modulation=None; expected a float"),
])
def test_band_constructor_arguments_are_checked(kwargs, error, match):
    from torchrl_tdqc.conformal import FunctionalConformalBand

    with pytest.raises(error, match=match):
        FunctionalConformalBand(**kwargs)


def test_a_nan_threshold_is_refused_not_read_as_no_alarm():
    import numpy as np
    from torchrl_tdqc.conformal import evaluate_band
    from torchrl_tdqc.metrics import first_alarm

    _, curves = _fitted_band()
    mask, success = np.ones(curves.shape, dtype=bool), np.zeros(len(curves))
    assert (first_alarm(curves, mask, 0.1) >= 0).all()  # a real threshold alarms on every curve
    for threshold in (float("nan"), np.float32("nan"), torch.tensor(float("nan"))):
        with pytest.raises(ValueError, match="threshold is NaN"):
            first_alarm(curves, mask, threshold)
        with pytest.raises(ValueError, match="threshold is NaN"):
            evaluate_band(threshold, curves, mask, success)


# ------------------------------------------------------------------------------ a clean run is quiet
def test_pool_workers_make_no_multiprocessing_lock_for_their_bars(tmp_path, monkeypatch):
    # tqdm's first bar in a process made a named multiprocessing semaphore; a worker the pool
    # terminates never unregisters it, so successful runs ended with "leaked semaphore objects"
    # (whether a worker is killed before it exits on its own is a race: the lock itself is checked)
    from torchrl_tdqc.experiment.launchers import LocalLauncher

    (tmp_path / "bar_job.py").write_text(
        "from tqdm.auto import tqdm\n"
        "from tqdm.std import TqdmDefaultWriteLock\n"
        "def job(x):\n"
        "    total = sum(tqdm(range(x), disable=True))\n"
        "    return total, getattr(TqdmDefaultWriteLock, 'mp_lock', None) is not None\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    import bar_job

    launcher = LocalLauncher(num_workers=2, progress=False)
    try:
        out = launcher.map(bar_job.job, [3, 4, 5], desc="t")
    finally:
        launcher.close()
    assert out == [(3, False), (6, False), (10, False)]


# ------------------------------------------------------------------------------ trainer configs
@pytest.mark.parametrize("override,match", [
    (["+train.epochz=3"], r"train.epochz: unknown config key \(did you mean train.epochs\?"),
    (["+evaluation.alpha=[0.1]"], r"evaluation.alpha: unknown config key \(did you mean evaluation.alphas\?"),
    (["+trian.epochs=3"], r"trian: unknown config key \(did you mean train\?"),
    (["dataset.num_episodes=-3"], r"dataset.num_episodes=-3: expected an int >= 1"),
    (["dataset.tasks=[push-v3]"], r"dataset.tasks=\['push-v3'\]: the dataset has 1 task\(s\) and a seen/unseen split "
                                  r"needs at least 2"),
])
def test_config_mistakes_are_named_before_any_work(tmp_path, monkeypatch, override, match):
    _no_work(monkeypatch)
    with pytest.raises(ValueError, match=match):
        offline_calibrate.run(compose_cfg(tmp_path, *override))


def test_every_shipped_experiment_passes_the_known_key_check(tmp_path):
    from envs.configs import validate

    for experiment in sorted(p.stem for p in (TRAINERS / "config" / "experiment").glob("*.yaml")):
        # ml45 names mt50's held-out tasks: it is an experiment of that suite only
        options = ("mt50",) if experiment == "ml45" else ("mt10", "mt10_graded", "mt50", "synthetic")
        for dataset_option in options:
            validate(compose_cfg(tmp_path, f"experiment={experiment}", f"dataset={dataset_option}"))
    with pytest.raises(ValueError, match=r"split.unseen_tasks: unknown task\(s\) \['bin-picking-v3'"):
        validate(compose_cfg(tmp_path, "experiment=ml45", "dataset=mt10"))


def test_a_string_format_version_says_it_has_the_wrong_type(saved):
    meta = json.loads((saved / "metadata.json").read_text())
    meta["format_version"] = "1"
    (saved / "metadata.json").write_text(json.dumps(meta))
    (saved / "manifest.json").unlink()  # else the edit itself is reported as damage
    with pytest.raises(ValueError, match=r"format_version '1' \(a str\); expected the int 1"):
        load_dataset(saved)


def test_a_path_dataset_run_records_only_the_path_datasets_keys(tmp_path):
    from omegaconf import OmegaConf

    from envs.configs import recorded_config

    path_run = compose_cfg(tmp_path, "experiment=ci", "dataset=path", "dataset.path=/some/folder")
    assert "tasks" in path_run.dataset  # what experiment=ci sets for the suite it builds
    assert recorded_config(path_run)["dataset"] == {"kind": "path", "path": "/some/folder", "missing_inputs": "skip"}
    suite_run = compose_cfg(tmp_path, "experiment=ci")
    assert recorded_config(suite_run) == OmegaConf.to_container(suite_run, resolve=True)


# ------------------------------------------------------------------------------------- concurrency
# Saves and loads of one path from several threads or processes (issue 41). Each test is one
# short run; CI repeats them: TORCHRL_TDQC_CONCURRENCY_RUNS=10 pytest -m concurrency.
RUNS = range(int(os.environ.get("TORCHRL_TDQC_CONCURRENCY_RUNS", "1")))


_VERSIONS = {}


def version(k):
    """Version k of one dataset: the same steps (so sizes match), features shifted by k."""
    if k not in _VERSIONS:
        td = dataset(seed=0)
        td.set("features", td.get("features") + k)
        _VERSIONS[k] = td
    return _VERSIONS[k]


def check_whole(td, meta):
    """A load returned one version: its metadata's and its tensors' agree."""
    assert same(td, version(meta["version"])), f"metadata of version {meta['version']} with other tensors"


def test_a_load_during_a_save_leaves_the_save_whole(tmp_path, monkeypatch):
    """A load (same thread, then another thread) while a save writes its temporary folder:
    before, the load's recovery took the save for a dead process's and deleted its folder."""
    import threading

    path = save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})
    loads = []

    def load_in_thread(name):
        if name == "data written":
            loads.append(load_dataset(path))  # this thread
            worker = threading.Thread(target=lambda: loads.append(load_dataset(path)))
            worker.start()
            worker.join()

    monkeypatch.setattr(storage, "_step", load_in_thread)
    save_dataset(version(1), path, {**TASKS, "version": 1})
    monkeypatch.setattr(storage, "_step", lambda name: None)
    assert [meta["version"] for _, meta in loads] == [0, 0]  # the previous version, whole
    check_whole(*load_dataset(path))
    assert load_dataset(path)[1]["version"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folder or lock file left


def test_a_save_between_two_reads_of_a_load_is_not_mixed_in(tmp_path, monkeypatch):
    """A save swapped in after the load read metadata.json and before it read data/:
    before, the load returned version 0's metadata with version 1's tensors."""
    from torchrl_tdqc.data import trajectories

    path = save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})
    real = trajectories.read_memmap
    saves = []

    def read_memmap(folder):
        if not saves:
            saves.append(save_dataset(version(1), path, {**TASKS, "version": 1}))
        return real(folder)

    monkeypatch.setattr(trajectories, "read_memmap", read_memmap)
    td, meta = load_dataset(path)
    assert saves and meta["version"] == 1
    check_whole(td, meta)


def test_a_second_writer_of_a_path_in_the_same_thread_is_refused(tmp_path):
    from torchrl_tdqc.data.writer import StreamingDatasetWriter

    path = save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})
    with StreamingDatasetWriter(path) as writer:
        writer.append(TensorDict({"features": torch.ones(3, 4)}, [3]), label=1.0, task_id=0)
        # it would wait for itself forever
        with pytest.raises(RuntimeError, match="ds is already being written by this thread"):
            save_dataset(version(1), path, {**TASKS, "version": 1})
        check_whole(*load_dataset(path))  # readers do not wait for a writer
    assert load_dataset(path)[1]["version"] == 0  # the aborted writer changed nothing
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_a_dropped_unfinished_writer_releases_its_path(tmp_path):
    import gc

    from torchrl_tdqc.data.writer import StreamingDatasetWriter

    writer = StreamingDatasetWriter(tmp_path / "ds")
    writer.append(TensorDict({"features": torch.ones(3, 4)}, [3]), label=1.0, task_id=0)
    del writer
    gc.collect()
    save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})  # neither refused nor waiting
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # its staging folder is gone


@pytest.mark.concurrency
@pytest.mark.parametrize("run", RUNS)
def test_saves_and_loads_on_two_threads_keep_the_dataset(tmp_path, run):
    import threading

    path = save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})
    errors, loads = [], []

    def saver():
        try:
            for k in range(1, 9):
                save_dataset(version(k % 3), path, {**TASKS, "version": k % 3})
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    def loader():
        try:
            for _ in range(15):
                td, meta = load_dataset(path)
                check_whole(td, meta)
                loads.append(meta["version"])
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=saver), threading.Thread(target=saver), threading.Thread(target=loader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(loads) == 15
    td, meta = load_dataset(path)
    check_whole(td, meta)
    assert meta["version"] == 8 % 3
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def _save_and_load(path, k, rounds, queue):
    """A process re-saving ``path`` and loading it, reporting what went wrong (nothing, we hope)."""
    # a forked child must not enter the thread pool its parent started (it would wait forever)
    torch.set_num_threads(1)
    try:
        for i in range(rounds):
            save_dataset(version(k), path, {**TASKS, "version": k})
            for _ in range(2):
                check_whole(*load_dataset(path))
        queue.put(None)
    except BaseException as err:  # noqa: BLE001 - sent to the test
        queue.put(f"{type(err).__name__}: {err}")


@pytest.mark.concurrency
@pytest.mark.parametrize("run", RUNS)
def test_two_processes_resaving_and_loading_keep_the_dataset(tmp_path, run):
    import multiprocessing

    path = save_dataset(version(0), tmp_path / "ds", {**TASKS, "version": 0})
    for k in (1, 2):
        version(k)  # built here: a forked child computes as little as it can
    # fork: a spawned interpreter would spend seconds importing torch before the first save
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_save_and_load, args=(path, k, 12, queue)) for k in (1, 2)]
    for p in procs:
        p.start()
    reports = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    assert reports == [None, None], reports
    assert [p.exitcode for p in procs] == [0, 0]
    td, meta = load_dataset(path)
    check_whole(td, meta)
    assert meta["version"] in (1, 2)
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


# ------------------------------------------------------------------------------------- full disk
_FULL_DISK_SCRIPT = r"""
import json, sys
from pathlib import Path
import torch
from tensordict import TensorDict
from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, save_tensors
from torchrl_tdqc.data.writer import StreamingDatasetWriter

root = Path(sys.argv[1])
small = build_dataset([TensorDict({"features": torch.ones(4, 2)}, [4])], labels=[1.0], task_ids=[0])
save_dataset(small, root / "ds")  # a few KB: fits
big = build_dataset([TensorDict({"features": torch.ones(200, 4096)}, [200])], labels=[1.0], task_ids=[0])
report = {}
def attempt(name, write):
    try:
        write()
        report[name] = "written"
    except OSError as err:
        report[name] = str(err)
attempt("save_dataset", lambda: save_dataset(big, root / "ds"))
attempt("save_tensors", lambda: save_tensors(TensorDict({"x": torch.ones(200, 4096)}, [200]), root / "t"))
def stream():
    with StreamingDatasetWriter(root / "streamed") as writer:
        for _ in range(4):
            writer.append(TensorDict({"features": torch.ones(200, 4096)}, [200]), label=1.0, task_id=0)
        writer.finalize()
attempt("StreamingDatasetWriter", stream)
report["kept"] = load_dataset(root / "ds")[1]["num_steps"]
report["left"] = sorted(p.name for p in root.iterdir())
print(json.dumps(report))
"""


def _small_tmpfs(mount_point, size="2m"):
    mount_point.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount_point)],
                              capture_output=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


@pytest.mark.parametrize("how", ["tmpfs", "file-size limit"])
def test_a_full_disk_gives_an_error_naming_the_path_and_leaves_no_temporary_folder(tmp_path, how):
    """Before, the memmap writes of a sparse file on a full tmpfs killed the process by SIGBUS
    (exit 135) and left the temporary folder; under RLIMIT_FSIZE the same writes fail with EFBIG."""
    root, preexec = tmp_path / "disk", None
    if how == "tmpfs":
        if not _small_tmpfs(root):
            pytest.skip("cannot mount a tmpfs here (needs root)")
    else:
        import resource

        root.mkdir()
        preexec = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (2 << 20, 2 << 20))
    try:
        done = subprocess.run([sys.executable, "-c", _FULL_DISK_SCRIPT, str(root)], cwd=ROOT, capture_output=True,
                              text=True, timeout=300, preexec_fn=preexec,
                              env=dict(os.environ, PYTHONPATH=str(ROOT)), check=False)
        assert done.returncode == 0, (done.returncode, done.stderr[-3000:])
        report = json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        if how == "tmpfs":
            subprocess.run(["umount", str(root)], timeout=30, check=False)
    for name, target in (("save_dataset", "ds"), ("save_tensors", "t"), ("StreamingDatasetWriter", "streamed")):
        assert f"no space left on device writing {root / target}" in report[name], report[name]
    assert report["kept"] == 4  # the previous dataset is whole
    assert report["left"] == ["ds"]  # no temporary folder, staging folder or lock file


# ------------------------------------------------------------------------------- symlinks, forged metadata
@pytest.mark.parametrize("link", ["data/features.memmap", "data", "data/next"])
def test_a_symlink_out_of_the_dataset_is_refused_naming_it(saved, tmp_path, link):
    """The link points at a byte-identical copy outside, so the manifest's checksums match:
    before, it loaded without a word."""
    outside = tmp_path / "outside"
    target = saved / link
    if target.is_dir():
        import shutil

        shutil.copytree(target, outside)
        shutil.rmtree(target)
    else:
        outside.write_bytes(target.read_bytes())
        target.unlink()
    target.symlink_to(outside)
    with pytest.raises(StorageError, match=rf"{target} is a symbolic link \(to {outside}\)"):
        load_dataset(saved)


def test_a_symlink_inside_a_tensor_folder_is_refused(tmp_path):
    path = save_tensors(TensorDict({"x": torch.arange(4)}, [4]), tmp_path / "t")
    (tmp_path / "x.memmap").write_bytes((path / "x.memmap").read_bytes())
    (path / "x.memmap").unlink()
    (path / "x.memmap").symlink_to(tmp_path / "x.memmap")
    with pytest.raises(StorageError, match="x.memmap is a symbolic link"):
        load_tensors(path)


def _forge(saved, **entry):
    meta_file = saved / "data" / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta["features"].update(entry)
    meta_file.write_text(json.dumps(meta))
    return meta_file


def test_a_forged_meta_json_dtype_is_caught_by_the_manifest(saved):
    # [142, 7] float32 declared as [71, 7] float64: the same bytes, read as garbage
    meta_file = _forge(saved, shape=[71, 7], dtype="torch.float64")
    with pytest.raises(StorageError, match=rf"{meta_file}(: its SHA-256 differs| has \d+ bytes; it was saved with)"):
        load_dataset(saved)


@pytest.mark.parametrize("entry,match", [
    ({"shape": [71, 7], "dtype": "torch.float64"}, r"has shape \[71, 7\], which does not start with the tensordict's"),
    ({"dtype": "torch.float8"}, r"entry for features.memmap has dtype 'torch.float8'"),
    ({"dtype": "torch.float64"},
     r"features.memmap has 3976 bytes; its declared shape \[142, 7\] and dtype torch.float64"),
])
def test_a_forged_meta_json_without_a_manifest_is_refused(saved, entry, match):
    (saved / "manifest.json").unlink()
    _forge(saved, **entry)
    with pytest.raises(StorageError, match=match):
        load_dataset(saved)


@pytest.mark.parametrize("metadata,key", [
    ({"score": float("nan")}, r"metadata\['score'\] is nan"),
    ({"run": {"bounds": [0.0, float("inf")]}}, r"metadata\['run'\]\['bounds'\]\[1\] is inf"),
])
def test_nan_in_metadata_is_refused_on_save_naming_the_key(tmp_path, metadata, key):
    """JSON has no NaN: before, the file was written with the invalid token NaN."""
    from torchrl_tdqc.data.writer import StreamingDatasetWriter

    with pytest.raises(ValueError, match=rf"save_dataset: {key}; JSON has no NaN or infinity"):
        save_dataset(dataset(), tmp_path / "ds", {**TASKS, **metadata})
    with StreamingDatasetWriter(tmp_path / "streamed") as writer:
        writer.append(TensorDict({"features": torch.ones(3, 4)}, [3]), label=1.0, task_id=0)
        with pytest.raises(ValueError, match=rf"StreamingDatasetWriter: {key}"):
            writer.finalize(metadata)
    assert list(tmp_path.iterdir()) == []  # nothing written


# ------------------------------------------------------------------------------------- dying collection
_FAILING_POLICY = '''
import os
from envs.policy import TokenPolicy


def _first_to_fail(marker):
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL))
        return True
    except FileExistsError:
        return False


class FailingPolicy(TokenPolicy):
    """Raises on its 40th call in a collection worker when FAIL_IN=worker (in one worker only with FAIL_ONCE)."""

    def forward(self, tensordict):
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == 40 and os.environ.get("FAIL_IN") == "worker":
            marker = os.environ.get("FAIL_ONCE")
            if marker is None or _first_to_fail(marker):
                raise RuntimeError("injected worker failure")
        return super().forward(tensordict)
'''

_COLLECT = '''
import errno, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import envs.rollouts as rollouts
from failing_policy import FailingPolicy

if os.environ.get("FAIL_IN") == "main":  # the disk fills under the second shard
    real, calls = rollouts.save_tensors, []

    def save_tensors(td, path):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, f"no space left on device writing {path}")
        return real(td, path)

    rollouts.save_tensors = save_tensors

if os.environ.get("SLOW_EXIT"):  # a busy machine: the surviving worker is still running when torchrl closes it
    import multiprocessing.process

    multiprocessing.process.BaseProcess.terminate = lambda self: None

if __name__ == "__main__":
    # uncaught, as in a hydra script: the traceback keeps the failed loop's frames alive
    rollouts.collect_dataset(FailingPolicy(num_tasks=10), sys.argv[1], tasks=["reach-v3"], num_episodes=4,
                             max_steps=20, num_workers=2, envs_per_worker=1, frames_per_batch=20, shard_size=1,
                             progress=False)
'''


@pytest.mark.parametrize("fail_in,message,slow_exit", [
    ("main", "OSError: [Errno 28] no space left on device writing", False),
    ("worker", "RuntimeError: At least one process failed: worker", False),
    # torchrl closes the other workers 0.1 s after terminating them; one still running then raised
    # "Cannot close a process while it is still running" instead, hiding the failed worker
    ("worker", "RuntimeError: At least one process failed: worker", True),
])
def test_a_failure_mid_collection_ends_the_collection_with_its_error(tmp_path, fail_in, message, slow_exit):
    """Before, an error in the collecting process (a full disk under a shard) printed its
    message and never exited: the collector's workers kept polling and the process waited."""
    pytest.importorskip("metaworld")
    (tmp_path / "failing_policy.py").write_text(_FAILING_POLICY)
    (tmp_path / "collect.py").write_text(_COLLECT)
    env = dict(os.environ, FAIL_IN=fail_in, PYTHONPATH=str(ROOT), TORCHRL_TDQC_HOME=str(tmp_path / "home"))
    if slow_exit:  # one worker fails, the other outlives torchrl's wait for it
        env.update(SLOW_EXIT="1", FAIL_ONCE=str(tmp_path / "failed"))
    proc = subprocess.Popen([sys.executable, str(tmp_path / "collect.py"), str(tmp_path / "ds")], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"the collection still runs 300 s after a failure in the {fail_in} process")
    assert proc.returncode == 1 and message in out, out[-3000:]
    assert "injected worker failure" in out or fail_in == "main"


def test_a_trainer_on_a_full_disk_exits_non_zero_naming_the_path(tmp_path):
    home = tmp_path / "home"
    if not _small_tmpfs(home, "256k"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        done = subprocess.run(
            [sys.executable, str(TRAINERS / "offline_calibrate.py"), "experiment=ci", "dataset=synthetic",
             "dataset.num_episodes=600", "logger=none", "progress=false", f"run_dir={tmp_path / 'run'}"],
            cwd=ROOT, capture_output=True, text=True, timeout=300,
            env=dict(os.environ, TORCHRL_TDQC_HOME=str(home), PYTHONPATH=str(ROOT), WANDB_MODE="offline"),
            check=False)
        left = [p.name for p in (home / "datasets").iterdir()]
    finally:
        subprocess.run(["umount", str(home)], timeout=30, check=False)
    assert done.returncode == 2, done.stderr[-3000:]  # an expected error: one message, no traceback
    assert "Traceback" not in done.stderr
    assert f"no space left on device writing {home / 'datasets'}/synthetic-" in done.stderr
    assert left == []  # no temporary folder


# =====================================================================================================
# Issue 41: bounded loading (pickle bombs, checkpoints), out-of-range token signals, importer layouts
# =====================================================================================================
import io  # noqa: E402
import pickle  # noqa: E402
import zipfile  # noqa: E402

import numpy as np  # noqa: E402

from torchrl_tdqc.data.importers import RolloutImportError, UnsafePickleError, import_openvla, safe_load  # noqa: E402
from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture  # noqa: E402


class _Reduces:
    """Pickles as ``fn(*args)``: how a bomb names a builtin call without building its result here."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


class _StorageFromBytes:
    """A torch storage pickled as ``torch.storage._load_from_bytes(data)`` with chosen bytes."""

    def __init__(self, data):
        self.data = data

    def __reduce__(self):
        return torch.storage._load_from_bytes, (self.data,)


def _deflated_zip_bomb(nbytes: int) -> bytes:
    """A small zip archive in torch's checkpoint layout whose one member inflates to ``nbytes`` zeros."""
    buf = io.BytesIO()
    torch.save(torch.zeros(2), buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as src:
        members = {info.filename: src.read(info.filename) for info in src.infolist()}
    data_member = next(name for name in members if "/data/" in name)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for name, content in members.items():
            dst.writestr(name, bytes(nbytes) if name == data_member else content)
    return out.getvalue()


# a few bytes of pickle that declare gigabytes: each is refused before anything is allocated
PICKLE_BOMBS = {
    "stride0-tensor": lambda T: torch.zeros(1).as_strided((T, 7, 2_000_000_000), (0, 0, 0)),
    "bytes-3e9": lambda T: _Reduces(bytes, 3_000_000_000),
    "set-of-range": lambda T: _Reduces(set, range(10 ** 10)),
    "numpy-shape": lambda T: _Reduces(np.ndarray, (T, 7, 2_000_000_000)),
}


def _bounded_python(code: str, *, headroom_gib: float = 1.0, cwd=ROOT, timeout=300) -> subprocess.CompletedProcess:
    """Runs ``code`` in a child whose address space is capped at what it uses after its imports plus
    ``headroom_gib``: a regression that allocates what a bomb declares fails instead of eating the RAM."""
    prelude = (
        "import resource, torch, numpy, torchrl_tdqc.data.importers, envs.policy\n"
        "vm = int(next(l for l in open('/proc/self/status') if l.startswith('VmSize')).split()[1]) * 1024\n"
        f"resource.setrlimit(resource.RLIMIT_AS, (vm + int({headroom_gib} * 2 ** 30), resource.RLIM_INFINITY))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=timeout)


def _refusals_in_bounded_memory(paths, call="safe_load(p)"):
    """``{path: first line of the error}`` from loading each path in one memory-capped child."""
    code = (
        "import json\n"
        "from torchrl_tdqc.data.importers import safe_load, import_openvla\n"
        "from envs.policy import TokenPolicy\n"
        "out = {}\n"
        f"for p in {[str(p) for p in paths]!r}:\n"
        "    try:\n"
        f"        {call}\n"
        "        out[p] = 'loaded'\n"
        "    except Exception as err:\n"
        "        out[p] = f'{type(err).__name__}: {err}'\n"
        "print('RESULT', json.dumps(out))\n"
    )
    child = _bounded_python(code)
    lines = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
    assert child.returncode == 0 and lines, child.stderr[-2000:]
    return json.loads(lines[0].removeprefix("RESULT "))


def test_a_pickle_bomb_is_refused_naming_the_file_before_allocating(tmp_path):
    paths = {}
    for name, bomb in PICKLE_BOMBS.items():
        paths[name] = tmp_path / f"{name}.pkl"
        paths[name].write_bytes(pickle.dumps({"hidden_states": bomb(5), "task_id": 0}))
        assert paths[name].stat().st_size < 5000
    paths["zip-in-storage"] = tmp_path / "zip-in-storage.pkl"
    paths["zip-in-storage"].write_bytes(pickle.dumps({"x": _StorageFromBytes(_deflated_zip_bomb(1 << 24))}))
    assert paths["zip-in-storage"].stat().st_size < 100_000
    found = _refusals_in_bounded_memory(paths.values())
    for name, path in paths.items():
        assert found[str(path)].startswith("UnsafePickleError: "), (name, found[str(path)])
        assert str(path) in found[str(path)] and "declare" in found[str(path)], (name, found[str(path)])
        assert "refused before" in found[str(path)]


def test_a_pickle_of_shared_references_is_walked_once(tmp_path):
    """264 bytes of memo references nest one list 2 ** 40 times over: it loads, in one pass."""
    nested = [1]
    for _ in range(40):
        nested = [nested, nested]
    path = tmp_path / "nested.pkl"
    path.write_bytes(pickle.dumps({"x": nested}))
    assert path.stat().st_size < 1000
    # in a child: a walk of every path (2 ** 40) would never end, so its watchdog ends it
    found = _refusals_in_bounded_memory([path], call="r = safe_load(p)['x']\n        for _ in range(40): r = r[1]")
    assert found[str(path)] == "loaded", found


def test_repeated_references_to_one_tensor_count_as_what_stacking_them_allocates(tmp_path):
    """A list of 100 000 references to one 4 KB tensor is 200 KB of pickle and 400 MB once stacked."""
    path = tmp_path / "task0--ep0--succ1.pkl"
    path.write_bytes(pickle.dumps({"hidden_states": [torch.zeros(1000)] * 100_000}))
    with pytest.raises(UnsafePickleError, match=rf"its tensors and arrays \(each reference counted.*\) in {path} "
                                                r"declares 400000000 bytes, more than the file holds"):
        safe_load(path)
    shared = torch.arange(6.0)
    path.write_bytes(pickle.dumps({"a": shared, "b": [shared, (shared,)]}))  # a few repeats fit in the file
    out = safe_load(path)
    assert torch.equal(out["b"][1][0], shared) and out["a"] is out["b"][0]


def test_a_pickle_cap_below_the_file_size_is_honoured(tmp_path):
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps({"x": torch.zeros(1000)}))
    assert safe_load(path)["x"].shape == (1000,)
    with pytest.raises(UnsafePickleError, match=r"declares 4000 bytes, more than the cap max_bytes=1000"):
        safe_load(path, max_bytes=1000)
    with pytest.raises(ValueError, match=r"max_bytes=-1"):
        safe_load(path, max_bytes=-1)


def test_a_pickle_bomb_in_a_rollout_folder_fails_fast_in_bounded_memory_naming_the_file(tmp_path):
    sources = []
    for bomb in ("stride0-tensor", "bytes-3e9"):
        written = write_openvla_fixture(tmp_path / bomb, tasks=1, episodes_per_task=3, top_k=None)
        bad = tmp_path / bomb / f"{written[1].name}.pkl"  # the next episode's files are good
        record = pickle.loads(bad.read_bytes())
        if bomb == "stride0-tensor":
            record["hidden_states"] = PICKLE_BOMBS[bomb](written[1].length)
        else:
            record["mp4_path"] = PICKLE_BOMBS[bomb](0)
        bad.write_bytes(pickle.dumps(record))
        sources.append((tmp_path / bomb, bad))
    found = _refusals_in_bounded_memory([src for src, _ in sources], call="import_openvla(p, p + '-out')")
    for src, bad in sources:
        assert found[str(src)].startswith(f"RolloutImportError: {bad}: "), found[str(src)]
        assert "refused before allocating it" in found[str(src)]
        assert not Path(f"{src}-out").exists()


def _recompressed(raw: bytes, extra: dict[str, bytes]) -> bytes:
    """``raw`` (a zip archive) with its members deflated and ``extra`` members added."""
    with zipfile.ZipFile(io.BytesIO(raw)) as src:
        members = {info.filename: src.read(info.filename) for info in src.infolist()}
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for name, content in {**members, **extra}.items():
            dst.writestr(name, content)
    return out.getvalue()


def _checkpoint_damages():
    def truncated(raw):
        return raw[: len(raw) // 2]

    def overwritten(raw):  # inside data.pkl, the header intact
        start = raw.index(b"data.pkl") + 60
        return raw[:start] + b"x" * 200 + raw[start + 200:]

    def empty(raw):
        return b""

    def zip_bomb(raw):
        return _recompressed(raw, {"archive/data/99": bytes(1 << 24)})

    def stride0_weight(raw):
        payload = torch.load(io.BytesIO(raw), weights_only=True)
        name = next(iter(payload["state_dict"]))
        payload["state_dict"][name] = torch.zeros(1).as_strided((10 ** 9,), (0,))
        buf = io.BytesIO()
        torch.save(payload, buf)
        return buf.getvalue()

    return {f.__name__: f for f in (truncated, overwritten, empty, zip_bomb, stride0_weight)}


CHECKPOINT_DAMAGES = _checkpoint_damages()


@pytest.mark.parametrize("damage", sorted(CHECKPOINT_DAMAGES))
def test_a_damaged_cached_policy_names_the_file_and_how_to_rebuild_it(tmp_path, monkeypatch, damage):
    from envs.bc import BCConfig, load_or_train_policy, policy_path
    from envs.policy import TokenPolicy

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "home"))
    path = policy_path(BCConfig())
    TokenPolicy(num_tasks=10).save(path)
    path.write_bytes(CHECKPOINT_DAMAGES[damage](path.read_bytes()))
    before = path.read_bytes()
    with pytest.raises(ValueError, match=rf"TokenPolicy: (checkpoint )?{path}[: ].*; delete {path} \(or its cache "
                                         rf"folder {path.parent}\)") as info:
        load_or_train_policy(BCConfig())
    assert "weights_only=False" not in str(info.value) and "weights_only" not in str(info.value)
    assert path.read_bytes() == before  # nothing rewritten behind the user's back


def test_a_checkpoint_bomb_is_refused_in_bounded_memory(tmp_path):
    from envs.policy import TokenPolicy

    path = TokenPolicy(num_tasks=3).save(tmp_path / "p.pt")
    path.write_bytes(_recompressed(path.read_bytes(), {"archive/data/99": bytes(1 << 24)}))
    small = path.read_bytes()
    # the member declares 3 GB: written by hand, as zipfile would have to compress 3 GB of zeros
    with zipfile.ZipFile(io.BytesIO(small)) as archive:
        info = archive.getinfo("archive/data/99")
    assert info.file_size == 1 << 24
    bomb = small.replace((1 << 24).to_bytes(4, "little"), (3_000_000_000).to_bytes(4, "little"))
    path.write_bytes(bomb)
    found = _refusals_in_bounded_memory([path], call="TokenPolicy.from_checkpoint(p)")
    assert found[str(path)].startswith(f"ValueError: TokenPolicy: checkpoint {path}: its members declare"), found


# ------------------------------------------------------------------------ token signals out of range
def _with_signals(**values):
    """A 2-episode dataset whose second episode's step 1, dimension 2 holds ``values[key]``."""
    g = torch.Generator().manual_seed(0)
    eps = []
    for t in (3, 4):
        probs = torch.rand(t, 7, 5, generator=g).sort(-1, descending=True).values / 5
        eps.append(TensorDict({"token_probs": probs, "chosen_token_probs": probs[..., 0].clone(),
                               "token_entropy": torch.rand(t, 7, generator=g)}, [t]))
    for key, value in values.items():
        eps[1][key][1, 2] = value
    return build_dataset(eps, labels=[1, 0], task_ids=[0, 0])


@pytest.mark.parametrize("key, value", [("chosen_token_probs", 5.0), ("chosen_token_probs", -7.0),
                                        ("token_probs", 1.5), ("token_entropy", -9.0)])
def test_a_probability_out_of_range_or_a_negative_entropy_is_refused_on_save(tmp_path, key, value):
    td = _with_signals(**{key: value})
    with pytest.raises(ValueError, match=rf"key '{key}': value {value:g} out of range in episode 1; expected an? "
                                         rf"(probability in \[0, 1\]|entropy \(nats\) >= 0)"):
        save_dataset(td, tmp_path / "ds", {"tasks": ["a"]})
    assert not (tmp_path / "ds").exists()
    # the bounds themselves are valid values
    save_dataset(_with_signals(chosen_token_probs=1.0, token_entropy=0.0), tmp_path / "ok", {"tasks": ["a"]})


def _set_csv_cell(path: Path, column: str, row: int, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index(column)] = value
    lines[row + 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("column, value, key", [("action/token_3_prob", "7.5", "chosen_token_probs"),
                                                ("action/token_0_entropy", "-9", "token_entropy")])
def test_a_probability_out_of_range_or_a_negative_entropy_is_refused_on_import(tmp_path, column, value, key):
    written = write_openvla_fixture(tmp_path / "src", tasks=1, episodes_per_task=3, top_k=None)
    bad = tmp_path / "src" / f"{written[1].name}.csv"
    _set_csv_cell(bad, column, 1, value)
    with pytest.raises(RolloutImportError, match=rf"key '{key}': value {float(value):g} out of range in episode 1"):
        import_openvla(tmp_path / "src", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    summary = import_openvla(tmp_path / "src", tmp_path / "out", on_error="skip")
    assert [Path(s["file"]).name for s in summary.skipped] == [bad.name]
    td, _ = load_dataset(tmp_path / "out")
    assert float(td["chosen_token_probs"].max()) <= 1 and float(td["token_entropy"].min()) >= 0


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
def test_a_nan_threshold_is_refused_by_the_band_tools_and_the_monitor(threshold):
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
