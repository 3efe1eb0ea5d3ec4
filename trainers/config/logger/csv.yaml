# TorchRL's CSVLogger, written under the run folder.
backend: csv
