"""Tries the bad inputs and faults of issue 10 against a checkout and counts the outcomes.

    PYTHONPATH=/work/main python benchmarks/reliability_probe.py --root /work/main   # another checkout
    python benchmarks/reliability_probe.py --root .                                  # this (installed) one

``torchrl_tdqc`` must import from ``--root`` (an editable install of it, or ``PYTHONPATH=<root>``).

Every case is classified as one of

- ``clear``: a ValueError / TypeError / FileNotFoundError before any work, whose message names
  what was wrong;
- ``right``: the input is valid and the behaviour is the correct one;
- ``deep``: an exception without a hint (wrong type, no name), or a clear one only after the
  dataset was built / jobs ran ("late");
- ``silent``: accepted, and the result is wrong;
- ``data loss``: files on disk changed or deleted;
- ``code run``: foreign code ran.

The Ctrl-C case of ``collect_rollouts.py`` needs MetaWorld and a policy in the cache; it is
run with ``--collect`` only (slow).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path

warnings.filterwarnings("ignore")

parser = argparse.ArgumentParser()
parser.add_argument("--root", default=".")
parser.add_argument("--collect", action="store_true")
parser.add_argument("--only", default=None)
args = parser.parse_args()
ROOT = Path(args.root).resolve()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import NonTensorData, TensorDict  # noqa: E402

import torchrl_tdqc  # noqa: E402

if not Path(torchrl_tdqc.__file__).resolve().is_relative_to(ROOT):
    raise SystemExit(f"torchrl_tdqc imports from {torchrl_tdqc.__file__}, not from --root {ROOT}: "
                     f"run with PYTHONPATH={ROOT}")
from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, to_padded_episodes  # noqa: E402
from torchrl_tdqc.data.synthetic import HiddenProgressTask  # noqa: E402

TMP = Path(tempfile.mkdtemp(prefix="tdqc-probe-"))
os.environ.setdefault("TORCHRL_TDQC_HOME", str(TMP / "home"))
os.environ["WANDB_MODE"] = "offline"
RESULTS: list[tuple[str, str, str]] = []


def record(name: str, category: str, note: str = "") -> None:
    RESULTS.append((name, category, note))
    print(f"{category:10s} {name}: {note[:150]}", flush=True)


def tree_bytes(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def classify_error(fn, *hints, types=(ValueError, TypeError, FileNotFoundError, FileExistsError)):
    """'clear' if fn raises an allowed error naming every hint, 'deep' for other errors, None if no error."""
    try:
        fn()
    except types as err:
        msg = str(err).lower()
        missing = [h for h in hints if not any(alt.lower() in msg for alt in h.split("|"))]
        return ("clear" if not missing else "deep"), f"{type(err).__name__}: {err}"[:300]
    except Exception as err:  # noqa: BLE001
        return "deep", f"{type(err).__name__}: {err}"[:300]
    return None, "no error"


def case(name):
    def wrap(fn):
        if args.only and args.only not in name:
            return fn
        try:
            fn(name)
        except Exception as err:  # noqa: BLE001  (a probe that breaks is a deep error of the code)
            record(name, "deep", f"probe raised {type(err).__name__}: {err}")
        return fn

    return wrap


def small_dataset(n_eps=12, tasks=3, seed=0):
    return HiddenProgressTask(num_tasks=tasks).sample(n_eps, seed=seed)


def saved(name, td=None, meta=None):
    path = TMP / name
    save_dataset(td if td is not None else small_dataset(), path, meta or {"tasks": ["a", "b", "c"]})
    return path


def data_file(path: Path, key: str = "features") -> Path:
    hits = sorted(path.rglob(f"{key}.memmap"))
    return hits[0]


def _or_silent(result):
    cat, note = result
    return (cat or "silent"), note


# ----------------------------------------------------------------------------------------- trainers
_STATE = {"work": False}


def run_trainer(overrides, script="offline_calibrate"):
    """Runs a trainer in-process with tiny settings; records whether dataset/job work started."""
    from hydra import compose, initialize_config_dir

    import importlib.util

    import envs.experiment_data as inputs
    import torchrl_tdqc.experiment.protocol as protocol

    if "offline_calibrate" not in sys.modules:  # a script, not a package: loaded by its path
        spec = importlib.util.spec_from_file_location("offline_calibrate", ROOT / "trainers" / "offline_calibrate.py")
        sys.modules["offline_calibrate"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules["offline_calibrate"])
    offline_calibrate = sys.modules["offline_calibrate"]

    _STATE["work"] = False
    real_build, real_job = inputs._build_synthetic, protocol.run_job

    def spy(real):
        def wrapped(*a, **k):
            _STATE["work"] = True
            return real(*a, **k)

        return wrapped

    inputs._build_synthetic, protocol.run_job = spy(real_build), spy(real_job)
    os.environ["TORCHRL_TDQC_HOME"] = tempfile.mkdtemp(dir=TMP)  # a fresh cache: the dataset is built
    run_dir = Path(tempfile.mkdtemp(dir=TMP))
    small = ["logger=none", "launcher.num_workers=1", "progress=false", "train.epochs=1", "train.patience=1",
             "train.batch_episodes=32", "train.model.rnn_hidden=8", "train.model.safe_hidden=8",
             "train.model.mlp_hidden=8", "train.model.head_hidden=8", "methods=[constant,RNN-TDQC]",
             "seeds.tuning=[0]", "seeds.eval=[1]", "tuning.grid.lr=[0.003]", "evaluation.alphas=[0.3]"]
    base = ["dataset=synthetic", "dataset.num_episodes=120"] if not any(o.startswith("dataset=") for o in overrides) \
        else []
    try:
        with initialize_config_dir(config_dir=str(ROOT / "trainers" / "config"), version_base=None):
            cfg = compose("offline_calibrate", overrides=[f"run_dir={run_dir}", *base, *small, *overrides])
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            return offline_calibrate.run(cfg)
    finally:
        inputs._build_synthetic, protocol.run_job = real_build, real_job


# ----------------------------------------------------------------------------------------- loading
@case("load: pickled payload (load_dataset and offline_calibrate dataset=path)")
def _(name):
    path = saved("pickled")
    marker = TMP / "PWNED"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = TensorDict({"evil": NonTensorData(Evil(), batch_size=[])}, [])
    evil.memmap(TMP / "evil-src")
    shutil.copytree(TMP / "evil-src" / "evil", path / "data" / "evil")
    meta = json.loads((path / "data" / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorData"}
    (path / "data" / "meta.json").write_text(json.dumps(meta))
    cat, note = classify_error(lambda: load_dataset(path), "evil")
    cat2, note2 = classify_error(lambda: run_trainer(["dataset=path", f"dataset.path={path}"]), "evil")
    if marker.exists():
        record(name, "code run", "the payload ran")
    else:
        record(name, cat if cat == cat2 else "deep", note + " | " + note2)


def _damaged(name, damage, hint_file=True):
    path = saved("".join(ch if ch.isalnum() else "_" for ch in name))
    target = data_file(path)
    damage(target)
    before = tree_bytes(path)
    cat, note = classify_error(lambda: load_dataset(path), target.name if hint_file else "")
    cat2, note2 = classify_error(
        lambda: run_trainer(["dataset=path", f"dataset.path={path}"]), target.name if hint_file else ""
    )
    after = tree_bytes(path)
    if before != after:
        return "data loss", "files on disk changed: " + note
    if cat is None or cat2 is None:
        return "silent", f"load_dataset: {note}; trainer: {note2}"
    return (cat if cat == cat2 else "deep"), note + " | " + note2


@case("load: truncated memmap")
def _(name):
    record(name, *_damaged(name, lambda f: f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])))


@case("load: empty memmap")
def _(name):
    record(name, *_damaged(name, lambda f: f.write_bytes(b"")))


@case("load: 0xff-damaged memmap (step_count)")
def _(name):
    def damage(f):
        f = f.parent / "step_count.memmap"
        raw = bytearray(f.read_bytes())
        raw[8:16] = b"\xff" * 8
        f.write_bytes(bytes(raw))
        return f

    path = saved("ff-ids")
    target = damage(data_file(path))
    cat, note = classify_error(lambda: load_dataset(path), target.name)
    record(name, cat or "silent", note)


@case("load: 0xff-damaged memmap (features)")
def _(name):
    def damage(f):
        raw = bytearray(f.read_bytes())
        raw[4:8] = b"\xff" * 4
        f.write_bytes(bytes(raw))

    record(name, *_damaged(name, damage))


@case("load: loaded dataset is writable (td['features'][0,0] = 1)")
def _(name):
    path = saved("writable")
    before = tree_bytes(path)
    td, _ = load_dataset(path)
    try:
        td["features"][0, 0] = 1.0
    except Exception as err:  # noqa: BLE001
        record(name, "right", f"write refused: {type(err).__name__}")
        return
    del td
    record(name, "right" if tree_bytes(path) == before else "data loss", "")


@case("load: corrupt metadata.json")
def _(name):
    path = saved("corrupt-meta")
    (path / "metadata.json").write_text("{not json")
    record(name, *_or_silent(classify_error(lambda: load_dataset(path), "metadata.json")))


@case("load: metadata.json is a JSON list")
def _(name):
    path = saved("list-meta")
    (path / "metadata.json").write_text("[1, 2]")
    record(name, *_or_silent(classify_error(lambda: load_dataset(path), "metadata.json")))


@case("load: missing dataset folder")
def _(name):
    record(name, *_or_silent(classify_error(lambda: load_dataset(TMP / "nothing"), "nothing")))


@case("load: task ids outside metadata['tasks']")
def _(name):
    cat, note = classify_error(lambda: saved("tasks-outside", meta={"tasks": ["only-one"]}), "task")
    if cat is None:
        cat, note = classify_error(lambda: load_dataset(TMP / "tasks-outside"), "task")
    record(name, cat or "silent", note)


@case("load: num_episodes disagrees with the data")
def _(name):
    path = saved("num-eps")
    meta = json.loads((path / "metadata.json").read_text())
    meta["num_episodes"] += 5
    (path / "metadata.json").write_text(json.dumps(meta))
    if (path / "manifest.json").exists():  # as a dataset written before manifests (else: a size mismatch)
        (path / "manifest.json").unlink()
    record(name, *_or_silent(classify_error(lambda: load_dataset(path), "num_episodes")))


# ----------------------------------------------------------------------------------------- saving
@case("save: onto a folder of user files")
def _(name):
    user = TMP / "user-files"
    user.mkdir()
    (user / "thesis.tex").write_text("precious")
    before = tree_bytes(user)
    cat, note = classify_error(lambda: save_dataset(small_dataset(), user), "user-files")
    if not user.exists() or tree_bytes(user) != before:
        record(name, "data loss", "the user's files were deleted")
    else:
        record(name, cat or "silent", note)


@case("save: crash between the renames leaves no dataset")
def _(name):
    path = saved("crash")
    real = os.replace
    calls = {"n": 0}

    def flaky(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("injected crash")
        return real(src, dst)

    lost = []
    for k in range(1, 6):
        calls["n"] = 0

        def flaky_k(src, dst, k=k):
            calls["n"] += 1
            if calls["n"] == k:
                raise OSError("injected crash")
            return real(src, dst)

        os.replace = flaky_k
        try:
            save_dataset(small_dataset(seed=k), path, {"tasks": ["a", "b", "c"]})
        except OSError:
            pass
        finally:
            os.replace = real
        try:
            load_dataset(path)
        except Exception as err:  # noqa: BLE001
            lost.append(f"step {k}: {type(err).__name__}")
    record(name, "data loss" if lost else "right", "; ".join(lost))


@case("save: failed save leaks .tmp folders")
def _(name):
    path = saved("leak")
    bad = small_dataset()
    import torchrl_tdqc.data.trajectories as traj

    real = TensorDict.memmap

    def boom(self, *a, **k):
        real(self, *a, **k)
        raise KeyboardInterrupt

    TensorDict.memmap = boom
    try:
        save_dataset(bad, path, {})
    except KeyboardInterrupt:
        pass
    finally:
        TensorDict.memmap = real
    leftovers = [p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
    # a killed save (SIGKILL) cannot clean up; the next save must
    tmp = path.parent / f".{path.name}.tmp-999999-deadbeef"
    tmp.mkdir()
    (tmp / "junk").write_bytes(b"x" * 1000)
    save_dataset(small_dataset(), path, {"tasks": ["a", "b", "c"]})
    leftovers += [p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
    record(name, "data loss" if leftovers else "right", f"left: {leftovers}")
    del traj


@case("shards: damaged shard merged into the final dataset")
def _(name):
    try:
        from envs import rollouts
    except Exception as err:  # noqa: BLE001
        record(name, "deep", f"envs import: {err}")
        return
    partial = TMP / "coll.partial"
    partial.mkdir()
    td = small_dataset(4).exclude("next")
    td.set("episode_index", td.get("episode"))
    writer = getattr(rollouts, "_write_shard", None)
    if writer is not None:
        writer(partial / "shard-00000", td)
    else:
        td.memmap(partial / "shard-00000")
    f = data_file(partial / "shard-00000")
    f.write_bytes(f.read_bytes()[:10])
    cat, note = classify_error(lambda: rollouts._read_shards(partial), "shard-00000")
    record(name, cat or "data loss", note)


# ----------------------------------------------------------------------------------------- the loss
def _loss_setup(**kwargs):
    from torchrl_tdqc.modules import RecurrentSuccessPredictor
    from torchrl_tdqc.objectives import TDQCLoss

    torch.manual_seed(0)
    eps = [
        TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t]) for t in (5, 3)
    ]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
    net = RecurrentSuccessPredictor("features", 3, hidden_size=8)
    return TDQCLoss(net, **kwargs), batch, net


@case("loss: make_value_estimator('tdlambda') gets lambda 0.8")
def _(name):
    from torchrl.objectives.utils import ValueEstimators

    loss, batch, _ = _loss_setup(class_weights=None)
    loss.make_value_estimator("tdlambda")
    got = float(loss._value_estimator.lmbda if hasattr(loss._value_estimator, "lmbda") else -1)
    loss2, _, _ = _loss_setup(class_weights=None)
    loss2.make_value_estimator(ValueEstimators.TDLambda)
    want = float(loss2._value_estimator.lmbda)
    record(name, "right" if abs(got - 0.8) < 1e-6 and abs(want - 0.8) < 1e-6 else "silent", f"lmbda={got}")


@case("loss: make_value_estimator('tdlambda', lmbda=0)")
def _(name):
    loss, batch, _ = _loss_setup(class_weights=None)
    cat, note = classify_error(lambda: (loss.make_value_estimator("tdlambda", lmbda=0.0), loss(batch)))
    record(name, "right" if cat is None else "deep", note)


@case("loss: estimator instance")
def _(name):
    from torchrl.objectives.value import TD0Estimator

    loss, batch, net = _loss_setup(class_weights=None)
    cat, note = classify_error(lambda: (loss.make_value_estimator(TD0Estimator(gamma=1.0, value_network=None)),
                                        loss(batch)))
    record(name, "right" if cat is None else "deep", note)


@case("loss: estimator class")
def _(name):
    from torchrl.objectives.value import TDLambdaEstimator

    loss, batch, net = _loss_setup(class_weights=None)
    cat, note = classify_error(lambda: (loss.make_value_estimator(TDLambdaEstimator, gamma=1.0, lmbda=0.5),
                                        loss(batch)))
    record(name, "right" if cat is None else "deep", note)


for _label, _weights in (("list", [1.0, 2.0]), ("tuple", (1.0, 2.0)), ("float", 2.0), ("negative tensor", None)):

    @case(f"loss: class_weights {_label}")
    def _(name, w=_weights, label=_label):
        if label == "negative tensor":
            w = torch.tensor([-1.0, 1.0])
        cat, note = classify_error(lambda: _loss_setup(class_weights=w), "class_weights")
        record(name, cat or "silent", note)


for _label, _kw in (("lmbda 1.5", ("tdlambda", {"lmbda": 1.5})), ("gamma 1.5", ("td0", {"gamma": 1.5}))):

    @case(f"loss: {_label}")
    def _(name, kw=_kw, label=_label):
        loss, batch, _ = _loss_setup(class_weights=None)
        cat, note = classify_error(lambda: loss.make_value_estimator(kw[0], **kw[1]), label.split()[0])
        record(name, cat or "silent", note)


@case("loss: sigma_ratio 0")
def _(name):
    cat, note = classify_error(lambda: _loss_setup(class_weights=None, sigma_ratio=0.0), "sigma")
    record(name, cat or "silent", note)


@case("loss: in_keys include 'success' with tensor class weights")
def _(name):
    loss, _, _ = _loss_setup(class_weights=torch.tensor([1.0, 2.0]))
    record(name, "right" if "success" in loss.in_keys else "silent", str(loss.in_keys))


@case("loss: in_keys include ('next', obs)")
def _(name):
    loss, _, _ = _loss_setup(class_weights=None)
    record(name, "right" if ("next", "features") in loss.in_keys else "silent", str(loss.in_keys))


@case("loss: all-padding batch")
def _(name):
    loss, batch, _ = _loss_setup(class_weights=None)
    batch = batch.clone()
    batch["mask"] = torch.zeros_like(batch["mask"])
    cat, note = classify_error(lambda: loss(batch), "mask")
    record(name, cat or "silent", note)


def _set_nan(b):
    b["features"][0, 1, 0] = float("nan")


def _set_reward(b):
    b["next", "reward"][0, 4, 0] = 5.0


def _widen(b):
    b["features"] = torch.randn(*b.batch_size, 5)


def _to_double(b):
    b["features"] = b["features"].double()


for _label, _edit, _hints in (
    ("NaN on a real step", _set_nan, ("features", "episode")),
    ("reward 5", _set_reward, ("reward", "episode")),
    ("wrong feature size", _widen, ("features", "5")),
    ("wrong feature dtype", _to_double, ("features", "float64")),
):

    @case(f"loss: {_label}")
    def _(name, edit=_edit, hints=_hints):
        loss, batch, _ = _loss_setup(class_weights=None)
        batch = batch.clone()
        edit(batch)
        record(name, *_or_silent(classify_error(lambda: loss(batch), *hints)))


@case("loss: keyword tensors (dispatch)")
def _(name):
    loss, batch, _ = _loss_setup(class_weights=None)
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: batch.get(k) for k in loss.in_keys if k in batch.keys(True)}
    cat, note = classify_error(lambda: loss(**kwargs))
    record(name, "right" if cat is None else "deep", note)


@case("loss: unknown loss_function")
def _(name):
    record(name, *_or_silent(classify_error(lambda: _loss_setup(loss_function="mse"), "loss_function")))


@case("loss: unknown class_weights string")
def _(name):
    record(name, *_or_silent(classify_error(lambda: _loss_setup(class_weights="inverse"), "class_weights")))


@case("safe loss: class_weights list")
def _(name):
    from torchrl_tdqc.modules import MLPSuccessPredictor
    from torchrl_tdqc.objectives import SafeCumulativeLoss

    net = MLPSuccessPredictor("features", 3, hidden_size=8)
    record(name, *_or_silent(classify_error(lambda: SafeCumulativeLoss(net, class_weights=[1.0, 2.0]),
                                            "class_weights")))


# ----------------------------------------------------------------------------------------- library, other
@case("data: to_padded_episodes on an empty dataset")
def _(name):
    td = small_dataset(4)[:0]
    record(name, *_or_silent(classify_error(lambda: to_padded_episodes(td), "empty")))


@case("training: fit_predictor with an empty validation set")
def _(name):
    from torchrl_tdqc.training import fit_predictor

    loss, batch, net = _loss_setup(class_weights=None)
    cat, note = classify_error(lambda: fit_predictor(net, loss, batch, batch[:0], epochs=1, batch_size=2), "val")
    record(name, cat or "silent", note)


@case("conformal: NaN threshold gives no alarm")
def _(name):
    from torchrl_tdqc import conformal

    scores = np.array([[0.1, 0.5, 0.9]])
    mask = np.ones((1, 3), dtype=bool)
    cat, note = classify_error(lambda: conformal.first_alarm(scores, mask, np.array([np.nan])), "nan|non-finite")
    record(name, cat or "silent", note)


@case("conformal: NaN predictor output gives no alarm")
def _(name):
    from torchrl_tdqc import conformal

    scores = np.array([[0.1, np.nan, 0.9]])
    mask = np.ones((1, 3), dtype=bool)
    cat, note = classify_error(lambda: conformal.first_alarm(scores, mask, np.array([0.5])), "nan|non-finite")
    record(name, cat or "silent", note)


@case("conformal: alpha 1.5")
def _(name):
    from torchrl_tdqc import conformal

    record(name, *_or_silent(classify_error(lambda: conformal.FunctionalConformalBand(1.5), "alpha")))


# ----------------------------------------------------------------- bounded loading, signals, importer layouts
def bounded_child(code: str, headroom_gib: float = 1.0, env: dict | None = None) -> tuple[str, str]:
    """Runs ``code`` in a child capped at its post-import address space plus ``headroom_gib`` (a
    checkout that allocates what a bomb declares fails there, not on this machine); the child
    prints ``RESULT <json>``. Returns ``(error type or 'loaded' or 'killed', message)``."""
    prelude = (
        "import json, resource, time, torch, numpy, torchrl_tdqc.data.importers\n"
        "vm = int(next(l for l in open('/proc/self/status') if l.startswith('VmSize')).split()[1]) * 1024\n"
        f"resource.setrlimit(resource.RLIMIT_AS, (vm + int({headroom_gib} * 2 ** 30), resource.RLIM_INFINITY))\n"
        "t0 = time.process_time()\n"
        "try:\n"
        + "".join(f"    {line}\n" for line in code.splitlines()) +
        "    out = ('loaded', '')\n"
        "except BaseException as err:\n"
        "    out = (type(err).__name__, str(err))\n"
        "print('RESULT', json.dumps([*out, time.process_time() - t0]))\n"
    )
    child_env = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    try:
        proc = subprocess.run([sys.executable, "-c", prelude], capture_output=True, text=True, timeout=300,
                              env=child_env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return "killed", "still running after 300 s"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if not lines:
        return "killed", f"exit {proc.returncode}: {proc.stderr[-200:]}"
    kind, message, cpu = json.loads(lines[0].removeprefix("RESULT "))
    return kind, f"{message} [{cpu:.1f} s CPU]"


def classify_child(result, types, *hints):
    """'clear' for an error of ``types`` naming every hint (``a|b``: either), 'silent' if it loaded."""
    kind, message = result
    if kind == "loaded":
        return "silent", "loaded without an error " + message
    msg = message.lower()
    if kind in types and all(any(alt.lower() in msg for alt in h.split("|")) for h in hints):
        return "clear", f"{kind}: {message}"
    return "deep", f"{kind}: {message}"


class _Reduces:
    def __init__(self, fn, *fn_args):
        self.fn, self.fn_args = fn, fn_args

    def __reduce__(self):
        return self.fn, self.fn_args


def _zip_bomb_storage(nbytes: int) -> _Reduces:
    import zipfile

    buf = io.BytesIO()
    torch.save(torch.zeros(2), buf)
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as src, \
            zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, bytes(nbytes) if "/data/" in info.filename else src.read(info.filename))
    return _Reduces(torch.storage._load_from_bytes, out.getvalue())


_BOMBS = {
    "stride-0 tensor [5, 7, 2e9]": lambda: torch.zeros(1).as_strided((5, 7, 2_000_000_000), (0, 0, 0)),
    "bytes(3e9)": lambda: _Reduces(bytes, 3_000_000_000),
    "set(range(1e10))": lambda: _Reduces(set, range(10 ** 10)),
    "numpy.ndarray((5, 7, 2e9))": lambda: _Reduces(np.ndarray, (5, 7, 2_000_000_000)),
    "deflated zip of 16 MB in a torch storage": lambda: _zip_bomb_storage(1 << 24),
    "100 000 references to one 4 KB tensor": lambda: [torch.zeros(1000)] * 100_000,
}

for _bomb, _make in _BOMBS.items():

    @case(f"pickle bomb: {_bomb} (safe_load)")
    def _(name, make=_make):
        import pickle

        path = TMP / f"bomb-{len(RESULTS)}.pkl"
        path.write_bytes(pickle.dumps({"hidden_states": make(), "task_id": 0}))
        result = bounded_child(f"torchrl_tdqc.data.importers.safe_load({str(path)!r})")
        cat, note = classify_child(result, ("UnsafePickleError", "ValueError"), str(path), "declare")
        record(name, cat, f"{path.stat().st_size} B file: {note}")


@case("pickle bomb: a list nested in itself 2 ** 40 times by memo references (safe_load)")
def _(name):
    import pickle

    nested = [1]
    for _ in range(40):
        nested = [nested, nested]
    path = TMP / "bomb-nested.pkl"
    path.write_bytes(pickle.dumps({"x": nested}))
    kind, note = bounded_child(f"torchrl_tdqc.data.importers.safe_load({str(path)!r})")
    record(name, "right" if kind == "loaded" else "deep", f"{path.stat().st_size} B file: {kind} {note}")


for _bomb in ("stride-0 tensor [5, 7, 2e9]", "bytes(3e9)"):

    @case(f"pickle bomb: {_bomb} in a rollout folder (import_openvla names the file)")
    def _(name, bomb=_bomb):
        import pickle

        from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture

        src = TMP / f"bomb-folder-{len(RESULTS)}"
        written = write_openvla_fixture(src, tasks=1, episodes_per_task=3, top_k=None)
        bad = src / f"{written[1].name}.pkl"
        rec = pickle.loads(bad.read_bytes())
        if bomb.startswith("stride-0"):
            rec["hidden_states"] = torch.zeros(1).as_strided((written[1].length, 7, 2_000_000_000), (0, 0, 0))
        else:
            rec["mp4_path"] = _BOMBS[bomb]()
        bad.write_bytes(pickle.dumps(rec))
        result = bounded_child(f"torchrl_tdqc.data.importers.import_openvla({str(src)!r}, {str(src) + '-out'!r})")
        cat, note = classify_child(result, ("RolloutImportError",), str(bad))
        if Path(str(src) + "-out").exists():
            cat, note = "silent", "a dataset was written: " + note
        record(name, cat, note)


def _checkpoint_damage(kind: str, raw: bytes) -> bytes:
    import zipfile

    if kind == "truncated":
        return raw[: len(raw) // 2]
    if kind == "empty":
        return b""
    if kind == "overwritten data.pkl":
        start = raw.index(b"data.pkl") + 60
        return raw[:start] + b"x" * 200 + raw[start + 200:]
    if kind == "zip member declaring 3 GB":
        with zipfile.ZipFile(io.BytesIO(raw)) as src:
            members = {i.filename: src.read(i.filename) for i in src.infolist()}
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as dst:
            for member, content in {**members, "archive/data/99": bytes(1 << 24)}.items():
                dst.writestr(member, content)
        return out.getvalue().replace((1 << 24).to_bytes(4, "little"), (3_000_000_000).to_bytes(4, "little"))
    payload = torch.load(io.BytesIO(raw), weights_only=True)  # a stride-0 weight of 4 GB over one element
    payload["state_dict"][next(iter(payload["state_dict"]))] = torch.zeros(1).as_strided((10 ** 9,), (0,))
    buf = io.BytesIO()
    torch.save(payload, buf)
    return buf.getvalue()


for _damage in ("truncated", "empty", "overwritten data.pkl", "zip member declaring 3 GB", "stride-0 weight"):

    @case(f"checkpoint: cached policy, {_damage} (load_or_train_policy)")
    def _(name, damage=_damage):
        from envs.bc import BCConfig, policy_path
        from envs.policy import TokenPolicy

        home = TMP / f"ckpt-home-{len(RESULTS)}"
        os.environ["TORCHRL_TDQC_HOME"], before = str(home), os.environ.get("TORCHRL_TDQC_HOME")
        try:
            path = policy_path(BCConfig())
        finally:
            os.environ["TORCHRL_TDQC_HOME"] = before or ""
        TokenPolicy(num_tasks=10).save(path)
        path.write_bytes(_checkpoint_damage(damage, path.read_bytes()))
        result = bounded_child("from envs.bc import load_or_train_policy, BCConfig\nload_or_train_policy(BCConfig())",
                               env={"TORCHRL_TDQC_HOME": str(home)})
        cat, note = classify_child(result, ("ValueError",), str(path), "delete")
        if cat == "clear" and "weights_only" in note:
            cat, note = "deep", "advises weights_only: " + note
        record(name, cat, note)


for _key, _value in (("chosen_token_probs", 5.0), ("chosen_token_probs", -7.0), ("token_probs", 7.5),
                     ("token_entropy", -9.0)):

    @case(f"signals: {_key} = {_value:g} (save_dataset)")
    def _(name, key=_key, value=_value):
        g = torch.Generator().manual_seed(0)
        eps = []
        for t in (3, 4):
            probs = torch.rand(t, 7, 5, generator=g).sort(-1, descending=True).values / 5
            eps.append(TensorDict({"token_probs": probs, "chosen_token_probs": probs[..., 0].clone(),
                                   "token_entropy": torch.rand(t, 7, generator=g)}, [t]))
        eps[1][key][1, 2] = value
        td = build_dataset(eps, labels=[1, 0], task_ids=[0, 0])
        path = TMP / f"signals-{len(RESULTS)}"
        record(name, *_or_silent(classify_error(lambda: save_dataset(td, path, {"tasks": ["a"]}), key,
                                                f"{value:g}", "episode 1")))


for _column, _value, _key in (("action/token_3_prob", "7.5", "chosen_token_probs"),
                              ("action/token_0_entropy", "-9", "token_entropy")):

    @case(f"signals: CSV {_column} = {_value} (import_openvla)")
    def _(name, column=_column, value=_value, key=_key):
        from torchrl_tdqc.data.importers import import_openvla
        from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture

        src = TMP / f"signals-src-{len(RESULTS)}"
        written = write_openvla_fixture(src, tasks=1, episodes_per_task=3, top_k=None)
        bad = src / f"{written[1].name}.csv"
        lines = bad.read_text().splitlines()
        cells = lines[2].split(",")
        cells[lines[0].split(",").index(column)] = value
        lines[2] = ",".join(cells)
        bad.write_text("\n".join(lines) + "\n")
        record(name, *_or_silent(classify_error(lambda: import_openvla(src, str(src) + "-out"), bad.name, key,
                                                f"{float(value):g}")))


@case("importer: a CSV-only OpenVLA folder (SAFE's layout) imports its token signals")
def _(name):
    import csv as csv_module

    from torchrl_tdqc.data.importers import import_openvla
    from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture

    src = TMP / "csv-only"
    written = write_openvla_fixture(src, tasks=2, episodes_per_task=3)
    for pkl in src.glob("*.pkl"):  # written by hand here: a checkout's fixture may not have the option
        pkl.unlink()
    cat, note = classify_error(lambda: _STATE.update(out=import_openvla(src, TMP / "csv-only-out")))
    if cat is not None:
        record(name, "deep", "refused: " + note)
        return
    td, meta = load_dataset(TMP / "csv-only-out")
    with open(src / f"{written[0].name}.csv", newline="") as f:
        rows = list(csv_module.DictReader(f))
    first = td[td["episode"] == 0]
    same = (len(rows) == first.batch_size[0] and "features" not in td.keys()
            and abs(float(first["chosen_token_probs"][0, 0]) - float(rows[0]["action/token_0_prob"])) < 1e-6
            and meta["num_episodes"] == len(written))
    record(name, "right" if same else "silent", f"{meta['num_episodes']} episodes, keys {sorted(td.keys())}")


for _layout, _entry, _hint in (("pi0", "pre_velocity", "feature_key="), ("pi0fast", "pre_logits", "feature_key="),
                               ("openvla", "hidden_states", "features=none")):

    @case(f"importer: {_layout} records without {_entry} suggest {_hint}")
    def _(name, layout=_layout, entry=_entry, hint=_hint):
        import pickle

        from torchrl_tdqc.data.importers import import_rollouts
        from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture, write_records_fixture

        src = TMP / f"missing-{layout}"
        if layout == "openvla":
            write_openvla_fixture(src, tasks=1, episodes_per_task=2)
            files = list(src.glob("*.pkl"))
        else:
            write_records_fixture(src, layout=layout, tasks=1, episodes_per_task=2)
            files = list((src / "policy_records").glob("*.pkl"))
        for path in files:
            rec = pickle.loads(path.read_bytes())
            rec["renamed"] = rec.pop(entry)
            path.write_bytes(pickle.dumps(rec))
        record(name, *_or_silent(classify_error(lambda: import_rollouts(layout, src, TMP / f"{src.name}-out"), entry,
                                                hint)))


def trainer_case(name, overrides, hints, check=None):
    @case(name)
    def _(n):
        cat, note = classify_error(lambda: _STATE.update(out=run_trainer(overrides)), *hints)
        if cat == "clear" and _STATE["work"]:
            cat, note = "deep", "late: " + note
        if cat is None:
            cat = "right" if check is not None and check(_STATE["out"]) else "silent"
        record(n, cat, note)


trainer_case("trainer: seeds overlap", ["seeds.tuning=[1]", "seeds.eval=[1]"], ["seeds"])
trainer_case("trainer: epochs=0", ["train.epochs=0"], ["epochs"])
trainer_case("trainer: lr<0", ["train.lr=-1", "tuning.enabled=false"], ["lr"])
trainer_case("trainer: batch_episodes=0", ["train.batch_episodes=0"], ["batch_episodes"])
trainer_case("trainer: alphas outside (0,1)", ["evaluation.alphas=[1.5]"], ["alphas"])
trainer_case("trainer: quantiles > 1", ["evaluation.quantiles=[0.0,1.5]"], ["quantiles"])
trainer_case("trainer: failed_fractions 1.7", ["ablation.failed_fractions=[1.0,1.7]"], ["failed_fractions"])
trainer_case("trainer: alphas too small for the calibration set", ["evaluation.alphas=[0.001]"], ["alpha"])
trainer_case("trainer: example_method typo", ["evaluation.example_method=RNN-TQDC"], ["example_method"])
trainer_case("trainer: unknown method", ["methods=[constant,RNN-TQDC]"], ["RNN-TQDC"])
trainer_case("trainer: missing dataset.path", ["dataset=path", f"dataset.path={TMP}/none"], ["dataset.path"])
trainer_case("trainer: dataset=synthetic experiment=ci (metadata from a ListConfig)",
             ["experiment=ci", "dataset=synthetic", "dataset.num_episodes=120"], [],
             check=lambda out: "summary" in out)


@case("trainer: wandb logger writes under the run folder only")
def _(name):
    home = TMP / "fakehome"
    home.mkdir(exist_ok=True)
    run_dir = TMP / "wandb-run"
    code = (
        "from pathlib import Path; from torchrl_tdqc.experiment.loggers import make_logger;"
        "lg = make_logger({'backend': 'wandb', 'offline': True, 'project': 'p'}, Path(%r), exp_name='x');"
        "lg.log_scalar('a', 1.0, step=0); lg.experiment.finish()"
    ) % (str(run_dir),)
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(HOME=str(home), WANDB_MODE="offline", PYTHONPATH=str(ROOT), XDG_CACHE_HOME="", XDG_DATA_HOME="",
               XDG_CONFIG_HOME="")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    outside = [str(p.relative_to(home)) for p in home.rglob("*") if p.is_file()]
    if proc.returncode != 0:
        record(name, "deep", proc.stderr[-300:])
    else:
        record(name, "right" if not outside else "silent", f"outside the run folder: {outside[:4]}")


# ------------------------------------------------------------------------- silent and unclear (issue 41)
@case("silent: bool reward gives the float reward's TD(0) targets")
def _(name):
    loss, batch, _ = _loss_setup(class_weights=None)
    coded = batch.clone()
    coded["next", "reward"] = coded["next", "reward"].bool()
    cat, note = classify_error(lambda: _STATE.update(t=loss.value_targets(coded)))
    if cat is None:
        want = loss.value_targets(batch)
        cat = "right" if torch.allclose(_STATE["t"], want) else "silent"
        got, want = (float(t[batch["mask"]].mean()) for t in (_STATE["t"], want))
        note = f"mean target {got:.3f} (float reward: {want:.3f})"
    record(name, cat, note)


def _to_long(b):
    b["features"] = b["features"].long()


def _float_terminated(b):
    b["next", "terminated"] = b["next", "terminated"].float()


for _label, _edit, _hints, _kw in (
    ("int64 features", _to_long, ("features", "int64"), {"class_weights": None}),
    ("float terminated", _float_terminated, ("terminated", "bool"), {"class_weights": None}),
    ("balanced class weights without success", lambda b: b.del_("success"), ("success",), {}),
):

    @case(f"unclear: loss {_label}")
    def _(name, edit=_edit, hints=_hints, kw=_kw):
        loss, batch, _ = _loss_setup(**kw)
        batch = batch.clone()
        edit(batch)
        record(name, *_or_silent(classify_error(lambda: loss(batch), *hints)))


@case("unclear: projection_layers=-1 (at construction)")
def _(name):
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    build = lambda: RecurrentSuccessPredictor("features", 3, hidden_size=8, projection_layers=-1)  # noqa: E731
    record(name, *_or_silent(classify_error(build, "projection_layers")))


def _fitted_band():
    from torchrl_tdqc.conformal import FunctionalConformalBand

    curves = np.random.default_rng(0).uniform(0, 0.3, size=(60, 20))
    return FunctionalConformalBand(0.1, seed=0).fit(curves, np.ones((60, 20), dtype=bool)), curves


@case("silent: band(2.7)")
def _(name):
    band, _ = _fitted_band()
    record(name, *_or_silent(classify_error(lambda: band.band(2.7), "length", "2.7")))


@case("silent: a scalar NaN threshold means no alarm (evaluate_band)")
def _(name):
    from torchrl_tdqc.conformal import evaluate_band

    _, curves = _fitted_band()
    mask = np.ones(curves.shape, dtype=bool)
    record(name, *_or_silent(classify_error(lambda: evaluate_band(float("nan"), curves, mask, np.zeros(60)),
                                            "threshold", "nan")))


@case("silent: negative task id without a task list (build_dataset, save_dataset)")
def _(name):
    eps = [TensorDict({"x": torch.ones(2, 1)}, [2]) for _ in range(4)]
    cat, note = classify_error(lambda: build_dataset(eps, labels=[1, 0, 1, 0], task_ids=[0, -1, 0, 1]), "task", "-1")
    td = small_dataset()
    td["task_id"] = torch.where(td["episode"] == 3, -2, td["task_id"])
    cat2, note2 = classify_error(lambda: save_dataset(td, TMP / "negative-task"), "task_id", "-2")
    record(name, (cat or "silent") if cat == cat2 else "silent", note + " | " + note2)


@case("silent: negative task id in StreamingDatasetWriter")
def _(name):
    from torchrl_tdqc.data.writer import StreamingDatasetWriter

    writer = StreamingDatasetWriter(TMP / "negative-task-stream")
    episode = TensorDict({"x": torch.ones(2, 1)}, [2])
    cat, note = classify_error(lambda: writer.append(episode, label=1, task_id=-2), "task id|task_id", "-2")
    writer.abort()
    record(name, cat or "silent", note)


@case("silent: split seed 1.7")
def _(name):
    from torchrl_tdqc.data import split_by_task

    record(name, *_or_silent(classify_error(lambda: split_by_task(small_dataset(), seed=1.7), "seed", "1.7")))


@case("silent: select_episodes of a missing id")
def _(name):
    from torchrl_tdqc.data import select_episodes

    record(name, *_or_silent(classify_error(lambda: select_episodes(small_dataset(), [0, 999]), "999")))


@case("silent: replay buffer with batch size 0")
def _(name):
    from torchrl_tdqc.data import episode_replay_buffer

    padded = to_padded_episodes(small_dataset())
    record(name, *_or_silent(classify_error(lambda: episode_replay_buffer(padded, batch_size=0), "batch_size")))


@case("unclear: format_version '1' (a string)")
def _(name):
    path = saved("format-version-text")
    meta = json.loads((path / "metadata.json").read_text())
    meta["format_version"] = "1"
    (path / "metadata.json").write_text(json.dumps(meta))
    (path / "manifest.json").unlink()  # else the edit is reported as damage
    record(name, *_or_silent(classify_error(lambda: load_dataset(path), "format_version", "(a str)")))


trainer_case("silent: trainer +train.epochz=3", ["+train.epochz=3"], ["epochz", "epochs"])
trainer_case("unclear: trainer dataset.num_episodes=-3", ["dataset.num_episodes=-3"], ["dataset.num_episodes"])
trainer_case("unclear: trainer with one task", ["dataset.num_tasks=1"], ["dataset.num_tasks", "2"])


@case("silent: dataset=path run records MetaWorld keys in results.json")
def _(name):
    path = saved("path-run", small_dataset(120))
    cat, note = classify_error(lambda: _STATE.update(
        out=run_trainer(["experiment=ci", "dataset=path", f"dataset.path={path}"])))
    if cat is None:
        recorded = sorted(_STATE["out"]["config"]["dataset"])
        cat, note = ("right" if recorded == ["kind", "missing_inputs", "path"] else "silent"), f"recorded {recorded}"
    record(name, cat, note)


@case("noise: a pool worker's progress bar makes a multiprocessing lock (leaked semaphore warnings)")
def _(name):
    # in a subprocess: the spawned workers import the main module, which must not be this probe
    (TMP / "probe_bar_job.py").write_text(
        "from tqdm.auto import tqdm\nfrom tqdm.std import TqdmDefaultWriteLock\n"
        "def job(x):\n    sum(tqdm(range(x), disable=True))\n"
        "    return getattr(TqdmDefaultWriteLock, 'mp_lock', None) is not None\n")
    (TMP / "probe_bar_main.py").write_text(
        "from torchrl_tdqc.experiment.launchers import LocalLauncher\nfrom probe_bar_job import job\n"
        "if __name__ == '__main__':\n    launcher = LocalLauncher(num_workers=2, progress=False)\n"
        "    print(sum(launcher.map(job, [2, 3], desc='probe')))\n    launcher.close()\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TMP), str(ROOT)]))
    proc = subprocess.run([sys.executable, str(TMP / "probe_bar_main.py")], env=env, capture_output=True, text=True,
                          timeout=300, cwd=TMP)
    if proc.returncode != 0:
        record(name, "deep", proc.stderr[-300:])
    else:
        made = int(proc.stdout.split()[-1])
        record(name, "silent" if made else "right", f"workers that made a semaphore: {made} of 2")


# ----------------------------------------------------------------------------------------- concurrency (issue 41)
def _versioned(k):
    td = small_dataset()
    td.set("features", td.get("features") + k)  # the same sizes: a mix is not caught by a size check
    return td


def _consistent(td, meta):
    return bool((td.get("features") == _versioned(meta["version"]).get("features")).all())


@case("concurrency: save and load of one path on two threads")
def _(name):
    import threading

    path = saved("threads", _versioned(0), {"tasks": ["a", "b", "c"], "version": 0})
    errors, mixed = [], []

    def saver():
        try:
            for k in range(1, 11):
                save_dataset(_versioned(k % 2), path, {"tasks": ["a", "b", "c"], "version": k % 2})
        except Exception as err:  # noqa: BLE001
            errors.append(f"save: {type(err).__name__}: {err}")

    def loader():
        for _ in range(20):
            try:
                td, meta = load_dataset(path)
                if not _consistent(td, meta):
                    mixed.append(meta["version"])
            except Exception as err:  # noqa: BLE001
                errors.append(f"load: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=saver), threading.Thread(target=loader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        load_dataset(path)
        lost = False
    except Exception:  # noqa: BLE001
        lost = True
    if lost or any(e.startswith("save") for e in errors):
        record(name, "data loss", "; ".join(errors)[:300])
    elif mixed or errors:
        record(name, "silent", f"{len(mixed)} mixed loads; {'; '.join(errors)[:200]}")
    else:
        record(name, "right", "30 loads during 10 saves: each one whole version")


def _resave_loop(path, k, rounds, queue):
    torch.set_num_threads(1)
    mixed = damaged = 0
    for _ in range(rounds):
        save_dataset(_versioned(k), path, {"tasks": ["a", "b", "c"], "version": k})
        try:
            td, meta = load_dataset(path)
            mixed += not _consistent(td, meta)
        except Exception:  # noqa: BLE001
            damaged += 1
    queue.put((mixed, damaged))


@case("concurrency: two processes re-saving and loading one path")
def _(name):
    import multiprocessing

    path = saved("processes", _versioned(0), {"tasks": ["a", "b", "c"], "version": 0})
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_resave_loop, args=(path, k, 25, queue)) for k in (1, 2)]
    for p in procs:
        p.start()
    reports = [queue.get(timeout=300) for _ in procs]
    for p in procs:
        p.join()
    mixed, damaged = (sum(r[i] for r in reports) for i in (0, 1))
    try:
        load_dataset(path)
    except Exception as err:  # noqa: BLE001
        record(name, "data loss", f"{type(err).__name__}: {err}")
        return
    record(name, "silent" if mixed or damaged else "right",
           f"50 loads: {mixed} mixed versions, {damaged} errors about a healthy dataset")


# ----------------------------------------------------------------------------------------- full disk (issue 41)
@case("full disk: save_dataset onto a 2 MB tmpfs")
def _(name):
    disk = TMP / "small-disk"
    disk.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)]
    if subprocess.run(mount, capture_output=True, check=False).returncode:
        record(name, "right", "skipped: cannot mount a tmpfs here")
        return
    code = ("import torch; from tensordict import TensorDict;"
            "from torchrl_tdqc.data import build_dataset, save_dataset;"
            "td = build_dataset([TensorDict({'features': torch.ones(200, 4096)}, [200])], labels=[1.0], task_ids=[0]);"
            f"save_dataset(td, {str(disk / 'ds')!r})")
    try:
        # cwd: the worktree on sys.path ahead of PYTHONPATH would test another checkout
        proc = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=TMP,
                              capture_output=True, text=True, timeout=300, check=False)
        left = sorted(p.name for p in disk.iterdir())
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    if proc.returncode < 0 or left:
        record(name, "data loss", f"exit {proc.returncode}, left {left}")
    elif f"no space left on device writing {disk / 'ds'}" in proc.stderr:
        record(name, "clear", proc.stderr.strip().splitlines()[-1][:300])
    else:
        record(name, "deep", proc.stderr[-300:])


# ----------------------------------------------------------------------------------------- symlinks (issue 41)
def _linked_out(name, member):
    path = saved(name)
    target, outside = path / member, TMP / f"{name}-outside"
    if target.is_dir():
        shutil.copytree(target, outside)
        shutil.rmtree(target)
    else:
        outside.write_bytes(target.read_bytes())  # byte-identical: the manifest's checksums match
        target.unlink()
    target.symlink_to(outside)
    cat, note = classify_error(lambda: load_dataset(path), f"{member}", "symbolic link")
    record(name, cat or "silent", note)


@case("symlinks: a leaf .memmap linked outside the dataset")
def _(name):
    _linked_out(name, "data/features.memmap")


@case("symlinks: data/ linked outside the dataset")
def _(name):
    _linked_out(name, "data")


# ----------------------------------------------------------------------------------------- forged metadata (issue 41)
def _forged(name, manifest, **entry):
    path = saved(name)
    if not manifest:
        (path / "manifest.json").unlink()
    meta_file = path / "data" / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta["features"].update(entry)
    meta_file.write_text(json.dumps(meta))
    cat, note = classify_error(lambda: load_dataset(path), "meta.json|features.memmap")
    record(name, cat or "silent", note)


@case("forged metadata: meta.json dtype float64 for float32 bytes, with a manifest")
def _(name):
    n = small_dataset().batch_size[0]
    _forged(name, True, shape=[n // 2, 7], dtype="torch.float64")


@case("forged metadata: meta.json dtype float64 for float32 bytes, no manifest")
def _(name):
    n = small_dataset().batch_size[0]
    _forged(name, False, shape=[n // 2, 7], dtype="torch.float64")


@case("forged metadata: meta.json unknown dtype, no manifest")
def _(name):
    _forged(name, False, dtype="torch.float8")


@case("forged metadata: NaN in metadata on save")
def _(name):
    path = TMP / name
    meta = {"tasks": ["a", "b", "c"], "score": math.nan}
    cat, note = classify_error(lambda: save_dataset(small_dataset(), path, meta), "score", "nan")
    record(name, cat or "silent", note if cat else f"wrote {(path / 'metadata.json').read_text()[:80]!r}")


# ----------------------------------------------------------------------------------------- collection
if args.collect:

    @case("collect: Ctrl-C stops within a few seconds")
    def _(name):
        home = TMP / "collect-home"
        (home / "policies").mkdir(parents=True)
        for f in (Path(os.environ["TORCHRL_TDQC_HOME"]) / "policies").glob("mt10-n2-*"):
            shutil.copy(f, home / "policies" / f.name)  # the CI policy, if cached: training it is not the case
        env = dict(os.environ, PYTHONPATH=str(ROOT), TORCHRL_TDQC_HOME=str(home), TORCHRL_TDQC_RUNS=str(TMP / "runs"))
        cmd = [sys.executable, str(ROOT / "trainers" / "collect_rollouts.py"), "size=ci", "progress=false",
               "num_episodes=200", "shard_size=1"]
        proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True)
        time.sleep(45)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
        t0 = time.time()
        try:
            proc.wait(timeout=60)
            waited = time.time() - t0
            record(name, "right" if waited < 10 else "deep", f"stopped {waited:.1f} s after SIGINT")
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            record(name, "deep", "still running 60 s after SIGINT (SIGKILL needed)")


counts = Counter(cat for _, cat, _ in RESULTS)
print()
print(f"{len(RESULTS)} cases: " + ", ".join(f"{counts[c]} {c}" for c in
                                           ("clear", "right", "deep", "silent", "data loss", "code run")))
# one row per family (the case name's prefix before ":"): the table docs/reliability.rst shows
CATEGORIES = ("clear", "right", "deep", "silent", "data loss", "code run")
families: dict[str, Counter] = {}
for case_name, cat, _ in RESULTS:
    families.setdefault(case_name.split(":", 1)[0], Counter())[cat] += 1
print()
print("| family | cases | " + " | ".join(CATEGORIES) + " |")
print("|---|---|" + "---|" * len(CATEGORIES))
for family, got in families.items():
    print(f"| {family} | {sum(got.values())} | " + " | ".join(str(got[c]) for c in CATEGORIES) + " |")
(TMP / "results.json").write_text(json.dumps(RESULTS, indent=1))
print(f"details: {TMP / 'results.json'}")
shutil.rmtree(TMP / "home", ignore_errors=True)
