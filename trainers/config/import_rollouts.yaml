# python trainers/import_rollouts.py format=openvla src=<rollout folder> out=<dataset folder> [key=value ...]
#
# Imports published VLA rollouts (SAFE's and the TDQC authors' layouts) into a dataset in the
# trajectory contract, one episode at a time; then
#   python trainers/offline_calibrate.py dataset=path dataset.path=<dataset folder>
format: ???             # openvla | pi0fast | pi0 | univla
src: ???                # the rollout folder (openvla: the csv/pkl pairs; others: env_records/ + policy_records/)
out: ???                # the dataset folder to write (replaced atomically if it already is a dataset)
features: mean          # hidden states per step: mean (over tokens / horizon), flat (all kept) or none
feature_key: null       # pi0 / pi0fast / univla: the policy-record entry to read (null: the format's default)
match: order            # pi0 / pi0fast / univla: order (sorted files, model_infer_times) or filename (Franka)
full_length_only: false # pi0 / pi0fast / univla: per task, only the longest episodes (SAFE's real-robot rule)
top_k_kind: auto        # what top-k entries hold: auto (detected and recorded), probs or logits
top_k_logits: refuse    # logits with no top-1 probability: refuse, or renormalise over the top k (recorded)
on_error: raise         # raise: the first bad episode stops (out untouched); skip: skipped and listed
max_bytes: null         # the most bytes one tensor/array of a pickle may declare (null: each file's size bounds it)
progress: true

hydra:
  run:
    dir: ${oc.env:TORCHRL_TDQC_RUNS,outputs}/import_rollouts/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
