"""A method defined here, in the test file and not in the registry, runs through the protocol, the
report and the figures; a method that cannot run is named before any job or pool starts."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from sklearn.metrics import brier_score_loss

from torchrl_tdqc.data import load_dataset, save_dataset, split_by_task
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.figures import draw_figures
from torchrl_tdqc.experiment.launchers import LocalLauncher
from torchrl_tdqc.experiment.methods import LEVEL_GUESS_KEY, METHODS, LevelAnchor, Method, Scores, resolve_methods
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.report import build_report

SPLIT = {"unseen_fraction": 0.25, "train_fraction": 0.6}
TRAIN = {"epochs": 1, "patience": 1, "batch_episodes": 16, "lr": 3e-3, "weight_decay": 0.0,
         "target_update_interval": 2, "model": {"rnn_hidden": 8, "head_hidden": 8}}
EVALUATION = {"quantiles": [0.0, 0.5, 1.0], "ece_bins": 5, "alphas": [0.3], "fit_fraction": 0.5, "example_alpha": 0.3}


@dataclass(frozen=True)
class FixedProbability(Method):
    """P(success) = ``value`` at every step of every episode, optionally moved to each task's level."""

    value: float = 0.3
    anchored: bool = False
    name: str = "fixed"
    display: str = "Fixed P(success)"
    group: str = "Mine"
    signal_keys: tuple[str, ...] = ()

    def fit(self, train, context):
        def score(padded, *, other_suite=False):
            shape = tuple(padded.batch_size)
            return Scores(np.full(shape, self.value), np.full(shape, 1.0 - self.value))

        return LevelAnchor().wrap(score, train, context) if self.anchored else score


@dataclass(frozen=True)
class Flat(Method):
    """Returns one value per episode instead of one per step."""

    name: str = "flat"
    display: str = "Flat"
    group: str = "Mine"

    def fit(self, train, context):
        return lambda padded, other_suite=False: Scores(np.zeros(padded.batch_size[0]), np.zeros(padded.batch_size[0]))


class Unpicklable(Method):
    name, display, group = "unpicklable", "Unpicklable", "Mine"

    def __init__(self) -> None:
        self.transform = lambda x: x   # a lambda attribute: the job cannot reach a worker


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    td = HiddenProgressTask(num_tasks=4).sample(120, seed=0)
    return str(save_dataset(td, tmp_path_factory.mktemp("user_method") / "ds", {"tasks": ["a", "b", "c", "d"]}))


def _labels(td) -> tuple[np.ndarray, np.ndarray]:
    """Each episode's outcome and task, in episode order (the padded episodes' order)."""
    first = td.get("is_init").reshape(-1)
    return td.get("success")[first].reshape(-1).numpy(), td.get("task_id")[first].reshape(-1).numpy()


def test_a_method_defined_in_this_file_runs_through_the_protocol_the_report_and_the_figures(dataset, tmp_path):
    fixed, anchored = FixedProbability(), FixedProbability(anchored=True, name="fixed_anchored",
                                                           display="Fixed, at each task's level",
                                                           signal_keys=(LEVEL_GUESS_KEY,))
    assert "fixed" not in METHODS
    specs = [*resolve_methods(["constant"]), fixed, anchored]
    out = run_protocol(specs, dataset, tuning_seeds=[], eval_seeds=[1, 2], split=SPLIT, train=TRAIN,
                       evaluation=EVALUATION)
    assert [(r.seed, r.method) for r in out.eval_results] == [(s, m.name) for s in (1, 2) for m in specs]
    assert out.hparams["fixed"] == {}

    td, _ = load_dataset(dataset)
    briers = {"fixed": [], "fixed_anchored": []}
    for res in out.eval_results:
        split = split_by_task(td, res.seed, **SPLIT)
        train_y, train_tasks = _labels(split.train)
        for name, part in (("val_seen", split.val_seen), ("unseen", split.unseen)):
            y, tasks = _labels(part)
            got = res.splits[name]
            if res.method == "fixed":
                # 0.3 at every step: the Brier at stop time and at every time quantile is scikit-learn's of 0.3
                expected = brier_score_loss(y, np.full(len(y), 0.3))
                assert got["brier_stop"] == pytest.approx(expected, abs=1e-12)
                assert list(got["brier_q"].values()) == pytest.approx([expected] * 3, abs=1e-12)
                briers["fixed"].append(expected) if name == "val_seen" else None
            if res.method == "fixed_anchored" and name == "val_seen":
                # anchored, each seen task reads its training rate at its stop time
                rate = {k: train_y[train_tasks == k].mean() for k in np.unique(train_tasks)}
                expected = brier_score_loss(y, np.array([rate[k] for k in tasks]))
                assert got["brier_stop"] == pytest.approx(expected, abs=1e-6)
                briers["fixed_anchored"].append(expected)

    markdown, summary, _ = build_report(out.eval_results, methods=specs, splits=["val_seen", "unseen"], pairs=[])
    for name, display in (("fixed", "Fixed P(success)"), ("fixed_anchored", "Fixed, at each task's level")):
        row = next(r for r in summary["brier_table"] if r["method"] == name)
        assert (row["display"], row["group"]) == (display, "Mine")
        assert row["val_seen"][0] == pytest.approx(np.mean(briers[name]), abs=1e-6) and row["val_seen"][2] == 2
        assert display in markdown
    assert draw_figures(out.eval_results, specs, ["val_seen", "unseen"], tmp_path / "figures")


def test_a_user_method_with_wrong_shapes_is_named_with_the_shape_it_returned(dataset):
    with pytest.raises(ValueError, match=r"method 'flat': success_prob has shape \(\d+,\) on val_seen; expected "
                                         r"\[B, T\]"):
        run_protocol([Flat()], dataset, tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN,
                     evaluation=EVALUATION)


def test_a_user_method_that_does_not_pickle_is_named_before_the_pool_starts(dataset):
    launcher = LocalLauncher(num_workers=2, progress=False)
    with pytest.raises(ValueError, match="method 'unpicklable': it does not pickle"):
        run_protocol([*resolve_methods(["constant"]), Unpicklable()], dataset, tuning_seeds=[], eval_seeds=[1],
                     split=SPLIT, train=TRAIN, evaluation=EVALUATION, launcher=launcher)
    assert launcher._pool is None
    # in process, nothing is pickled: the same object is accepted (and fails only for want of a fit)
    with pytest.raises(NotImplementedError, match="method 'unpicklable': Unpicklable defines no fit"):
        run_protocol([Unpicklable()], dataset, tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN,
                     evaluation=EVALUATION)


def test_a_name_or_a_repeated_method_is_refused_before_any_job():
    with pytest.raises(ValueError, match=r"methods\[0\]: 'constant' is a str, not a torchrl_tdqc.experiment.methods.Method"):
        run_protocol(["constant"], "unused", tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN,
                     evaluation=EVALUATION)
    with pytest.raises(ValueError, match="methods: 'fixed' is listed twice"):
        run_protocol([FixedProbability(), FixedProbability(value=0.5)], "unused", tuning_seeds=[], eval_seeds=[1],
                     split=SPLIT, train=TRAIN, evaluation=EVALUATION)


def test_an_anchored_user_method_without_the_guess_key_is_named(dataset):
    bare = FixedProbability(anchored=True, name="anchored_bare")   # signal_keys lacks "token_entropy"
    with pytest.raises(ValueError, match=r"seed 1 anchored_bare: LevelAnchor reads 'token_entropy', which the "
                                         r"training episodes lack; add it to the method's signal_keys"):
        run_protocol([bare], dataset, tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN, evaluation=EVALUATION)


def test_a_pool_starts_a_costly_user_method_first_and_a_spec_of_no_family_is_refused():
    from torchrl_tdqc.experiment.jobs import Job
    from torchrl_tdqc.experiment.methods import MethodSpec
    from torchrl_tdqc.experiment.protocol import longest_first

    @dataclass(frozen=True)
    class Costly(FixedProbability):
        relative_cost: float = 10.0

    jobs = [Job(phase="eval", seed=1, method=m, hparams={}, dataset="d", split={}, train={}, evaluation={})
            for m in (METHODS["constant"], METHODS["RNN-TDQC"], Costly(name="costly"))]
    assert longest_first(jobs) == [2, 1, 0]
    with pytest.raises(ValueError, match=r"MethodSpec 'x': family='custom'; expected one of \['constant', 'static', "
                                         r"'reference', 'learned'\]"):
        MethodSpec(name="x", display="x", family="custom", group="g")


def test_a_registry_row_copied_under_another_name_runs_on_a_pool_and_trains_the_same_network(dataset):
    """A learned method that is a MethodSpec of the user's (not in METHODS), tuned with the grid's
    choice of the row it copies and sent to worker processes: with that row's job seed it gives
    the same numbers to the last bit."""
    from dataclasses import replace

    mine = replace(METHODS["RNN-TDQC"], name="my-RNN-TDQC", display="My RNN-TDQC", hparams_from="RNN-TDQC",
                   network_from="RNN-TDQC")
    assert mine.name not in METHODS
    launcher = LocalLauncher(num_workers=2, progress=False)
    try:
        out = run_protocol([*resolve_methods(["RNN-TDQC"]), mine], dataset, tuning_seeds=[0], eval_seeds=[1],
                           split=SPLIT, train=TRAIN, evaluation=EVALUATION, grid={"lr": [1e-3, 3e-3]},
                           launcher=launcher)
    finally:
        launcher.close()
    assert {r.method for r in out.tune_results} == {"RNN-TDQC"}
    assert out.hparams["my-RNN-TDQC"] == out.hparams["RNN-TDQC"]
    theirs, ours = out.eval_results
    assert (theirs.method, ours.method) == ("RNN-TDQC", "my-RNN-TDQC")
    assert ours.splits == theirs.splits and ours.training == theirs.training
