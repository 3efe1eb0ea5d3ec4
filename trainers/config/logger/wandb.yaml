# TorchRL's WandbLogger, offline by default (sync later with `wandb sync <run_dir>/wandb/...`).
backend: wandb
project: torchrl-tdqc
offline: true
