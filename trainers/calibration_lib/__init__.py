"""Experiment logic of ``trainers/offline_calibrate.py``: the paper's methods, (seed, method) jobs, launchers, tables.

Kept out of the library (``torchrl_tdqc``) because it is about *this* experiment: the
paper's method names, its protocol and its table layout. The trainer script stays a
readable list of the protocol's steps.
"""
