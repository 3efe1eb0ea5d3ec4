"""Importers of published VLA rollout layouts, the restricted unpickler and the streaming writer.

Fixture folders are generated in each exact layout (``torchrl_tdqc.data.importers.fixtures``);
every imported field is compared with what was written, recomputed independently here.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, to_padded_episodes
from torchrl_tdqc.data.importers import (
    RolloutImportError,
    UnsafePickleError,
    import_openvla,
    import_pi0,
    import_pi0_fast,
    import_rollouts,
    import_univla,
    safe_load,
    top_k_probabilities,
)
from torchrl_tdqc.data.importers.fixtures import task_min_steps, write_openvla_fixture, write_records_fixture
from torchrl_tdqc.data.writer import StreamingDatasetWriter
import envs.configs  # noqa: F401, E402  (registers the trainer schemas hydra composes)

TRAINERS = Path(__file__).resolve().parents[1] / "trainers"


def _episodes(td):
    ids = td["episode"]
    return [td[ids == i] for i in torch.unique(ids)]


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


# ----------------------------------------------------------------------------------------
# Streaming writer
# ----------------------------------------------------------------------------------------
def test_streaming_writer_matches_save_dataset_field_by_field(tmp_path):
    g = torch.Generator().manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 5, generator=g), "token_probs": torch.rand(t, 3, 4, generator=g),
                       "action": torch.randn(t, 2, generator=g).bfloat16(), "flag": torch.rand(t, generator=g) > 0.5},
                      [t]) for t in (3, 1, 4, 2)]
    labels, tasks = [1.0, 0.0, 1.0, 0.0], [0, 1, 0, 2]
    meta = {"tasks": ["a", "b", "c"]}
    save_dataset(build_dataset(eps, labels=labels, task_ids=tasks), tmp_path / "saved", meta)
    with StreamingDatasetWriter(tmp_path / "streamed") as writer:
        for ep, label, task in zip(eps, labels, tasks):
            writer.append(ep, label=label, task_id=task)
        writer.finalize(meta)
    ref, ref_meta = load_dataset(tmp_path / "saved")
    got, got_meta = load_dataset(tmp_path / "streamed")
    assert got_meta == ref_meta
    assert set(got.keys(True, True)) == set(ref.keys(True, True))
    for key in ref.keys(True, True):
        assert got[key].dtype == ref[key].dtype and torch.equal(got[key], ref[key]), key
    # the folders themselves are the same, byte for byte: memory-mapped layout, metadata.json
    # and the checksum manifest
    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    assert files(tmp_path / "streamed") == files(tmp_path / "saved")
    assert (tmp_path / "streamed" / "manifest.json").is_file()


def test_streaming_writer_leaves_an_existing_dataset_until_finalize(tmp_path):
    old = build_dataset([TensorDict({"x": torch.zeros(2, 1)}, [2])], labels=[1.0], task_ids=[0])
    save_dataset(old, tmp_path / "ds", {"tasks": ["old"]})
    with pytest.raises(ValueError, match=r"episode 1 differs from the first episode"):
        with StreamingDatasetWriter(tmp_path / "ds") as writer:
            writer.append(TensorDict({"x": torch.ones(3, 1)}, [3]), label=0.0, task_id=0)
            writer.append(TensorDict({"x": torch.ones(3, 2)}, [3]), label=0.0, task_id=0)
    td, meta = load_dataset(tmp_path / "ds")
    assert meta["tasks"] == ["old"] and td.batch_size[0] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folder left behind


def test_streaming_writer_refuses_to_replace_a_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "rollouts").mkdir()
    (tmp_path / "rollouts" / "task0--ep0--succ1.csv").write_text("x")
    with pytest.raises(FileExistsError, match=r"rollouts exists and is not a dataset written by torchrl_tdqc"):
        StreamingDatasetWriter(tmp_path / "rollouts")
    assert [p.name for p in (tmp_path / "rollouts").iterdir()] == ["task0--ep0--succ1.csv"]


# ----------------------------------------------------------------------------------------
# Restricted unpickler
# ----------------------------------------------------------------------------------------
class _WritesAFile:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


class _RunsAShellCommand:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


class _Execs:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (exec, (f"open({str(self.path)!r}, 'w').write('pwned')",))


@pytest.mark.parametrize("payload", [_WritesAFile, _RunsAShellCommand, _Execs])
def test_malicious_pickle_is_refused_and_runs_nothing(tmp_path, payload):
    marker = tmp_path / "pwned"
    bad = tmp_path / "task0--ep0--succ1.pkl"
    bad.write_bytes(pickle.dumps({"hidden_states": torch.zeros(2, 7, 4), "x": payload(marker)}))
    with pytest.raises(UnsafePickleError, match=r"refused to load (builtins|io|posix|nt)\.\w+ in .*succ1\.pkl"):
        safe_load(bad)
    assert not marker.exists()


def test_malicious_pickle_in_a_rollout_folder_stops_the_import_and_names_the_file(tmp_path):
    write_openvla_fixture(tmp_path / "src", tasks=2, episodes_per_task=3)
    marker = tmp_path / "pwned"
    bad = tmp_path / "src" / "task1--ep2--succ0.pkl"
    if not bad.exists():
        bad = sorted((tmp_path / "src").glob("task1--ep2--*.pkl"))[0]
    bad.write_bytes(pickle.dumps({"hidden_states": _RunsAShellCommand(marker)}))
    with pytest.raises(RolloutImportError, match=rf"{bad.name}: refused to load posix\.system"):
        import_openvla(tmp_path / "src", tmp_path / "out")
    assert not marker.exists() and not (tmp_path / "out").exists()
    summary = import_openvla(tmp_path / "src", tmp_path / "out", on_error="skip")
    assert not marker.exists()
    assert [s["file"] for s in summary.skipped] == [str(bad)]
    assert summary.metadata["num_episodes"] == 5
    assert load_dataset(tmp_path / "out")[1]["skipped"][0]["file"] == str(bad)


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_safe_load_rebuilds_tensors_arrays_and_containers(tmp_path, protocol):
    import collections

    import ml_dtypes

    bf16 = np.arange(6, dtype=np.float32).reshape(2, 3).astype(ml_dtypes.bfloat16)
    obj = {
        "t": torch.randn(3, 7, 5), "t_bf16": torch.randn(2, 3).bfloat16(), "t_view": torch.randn(4, 6)[:, 1],
        "a": np.arange(6.0).reshape(2, 3), "a_f": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "a_bf16": bf16, "f": np.float64(2.5), "i": np.int64(3), "s": "text", "l": [1, (2, 3)],
        "o": collections.OrderedDict(a=1), "b": b"xy", "set": {1, 2},
    }
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    out = safe_load(path)
    for key in ("t", "t_bf16", "t_view"):
        assert out[key].dtype == obj[key].dtype and torch.equal(out[key], obj[key])
    for key in ("a", "a_f"):
        assert np.array_equal(out[key], obj[key])
    # bfloat16 arrays come back as torch.bfloat16 with the same bits
    assert out["a_bf16"].dtype == torch.bfloat16
    assert torch.equal(out["a_bf16"].view(torch.int16), torch.from_numpy(bf16.view(np.int16)))
    assert out["f"] == 2.5 and out["i"] == 3 and out["l"] == [1, (2, 3)] and out["set"] == {1, 2} and out["b"] == b"xy"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64,
                                   torch.int32, torch.int16, torch.int8, torch.uint8, torch.bool])
def test_tensor_storages_are_read_as_torch_reads_them(tmp_path, dtype):
    base = (torch.randn(6, 5, generator=torch.Generator().manual_seed(0)) * 10).to(dtype)
    for value in (base, base[:, 1], base.t(), base[2:4], torch.empty(0, 3, dtype=dtype)):
        path = tmp_path / "t.pkl"
        path.write_bytes(pickle.dumps({"x": value}))
        reference = pickle.loads(path.read_bytes())["x"]  # torch's own rebuild of this file
        out = safe_load(path)["x"]
        assert out.dtype == reference.dtype and out.shape == reference.shape and torch.equal(out, reference)
        assert out.stride() == reference.stride()


def test_streaming_writer_rejects_nan_naming_the_key_and_episode(tmp_path):
    with StreamingDatasetWriter(tmp_path / "ds") as writer:
        writer.append(TensorDict({"features": torch.zeros(3, 4)}, [3]), label=1.0, task_id=0)
        bad = torch.zeros(2, 4)
        bad[1, 2] = float("nan")
        with pytest.raises(ValueError, match=r"key 'features': NaN or inf in episode 1"):
            writer.append(TensorDict({"features": bad}, [2]), label=0.0, task_id=0)
    assert not (tmp_path / "ds").exists()


def test_bfloat16_records_load_without_ml_dtypes(tmp_path):
    write_records_fixture(tmp_path, layout="pi0fast", tasks=1, episodes_per_task=1, lengths=(1, 1))
    record = next((tmp_path / "policy_records").glob("*meta.pkl"))
    code = (
        "import sys; sys.modules['ml_dtypes'] = None\n"  # importing it would fail
        "from torchrl_tdqc.data.importers import safe_load\n"
        f"r = safe_load({str(record)!r})\n"
        "import torch; assert r['logits'].dtype == torch.bfloat16, r['logits'].dtype\n"
        "print(tuple(r['logits'].shape))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(5, 32)"


def test_truncated_pickle_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps({"hidden_states": torch.zeros(4, 7, 8)})[:-40])
    with pytest.raises(ValueError, match=r"r\.pkl: not a readable pickle \(truncated or corrupt\?\)"):
        safe_load(path)


# ----------------------------------------------------------------------------------------
# OpenVLA
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("features", ["mean", "flat"])
def test_openvla_import_reproduces_every_field(tmp_path, features):
    written = write_openvla_fixture(tmp_path / "src", tasks=3, episodes_per_task=4, top_k="logits")
    summary = import_openvla(tmp_path / "src", tmp_path / "out", features=features)
    td, meta = load_dataset(tmp_path / "out")
    episodes = _episodes(td)
    assert len(episodes) == len(written) == meta["num_episodes"]
    assert meta["tasks"] == [f"libero task {t}: put the object {t} in the basket" for t in range(3)]
    assert meta["top_k_source"] == ["logits+max_prob"]
    for ep, src in zip(episodes, written):  # natural file order = the order written
        a = src.arrays
        assert ep.batch_size[0] == src.length
        assert int(ep["task_id"][0]) == src.task and meta["tasks"][src.task] == src.task_name
        assert bool(ep["success"][0, 0]) == src.success
        assert torch.equal(ep["step_count"], torch.arange(src.length))
        np.testing.assert_allclose(ep["action"].numpy(), a["action"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(ep["chosen_token_probs"].numpy(), a["chosen_token_probs"], atol=1e-6)
        np.testing.assert_allclose(ep["token_entropy"].numpy(), a["token_entropy"], atol=1e-5)
        # top-10 logits -> full 256-bin softmax probabilities, sorted
        np.testing.assert_allclose(ep["token_probs"].numpy(), a["top_k_probs"], atol=1e-5)
        hidden = a["hidden_states"]
        expected = hidden.mean(1) if features == "mean" else hidden.reshape(src.length, -1)
        np.testing.assert_allclose(ep["features"].numpy(), expected, atol=1e-6)
    assert [e["file"] for e in meta["episodes"]] == [f"{w.name}.csv" for w in written]
    assert summary.metadata["num_steps"] == sum(w.length for w in written)


def test_a_csv_only_openvla_folder_imports_token_signals_without_features(tmp_path):
    """SAFE's published layout: CSVs and no pickles; task, episode and outcome from the file name."""
    written = write_openvla_fixture(tmp_path / "src", tasks=3, episodes_per_task=4, pickles=False)
    assert not list((tmp_path / "src").glob("*.pkl"))
    summary = import_openvla(tmp_path / "src", tmp_path / "out")
    td, meta = load_dataset(tmp_path / "out")
    assert "features" not in td.keys() and "token_probs" not in td.keys()
    assert meta["layout"] == "csv-only" and meta["features"] == {"pooling": "none", "from": None}
    assert meta["tasks"] == ["task 0", "task 1", "task 2"]
    episodes = _episodes(td)
    assert len(episodes) == len(written) == summary.metadata["num_episodes"]
    for ep, src in zip(episodes, written):
        assert ep.batch_size[0] == src.length
        assert int(ep["task_id"][0]) == src.task and bool(ep["success"][0, 0]) == src.success
        np.testing.assert_allclose(ep["action"].numpy(), src.arrays["action"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(ep["chosen_token_probs"].numpy(), src.arrays["chosen_token_probs"], atol=1e-6)
        np.testing.assert_allclose(ep["token_entropy"].numpy(), src.arrays["token_entropy"], atol=1e-5)
    assert [(e["file"], e["source_episode"]) for e in meta["episodes"]] == [
        (f"{w.name}.csv", w.source_episode) for w in written]
    # one pickle present makes it the paired layout again: the others are missing their pickle
    (tmp_path / "src" / f"{written[-1].name}.pkl").write_bytes(pickle.dumps({"task_id": 2}))
    with pytest.raises(RolloutImportError, match=rf"mismatched pair: no {written[0].name}\.pkl"):
        import_openvla(tmp_path / "src", tmp_path / "out2")


def test_task_min_steps_follow_safes_rule(tmp_path):
    written = write_openvla_fixture(tmp_path / "src", tasks=4, episodes_per_task=5, lengths=(3, 15), seed=3)
    meta = import_openvla(tmp_path / "src", tmp_path / "out").metadata
    reference = task_min_steps(written)  # min episode length over each task's rollouts
    assert meta["task_min_steps"] == [reference[t] for t in range(4)]
    # and the T_k the metrics use, from the imported data itself
    from torchrl_tdqc.metrics import task_min_lengths

    padded = to_padded_episodes(load_dataset(tmp_path / "out")[0])
    assert task_min_lengths(padded["mask"].numpy(), padded["task_id"][:, 0].numpy()) == reference
    for t, stats in enumerate(meta["task_stats"]):
        lengths = [w.length for w in written if w.task == t]
        assert (stats["min_length"], stats["max_length"], stats["episodes"]) == (min(lengths), max(lengths), 5)
        assert stats["success_rate"] == pytest.approx(np.mean([w.success for w in written if w.task == t]))


def test_top10_probabilities_are_recognised_and_kept(tmp_path):
    written = write_openvla_fixture(tmp_path / "src", tasks=2, episodes_per_task=2, top_k="probs")
    meta = import_openvla(tmp_path / "src", tmp_path / "out").metadata
    td, _ = load_dataset(tmp_path / "out")
    assert meta["top_k_source"] == ["probs"]
    np.testing.assert_allclose(_episodes(td)[0]["token_probs"].numpy(), written[0].arrays["top10_probs"], atol=1e-7)


def test_top10_logits_without_a_top1_probability_are_refused_or_renormalised_with_a_flag():
    logits = torch.tensor([[3.0, 1.0, -0.5, -2.0]])
    with pytest.raises(RolloutImportError, match=r"are logits .*no top-1 probability"):
        top_k_probabilities(logits, Path("x.pkl"))
    with pytest.warns(UserWarning, match=r"renormalised over the top 4"):
        probs, how = top_k_probabilities(logits, Path("x.pkl"), on_logits="renormalise")
    assert how == "logits-renormalised-top-k"
    np.testing.assert_allclose(probs.numpy(), _softmax(logits.numpy()), atol=1e-6)
    # with the top-1 probability the full-vocabulary probabilities are exact
    full = torch.tensor([3.0, 1.0, -0.5, -2.0, 0.2, -1.0])
    p = torch.softmax(full, -1)
    probs, how = top_k_probabilities(full[:4].unsqueeze(0), Path("x.pkl"), max_prob=p.max().reshape(1))
    assert how == "logits+max_prob"
    np.testing.assert_allclose(probs[0].numpy(), p[:4].numpy(), atol=1e-6)


def test_ambiguous_top_k_entries_need_to_be_named():
    # small logits that pass for probabilities, but disagree with the top-1 probability
    values = torch.tensor([[0.4, 0.3, 0.2]])
    with pytest.raises(RolloutImportError, match=r"look like probabilities, but .* top_k_kind=probs or top_k_kind=logits"):
        top_k_probabilities(values, Path("x.pkl"), max_prob=torch.tensor([0.9]))
    probs, how = top_k_probabilities(values, Path("x.pkl"), kind="logits", max_prob=torch.tensor([0.2]))
    assert how == "logits+max_prob"
    np.testing.assert_allclose(probs.numpy(), 0.2 * np.exp(values.numpy() - 0.4), atol=1e-6)


def _rewrite_pkl(path, **changes):
    record = pickle.loads(path.read_bytes())
    for key, value in changes.items():
        if value is None:
            record.pop(key)
        else:
            record[key] = value
    path.write_bytes(pickle.dumps(record))


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda d, s: (d / f"{s}.pkl").unlink(), r"mismatched pair: no task0--ep1--succ\d\.pkl"),
        (lambda d, s: (d / f"{s}.csv").unlink(), r"mismatched pair: no task0--ep1--succ\d\.csv"),
        (lambda d, s: _rewrite_pkl(d / f"{s}.pkl", task_description=None), r"missing key\(s\) \['task_description'\]"),
        (lambda d, s: _rewrite_pkl(d / f"{s}.pkl", hidden_states=torch.zeros(2, 7, 16)),
         r"lengths disagree: hidden_states has 2 steps"),
        (lambda d, s: _rewrite_pkl(d / f"{s}.pkl", episode_success=1 - int(s[-1])),
         r"episode_success=\d contradicts the file name"),
        (lambda d, s: (d / f"{s}.csv").write_text((d / f"{s}.csv").read_text()[:-30]),
         r"\.csv: row \d+ has \d+ fields, the header 23 \(a truncated"),
        (lambda d, s: (d / f"{s}.pkl").write_bytes((d / f"{s}.pkl").read_bytes()[:200]),
         r"\.pkl: not a readable pickle \(truncated"),
        (lambda d, s: (d / f"{s}.csv").write_text("action/dx,action/dy\n0.1,0.2\n"), r"missing column\(s\)"),
    ],
    ids=["no-pkl", "no-csv", "missing-key", "length", "success-vs-name", "truncated-csv", "truncated-pkl",
         "missing-columns"],
)
def test_bad_episode_is_an_error_naming_the_file_and_the_dataset_is_untouched(tmp_path, break_it, message):
    written = write_openvla_fixture(tmp_path / "src", tasks=2, episodes_per_task=3)
    import_openvla(tmp_path / "src", tmp_path / "out")
    before = load_dataset(tmp_path / "out")[0].to_tensordict()
    stem = next(w.name for w in written if w.task == 0 and w.source_episode == 1)
    break_it(tmp_path / "src", stem)
    with pytest.raises(RolloutImportError, match=message) as info:
        import_openvla(tmp_path / "src", tmp_path / "out")
    assert info.value.path.name.startswith(stem)
    after = load_dataset(tmp_path / "out")[0]
    assert torch.equal(after["features"], before["features"])  # the previous dataset is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "src"]
    summary = import_openvla(tmp_path / "src", tmp_path / "out", on_error="skip")
    assert len(summary.skipped) == 1 and Path(summary.skipped[0]["file"]).name.startswith(stem)
    assert summary.metadata["num_episodes"] == len(written) - 1
    assert "skipped" in summary.table()


def test_a_folder_without_episodes_is_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no episodes in .*empty"):
        import_openvla(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(ValueError, match=r"no episodes: .*env_records holds no"):
        (tmp_path / "rec" / "env_records").mkdir(parents=True)
        (tmp_path / "rec" / "policy_records").mkdir()
        import_pi0_fast(tmp_path / "rec", tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------
# pi0 / pi0-FAST / UniVLA
# ----------------------------------------------------------------------------------------
def test_pi0_fast_import_reproduces_every_field(tmp_path):
    written = write_records_fixture(tmp_path / "src", layout="pi0fast", tasks=3, episodes_per_task=3)
    summary = import_pi0_fast(tmp_path / "src", tmp_path / "out")
    td, meta = load_dataset(tmp_path / "out")
    assert meta["top_k_source"] == ["softmax of full logits"] and meta["format"] == "pi0fast"
    assert meta["task_min_steps"] == [task_min_steps(written)[t] for t in range(3)]
    for ep, src in zip(_episodes(td), written):
        a = src.arrays
        probs = _softmax(a["logits"].astype(np.float64))
        top = np.sort(probs, -1)[..., ::-1][..., :10]
        assert ep.batch_size[0] == src.length and bool(ep["success"][0, 0]) == src.success
        assert int(ep["task_id"][0]) == src.task
        np.testing.assert_allclose(ep["token_probs"].numpy(), top, atol=1e-5)
        np.testing.assert_allclose(ep["chosen_token_probs"].numpy(), top[..., 0], atol=1e-5)
        np.testing.assert_allclose(ep["token_entropy"].numpy(), -(probs * np.log(probs)).sum(-1), atol=1e-4)
        np.testing.assert_allclose(ep["features"].numpy(), a["features_raw"].mean(1), atol=1e-5)
        np.testing.assert_allclose(ep["action"].numpy(), a["action"].reshape(src.length, -1), atol=1e-6)
    assert summary.metadata["num_episodes"] == 9


def test_pi0_import_has_features_only(tmp_path):
    written = write_records_fixture(tmp_path / "src", layout="pi0", tasks=2, episodes_per_task=3)
    import_pi0(tmp_path / "src", tmp_path / "out", features="flat")
    td, _ = load_dataset(tmp_path / "out")
    assert "token_probs" not in td.keys() and "chosen_token_probs" not in td.keys()
    for ep, src in zip(_episodes(td), written):
        np.testing.assert_allclose(ep["features"].numpy(), src.arrays["features_raw"].reshape(src.length, -1))


def _rename_entry(folder, old, new):
    for path in folder.glob("*.pkl"):
        record = pickle.loads(path.read_bytes())
        record[new] = record.pop(old)
        path.write_bytes(pickle.dumps(record))


def test_a_missing_feature_entry_names_the_option_that_fixes_it(tmp_path):
    written = write_records_fixture(tmp_path / "pi0", layout="pi0", tasks=1, episodes_per_task=2)
    _rename_entry(tmp_path / "pi0" / "policy_records", "pre_velocity", "velocity_features")
    with pytest.raises(RolloutImportError, match=r"missing key\(s\) \['pre_velocity'\]; found \['actions', 'state', "
                                                 r"'velocity_features'\]; pass feature_key=<the entry that holds the "
                                                 r"hidden states>, or features=none"):
        import_pi0(tmp_path / "pi0", tmp_path / "out")
    import_pi0(tmp_path / "pi0", tmp_path / "out", feature_key="velocity_features", features="flat")
    for ep, src in zip(_episodes(load_dataset(tmp_path / "out")[0]), written):
        np.testing.assert_allclose(ep["features"].numpy(), src.arrays["features_raw"].reshape(src.length, -1))

    write_openvla_fixture(tmp_path / "ov", tasks=1, episodes_per_task=2)
    _rename_entry(tmp_path / "ov", "hidden_states", "hidden")
    with pytest.raises(RolloutImportError, match=r"missing key\(s\) \['hidden_states'\]; found .*; pass "
                                                 r"features=none to import without features"):
        import_openvla(tmp_path / "ov", tmp_path / "out2")
    td, _ = load_dataset(import_openvla(tmp_path / "ov", tmp_path / "out2", features="none").path)
    assert "features" not in td.keys() and "chosen_token_probs" in td.keys()
    for importer, src in ((import_openvla, "ov"), (import_pi0, "pi0")):
        with pytest.raises(ValueError, match=r"features='avg'; expected one of \('mean', 'flat', 'none'\)"):
            importer(tmp_path / src, tmp_path / "out3", features="avg")
    assert not (tmp_path / "out3").exists()


def test_univla_import_skips_zero_padded_tokens_in_the_mean(tmp_path):
    written = write_records_fixture(tmp_path / "src", layout="univla", tasks=2, episodes_per_task=3)
    import_univla(tmp_path / "src", tmp_path / "out")
    td, meta = load_dataset(tmp_path / "out")
    assert meta["top_k_source"] == ["probs"]
    for ep, src in zip(_episodes(td), written):
        hidden = src.arrays["features_raw"]
        real = np.abs(hidden).sum(-1) > 0
        expected = (hidden * real[..., None]).sum(1) / real.sum(1, keepdims=True)
        np.testing.assert_allclose(ep["features"].numpy(), expected, atol=1e-6)
        np.testing.assert_allclose(ep["chosen_token_probs"].numpy(), src.arrays["probs"], atol=1e-7)
        np.testing.assert_allclose(ep["token_probs"].numpy(), src.arrays["top_k"], atol=1e-7)


def test_franka_names_are_matched_by_episode_and_global_step(tmp_path):
    written = write_records_fixture(tmp_path / "src", layout="pi0fast", tasks=2, episodes_per_task=3,
                                    franka_names=True)
    import_rollouts("pi0fast", tmp_path / "src", tmp_path / "out", match="filename")
    td, meta = load_dataset(tmp_path / "out")
    for ep, src in zip(_episodes(td), written):
        np.testing.assert_allclose(ep["features"].numpy(), src.arrays["features_raw"].mean(1), atol=1e-5)
    assert [e["source_episode"] for e in meta["episodes"]] == [w.source_episode for w in written]


def test_full_length_only_keeps_each_tasks_longest_episodes(tmp_path):
    written = write_records_fixture(tmp_path / "src", layout="pi0fast", tasks=3, episodes_per_task=6,
                                    lengths=(3, 5), franka_names=True)
    summary = import_pi0_fast(tmp_path / "src", tmp_path / "out", match="filename", full_length_only=True)
    longest = {t: max(w.length for w in written if w.task == t) for t in range(3)}
    kept = [w for w in written if w.length == longest[w.task]]
    assert [e["file"] for e in summary.metadata["episodes"]] == [f"{w.name}.pkl" for w in kept]
    assert sorted(summary.metadata["not_full_length"]) == sorted(f"{w.name}.pkl" for w in written
                                                                 if w.length != longest[w.task])
    assert summary.metadata["task_min_steps"] == [longest[t] for t in range(3)]


def test_records_that_do_not_add_up_are_errors(tmp_path):
    write_records_fixture(tmp_path / "src", layout="univla", tasks=2, episodes_per_task=2)
    extra = tmp_path / "src" / "policy_records" / "999999_meta.pkl"
    extra.write_bytes(next((tmp_path / "src" / "policy_records").glob("*meta.pkl")).read_bytes())
    with pytest.raises(ValueError, match=r"ask for \d+ policy calls .* holds \d+ \*meta\.pkl files"):
        import_univla(tmp_path / "src", tmp_path / "out")
    extra.unlink()
    env = sorted((tmp_path / "src" / "env_records").glob("*.pkl"))[1]
    record = pickle.loads(env.read_bytes())
    record["episode_success"] = not record["episode_success"]
    env.write_bytes(pickle.dumps(record))
    with pytest.raises(RolloutImportError, match=rf"{env.name}: episode_success=\d contradicts the file name"):
        import_univla(tmp_path / "src", tmp_path / "out")


# ----------------------------------------------------------------------------------------
# The trainers: import_rollouts.py, then offline_calibrate.py on the imported folder
# ----------------------------------------------------------------------------------------
def _compose(name, overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(TRAINERS / "config"), version_base=None):
        return compose(name, overrides=overrides)


@pytest.fixture
def trainers_path(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(TRAINERS))
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("WANDB_MODE", "offline")


def test_import_rollouts_script_prints_the_per_task_summary(tmp_path, trainers_path, capsys):
    import import_rollouts

    write_records_fixture(tmp_path / "src", layout="univla", tasks=2, episodes_per_task=3)
    cfg = _compose("import_rollouts", ["format=univla", f"src={tmp_path / 'src'}", f"out={tmp_path / 'out'}",
                                       "progress=false"])
    summary = import_rollouts.run(cfg)
    printed = capsys.readouterr().out
    assert "task  episodes  success rate  length min-max" in printed
    for t, stats in enumerate(summary.metadata["task_stats"]):
        assert f"{stats['min_length']}-{stats['max_length']}" in printed.splitlines()[1 + t]
    assert load_dataset(tmp_path / "out")[1]["num_episodes"] == 6


def test_offline_calibrate_skips_methods_without_their_inputs(tmp_path, trainers_path):
    import offline_calibrate

    write_records_fixture(tmp_path / "src", layout="pi0", tasks=3, episodes_per_task=6)
    import_pi0(tmp_path / "src", tmp_path / "ds")
    cfg = _compose("offline_calibrate", [
        "dataset=path", f"dataset.path={tmp_path / 'ds'}", f"run_dir={tmp_path / 'run'}", "logger=csv",
        "progress=false", "launcher.num_workers=1", "seeds.tuning=[0]", "seeds.eval=[1]", "tuning.enabled=false",
        "train.epochs=1", "train.batch_episodes=8", "methods=[constant,max_prob,SAFE-MLP-TDQC,RNN-TDQC]",
        "evaluation.alphas=[0.3]",
    ])
    out = offline_calibrate.run(cfg)
    assert set(out["skipped_methods"]) == {"max_prob", "RNN-TDQC"}
    assert "chosen_token_probs" in out["skipped_methods"]["max_prob"]
    assert {job["method"] for job in out["jobs"]["eval"]} == {"constant", "SAFE-MLP-TDQC"}
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["skipped_methods"] == out["skipped_methods"]


def test_a_pickle_size_cap_reaches_every_importer_and_the_script(tmp_path, trainers_path):
    import import_rollouts

    written = write_openvla_fixture(tmp_path / "ov", tasks=1, episodes_per_task=2, hidden_dim=16)
    write_records_fixture(tmp_path / "pi0", layout="pi0", tasks=1, episodes_per_task=2, feature_dim=16)
    hidden_bytes = written[0].length * 7 * 16 * 4  # float32 [T, 7, 16]
    with pytest.raises(RolloutImportError, match=rf"{written[0].name}\.pkl: .*declares {hidden_bytes} bytes, more "
                                                 r"than the cap max_bytes=1000"):
        import_openvla(tmp_path / "ov", tmp_path / "out", max_bytes=1000)
    with pytest.raises(RolloutImportError, match=r"step_0_meta\.pkl: .*more than the cap max_bytes=100"):
        import_pi0(tmp_path / "pi0", tmp_path / "out", max_bytes=100)
    assert import_openvla(tmp_path / "ov", tmp_path / "out", max_bytes=hidden_bytes * 10).metadata["num_episodes"] == 2
    for bad in (-1, 1.5, True, "1000"):
        with pytest.raises(ValueError, match=rf"max_bytes={bad!r}; expected a non-negative number of bytes"):
            import_pi0(tmp_path / "pi0", tmp_path / "out2", max_bytes=bad)
    cfg = _compose("import_rollouts", ["format=openvla", f"src={tmp_path / 'ov'}", f"out={tmp_path / 'out3'}",
                                       "progress=false", "max_bytes=1000"])
    with pytest.raises(RolloutImportError, match=r"more than the cap max_bytes=1000"):
        import_rollouts.run(cfg)
    assert not (tmp_path / "out2").exists() and not (tmp_path / "out3").exists()
