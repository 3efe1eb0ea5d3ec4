"""
Bring your own rollouts
=======================

**What you will learn**

* what a calibration dataset must hold (the trajectory contract), and how rollouts recorded
  in the layouts SAFE and the TDQC authors published (OpenVLA on LIBERO / WidowX, pi0 and
  pi0-FAST, UniVLA) become one, episode by episode, with :mod:`torchrl_tdqc.data.importers`;
* why their pickles are read with a restricted unpickler, and what it refuses;
* how top-10 *logits* stored under the name ``top10_probs`` are told apart from
  probabilities;
* how to run the whole calibration protocol on the imported folder.

Everything below runs on a small folder generated in the OpenVLA layout (no download), in a
few seconds.
"""

# %%
# The contract
# ------------
#
# A dataset is a folder written by :func:`~torchrl_tdqc.data.save_dataset` (or by the
# streaming :class:`~torchrl_tdqc.data.writer.StreamingDatasetWriter` the importers use): a
# memory-mapped ``[N_steps]`` TensorDict, ``metadata.json`` and a checksum manifest.
# Episodes are contiguous, and each step carries
#
# ===============================  ===============  ===========================================
# key                              per step         meaning
# ===============================  ===============  ===========================================
# ``"episode"``                    int64 ``[]``     the episode's id
# ``"task_id"``                    int64 ``[]``     index into ``metadata["tasks"]``
# ``"step_count"``, ``"is_init"``  ``[]``, ``[1]``  the step within the episode, True at t = 0
# ``"success"``                    float ``[1]``    the episode's label, on every step
# ``("next", "reward")``           float ``[1]``    the label on the last step, 0 elsewhere
# ``("next", "done")`` ...         bool ``[1]``     True on the last step only
# ``"chosen_token_probs"``         ``[D]``          the chosen action tokens' probabilities
# ``"token_entropy"``              ``[D]``          their entropies
# ``"token_probs"``                ``[D, K]``       top-k probabilities per action token
# ``"features"``                   ``[F]``          the policy's hidden states (pooled or flat)
# ``"action"``                     ``[A]``          the action (or the flattened action chunk)
# ===============================  ===============  ===========================================
#
# The signals decide which methods can run: the static scores read
# ``"chosen_token_probs"`` or ``"token_entropy"``, the black-box RNNs ``"token_probs"``, the
# white-box SAFE predictors ``"features"``. ``offline_calibrate.py dataset=path`` skips (and
# says why) every method whose signal a dataset lacks.
#
# Rollouts in the OpenVLA layout
# ------------------------------
#
# One episode is ``task{t}--ep{e}--succ{0|1}.csv`` (one row per step: the 7 action
# dimensions, each action token's probability and entropy) and a ``.pkl`` beside it (a
# pickled dict: ``hidden_states`` ``[T, 7, 4096]``, the task's suite, id and description, the
# episode index, spelled ``eposide_idx`` in the published files, and the outcome; the TDQC
# authors add ``probs`` ``[T, 7]`` and ``top10_probs`` ``[T, 7, 10]``).
# :func:`~torchrl_tdqc.data.importers.fixtures.write_openvla_fixture` writes such a folder
# with synthetic signals (small hidden states here, to stay fast).
#
# A folder of CSVs without any pickle (as SAFE publishes some of its rollouts) imports too:
# task, episode and outcome come from the file name, the action and the token signals from
# the CSV, and there are no features, so only the black-box methods apply
# (``write_openvla_fixture(..., pickles=False)`` writes one).

import pickle
import tempfile
from pathlib import Path

import torch

from torchrl_tdqc.data import load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.data.importers import UnsafePickleError, import_openvla, safe_load
from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture
from torchrl_tdqc.modules import StaticSuccessScorer
from torchrl_tdqc.training import stepwise_brier

torch.manual_seed(0)
root = Path(tempfile.mkdtemp())
written = write_openvla_fixture(root / "rollouts", tasks=4, episodes_per_task=12, hidden_dim=64, seed=0)
files = sorted(p.name for p in (root / "rollouts").iterdir())
print(len(files), "files, e.g.", files[:4])
print((root / "rollouts" / files[0]).read_text().splitlines()[0][:120], "...")

# %%
# Importing
# ---------
#
# :func:`~torchrl_tdqc.data.importers.import_openvla` reads one episode at a time, checks
# that its file name, CSV and pickle agree (task, episode, outcome, number of steps), builds
# it into the contract and appends it to the dataset on disk, so memory holds about one
# episode whatever the folder's size (``benchmarks/bench_import.py`` measures it on 200
# OpenVLA-sized episodes). The dataset appears at ``out`` only once complete: a bad episode
# stops the import with an error naming its file and leaves any previous dataset at ``out``
# as it was (``on_error="skip"`` leaves it out instead and lists it in the metadata).
#
# ``features="mean"`` averages the hidden states over the 7 action tokens (``[4096]`` for
# OpenVLA); ``"flat"`` keeps them all (``[7 * 4096]``).

summary = import_openvla(root / "rollouts", root / "dataset", features="mean")
print(summary.table())

td, meta = load_dataset(root / "dataset")
print({key: tuple(td[key].shape[1:]) for key in ("action", "chosen_token_probs", "token_entropy",
                                                  "token_probs", "features")})
print("per-task minimum length (SAFE's set_task_min_step):", meta["task_min_steps"])

# %%
# Probabilities or logits?
# ------------------------
#
# The TDQC authors' update script stores the top-10 *logits* of the 256 action bins under
# the name ``top10_probs``. The importer looks at the numbers: rows in [0, 1], sorted
# descending and summing to at most 1 are probabilities; anything else is logits. Logits
# alone cannot be normalised over the full vocabulary, but with the top-1 token's
# probability ``p_1`` (the ``probs`` entry) they can, exactly:
# ``p_k = p_1 exp(l_k - l_1)``, because ``p_1 = exp(l_1) / Z``. What was done is recorded:

print("top_k_source:", meta["top_k_source"])
p = td["token_probs"][0, 0]
print("first step, first token: top-10 probabilities", [round(float(x), 3) for x in p],
      "sum", round(float(p.sum()), 3))

# %%
# Without a top-1 probability the importer refuses (``top_k_logits="refuse"``), or, when
# asked with ``top_k_logits="renormalise"``, takes a softmax over the ten logits only, warns
# and records it in ``metadata["warnings"]``: those numbers are upper bounds of the true
# probabilities, not the probabilities.
#
# Reading pickles safely
# ----------------------
#
# ``pickle.load`` calls whatever a file names. The importers read every pickle with
# :func:`~torchrl_tdqc.data.importers.safe_load`, which rebuilds only tensors, NumPy arrays
# (bfloat16 ones included, without ``ml_dtypes``) and builtin containers, and refuses any
# other global before calling it:


class Payload:
    def __reduce__(self):
        return (print, ("this would have run on your machine",))


(root / "evil.pkl").write_bytes(pickle.dumps({"hidden_states": Payload()}))
try:
    safe_load(root / "evil.pkl")
except UnsafePickleError as err:
    print("refused:", str(err)[:110], "...")

# %%
# Calibrating on the imported dataset
# -----------------------------------
#
# The imported folder is an ordinary dataset: split it by task and fit any predictor. Here
# the static "average entropy" score, mapped to P(success) by isotonic regression on the
# training episodes, against the constant predictor, on the unseen tasks:

split = split_by_task(td, seed=1)
train, unseen = to_padded_episodes(split.train), to_padded_episodes(split.unseen)
scorer = StaticSuccessScorer(kind="avg_entropy").fit(train)
prob = scorer(unseen.clone(False))["state_value"].squeeze(-1)
rate = float(split.train["success"].mean())
print(f"unseen tasks {split.unseen_tasks}: stepwise Brier, avg entropy {stepwise_brier(prob, unseen):.3f}, "
      f"constant {stepwise_brier(torch.full_like(prob, rate), unseen):.3f}")

# %%
# The command line
# ----------------
#
# The same in two commands (the second runs the whole protocol of the paper: tuning seeds,
# evaluation seeds, every method whose inputs the dataset has, tables and figures)::
#
#     python trainers/import_rollouts.py format=openvla src=rollouts/ out=datasets/openvla
#     python trainers/offline_calibrate.py dataset=path dataset.path=datasets/openvla
#
# ``format=pi0fast`` / ``pi0`` / ``univla`` read the ``env_records/`` + ``policy_records/``
# layout (one step per policy call: the action chunk flattened; pi0-FAST's bfloat16 logits
# give token probabilities and entropies, pi0 has hidden states only, UniVLA stores probs and
# top-k probabilities; ``match=filename`` for the Franka file names). The import prints a
# per-task summary (episodes, success rate, length range) and the episodes it skipped.
