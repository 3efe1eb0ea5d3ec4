# An existing dataset folder (written by torchrl_tdqc.data.save_dataset): dataset=path dataset.path=/some/folder
kind: path
path: ???
# Methods whose signals the dataset lacks (an imported pi0 dataset has no token probabilities; one
# imported with features=none has no hidden states) are skipped with the reason printed and kept in
# results.json ("skipped_methods"); "error" stops instead.
missing_inputs: skip
