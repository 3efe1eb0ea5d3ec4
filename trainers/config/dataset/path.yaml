# An existing dataset folder (written by torchrl_tdqc.data.save_dataset): dataset=path dataset.path=/some/folder
kind: path
path: ???
