"""The experiment layer: the paper's protocol built on the library's core.

Methods as objects (:mod:`~torchrl_tdqc.experiment.methods`), jobs and the protocol over seeds
and task splits (:mod:`~torchrl_tdqc.experiment.jobs`, :mod:`~torchrl_tdqc.experiment.protocol`),
the evaluation of a split, reports, figures, launchers, loggers and the trainers' CLI helper.
The core (``torchrl_tdqc.data``, ``objectives``, ``modules``, ``metrics``, ``conformal``,
``search``, ``training``, ...) imports nothing from here.
"""
