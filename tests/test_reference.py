"""The references: the task-rate line across the seen tasks, and the per-task first-step classifier."""
import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score
from sklearn.model_selection import KFold, StratifiedKFold, cross_val_predict
from tensordict import TensorDict

from torchrl_tdqc.metrics import brier_skill_over_task_rate
from torchrl_tdqc.experiment.reference import (
    early_signal_mean,
    fit_first_step_reference,
    fit_pooled_first_step_reference,
    fit_task_rate_reference,
    make_classifier,
)


def _episodes(rates, signals, per_task=20, steps=12, lengths=None):
    """``per_task`` episodes per task: task k's labels have rate ``rates[k]``, its signal is ``signals[k]``
    on the first 10 steps and 100 after them (so only the early mean is read); optional episode lengths."""
    num = len(rates) * per_task
    task = torch.arange(len(rates)).repeat_interleave(per_task)
    label = torch.cat([(torch.arange(per_task) < round(r * per_task)).float() for r in rates])
    signal = torch.full((num, steps, 3), 100.0)
    signal[:, :10] = torch.tensor(signals, dtype=torch.float32)[task][:, None, None]
    mask = torch.ones(num, steps, dtype=torch.bool)
    if lengths is not None:
        mask = torch.arange(steps).expand(num, steps) < torch.as_tensor(lengths)[:, None]
    return TensorDict({"token_entropy": signal, "success": label[:, None].expand(num, steps).clone(),
                       "task_id": task[:, None].expand(num, steps).clone(), "mask": mask}, [num, steps])


def test_early_signal_mean_reads_only_the_early_real_steps():
    td = _episodes([0.5], [2.0], per_task=4, lengths=[1, 3, 12, 12])
    td["token_entropy"][0, 1:] = -50.0  # padding of the 1-step episode: never read
    np.testing.assert_allclose(early_signal_mean(td, "token_entropy", 10), [2.0] * 4)
    td["token_entropy"][2, 0] = 12.0  # one step of ten, mean over the 3 entries
    assert early_signal_mean(td, "token_entropy", 10)[2] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="steps=0"):
        early_signal_mean(td, "token_entropy", 0)


def test_seen_tasks_get_their_rate_and_a_linear_unseen_rate_is_found_exactly():
    rates, signals = [0.2, 0.35, 0.5, 0.65, 0.8], [1.0, 2.0, 3.0, 4.0, 5.0]  # rate = 0.05 + 0.15 * signal
    td = _episodes(rates, signals)
    train = td[td["task_id"][:, 0] < 3]
    prob = fit_task_rate_reference("token_entropy", train)(td)
    assert prob.shape == tuple(td.batch_size)
    assert (prob == prob[:, :1]).all()  # held over the episode
    np.testing.assert_allclose(prob[::20, 0], rates, atol=1e-9)
    # a seen task's value is its training rate exactly, so its skill over that rate is 0
    seen = td["task_id"][:, 0] < 3
    skill = brier_skill_over_task_rate(prob[seen.numpy()], td["mask"][seen], td["success"][seen, 0],
                                       td["task_id"][seen, 0], base_rate={0: 0.2, 1: 0.35, 2: 0.5})
    assert skill.skill == pytest.approx(0.0, abs=1e-12)


def test_the_level_only_skill_is_minus_the_squared_level_error_over_the_base():
    # tasks 0-2 on the line rate = signal / 10; task 3 (signal 2, rate 0.2 on the line) has rate 0.5
    td = _episodes([0.1, 0.3, 0.5, 0.5], [1.0, 3.0, 5.0, 2.0], per_task=20)
    train = td[td["task_id"][:, 0] < 3]
    prob = fit_task_rate_reference("token_entropy", train)(td)
    unseen = (td["task_id"][:, 0] == 3).numpy()
    assert prob[unseen][0, 0] == pytest.approx(0.2)
    skill = brier_skill_over_task_rate(prob[unseen], td["mask"][unseen], td["success"][unseen, 0],
                                       td["task_id"][unseen, 0])
    assert skill.oracle_tasks == [3]
    assert skill.skill == pytest.approx(-(0.2 - 0.5) ** 2 / (0.5 * 0.5))


def test_the_guess_is_clipped_to_a_probability():
    td = _episodes([0.1, 0.5, 0.9, 0.5], [1.0, 2.0, 3.0, 9.0])  # the line at 9 is 3.3
    prob = fit_task_rate_reference("token_entropy", td[td["task_id"][:, 0] < 3])(td)
    assert prob[60, 0] == 1.0


def test_one_training_task_or_one_signal_gives_a_flat_line_at_the_training_rate():
    td = _episodes([0.3, 0.8], [1.0, 2.0])
    prob = fit_task_rate_reference("token_entropy", td[:20])(td)  # one training task: no slope
    np.testing.assert_allclose(prob[::20, 0], [0.3, 0.3])
    td = _episodes([0.2, 0.6, 0.9], [1.0, 1.0, 5.0])  # two training tasks at one signal
    prob = fit_task_rate_reference("token_entropy", td[:40])(td)
    np.testing.assert_allclose(prob[::20, 0], [0.2, 0.6, 0.4])


def test_another_suites_task_gets_the_line_even_where_its_id_is_a_training_tasks():
    rates, signals = [0.2, 0.35, 0.5], [1.0, 2.0, 3.0]  # rate = 0.05 + 0.15 * signal
    predict = fit_task_rate_reference("token_entropy", _episodes(rates, signals))
    other = _episodes([0.5], [5.0])  # task id 0 again, but another suite's task: the line gives 0.8
    assert predict(other)[0, 0] == pytest.approx(0.2)   # read as this suite's task 0
    np.testing.assert_allclose(predict(other, other_suite=True), 0.8, atol=1e-9)


def test_the_first_step_reference_cross_validates_another_suites_tasks():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(60, 4, 2, generator=gen)
    def suite(sign):  # one task (id 0) whose outcome is the sign of step 0's first entry, times sign
        y = ((sign * x[:, 0, 0]) > 0).float()
        return TensorDict({"features": x, "success": y[:, None].expand(60, 4),
                           "task_id": torch.zeros(60, 4, dtype=torch.int64)}, [60, 4]), y.numpy()
    (train, _), (other, y_other) = suite(1.0), suite(-1.0)
    predict = fit_first_step_reference("logistic", "features", train, seed=3)
    assert ((predict(other)[:, 0] > 0.5) == y_other).mean() < 0.1   # this suite's classifier, read backwards
    prob = predict(other, other_suite=True)
    assert (prob == prob[:, :1]).all()
    expected = cross_val_predict(make_classifier("logistic", 3), x[:, 0].double().numpy(), y_other.astype(int),
                                 cv=StratifiedKFold(n_splits=5, shuffle=True, random_state=3), method="predict_proba")
    np.testing.assert_allclose(prob[:, 0], expected[:, 1], atol=1e-12)
    assert ((prob[:, 0] > 0.5) == y_other).mean() > 0.9


def _one_task(x, y, task=0):
    """Episodes ``x`` with outcomes ``y``, of task ``task`` (one id, or one per episode)."""
    n, steps = x.shape[:2]
    task_id = torch.as_tensor(task, dtype=torch.int64).expand(n)
    return TensorDict({"features": x, "success": torch.as_tensor(y, dtype=torch.float32)[:, None].expand(n, steps),
                       "task_id": task_id[:, None].expand(n, steps).clone()}, [n, steps])


# a training set of another task (id 1): task 0 has no training episodes, so it is cross-validated
_OTHER = _one_task(torch.randn(6, 2, 2, generator=torch.Generator().manual_seed(9)), np.array([0, 1] * 3), task=1)


def test_unstratified_folds_are_sklearns_kfold_on_the_task_episodes():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(40, 3, 2, generator=gen)
    y = (x[:, 0, 0] + 0.5 * torch.randn(40, generator=gen) > 0).numpy().astype(int)
    data = _one_task(x, y)
    other = _one_task(torch.randn(6, 3, 2, generator=gen), np.array([0, 1] * 3), task=1)
    predict = fit_first_step_reference("logistic", "features", other, seed=4, folds="unstratified")
    prob = predict(data)
    expected = cross_val_predict(make_classifier("logistic", 4), x[:, 0].double().numpy(), y,
                                 cv=KFold(n_splits=5, shuffle=True, random_state=4), method="predict_proba")
    np.testing.assert_allclose(prob[:, 0], expected[:, 1], atol=1e-12)


def test_unstratified_folds_never_read_the_held_out_labels_and_do_not_flatter_the_brier():
    # 5 episodes, one constant input: k = 5 unstratified folds leave one episode out, and the logistic
    # reference then predicts the rate of the other 4 outcomes, so its Brier is exactly
    # (n / (n - 1))^2 p (1 - p) > p (1 - p), the task's own rate's; stratified folds pick each fit
    # part's rate from the held-out labels and come in under the leave-one-out value
    y = np.array([1, 0, 1, 1, 0])
    data = _one_task(torch.zeros(5, 2, 2), y)
    prob = {folds: fit_first_step_reference("logistic", "features", _OTHER, seed=0, folds=folds)(data)[:, 0]
            for folds in ("stratified", "unstratified")}
    leave_one_out = (y.sum() - y) / (len(y) - 1)
    np.testing.assert_allclose(prob["unstratified"], leave_one_out, atol=1e-4)
    brier = {folds: float(np.mean((p - y) ** 2)) for folds, p in prob.items()}
    rate = y.mean()
    assert brier["unstratified"] == pytest.approx((5 / 4) ** 2 * rate * (1 - rate), abs=1e-4)
    assert brier["stratified"] < brier["unstratified"] - 0.05

    # a forest on informative inputs: flipping one episode's own label never moves its prediction
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(30, 2, 3, generator=gen)
    y = (x[:, 0, 0] > 0).numpy().astype(int)
    for i in (0, 7, 29):
        flipped = y.copy()
        flipped[i] = 1 - flipped[i]
        before, after = (fit_first_step_reference("forest", "features", _one_task(x[:6], y[:6], task=1), seed=5,
                                                  folds="unstratified")(_one_task(x, labels))[:, 0]
                         for labels in (y, flipped))
        assert before[i] == after[i]
        assert not np.array_equal(before, after)  # the flip reaches the other folds' fits


def test_the_first_step_reference_refuses_unknown_folds():
    with pytest.raises(ValueError, match="evaluation.reference_folds='leave_one_out'"):
        fit_first_step_reference("logistic", "features", _OTHER, seed=0, folds="leave_one_out")


def _tasks(x, rule_sign, tasks):
    """Episodes of ``tasks`` (ids), task ``k``'s outcome the sign of ``rule_sign[k] * x[:, 0, 0]``."""
    task = torch.as_tensor(tasks)
    y = ((torch.as_tensor(rule_sign, dtype=torch.float32)[task] * x[:, 0, 0]) > 0).numpy().astype(int)
    return _one_task(x, y, task), y


def test_the_pooled_reference_is_one_sklearn_classifier_across_the_training_tasks():
    gen = torch.Generator().manual_seed(6)
    train, y = _tasks(torch.randn(90, 3, 2, generator=gen), [1, 1, 1, 1], torch.arange(90) % 3)
    evaluated, _ = _tasks(torch.randn(30, 3, 2, generator=gen), [1, 1, 1, 1], torch.full((30,), 3))
    prob = fit_pooled_first_step_reference("forest", "features", train, seed=7)(evaluated)
    assert prob.shape == (30, 3) and (prob == prob[:, :1]).all()
    expected = make_classifier("forest", 7).fit(train["features"][:, 0].double().numpy(), y)
    np.testing.assert_array_equal(prob[:, 0], expected.predict_proba(evaluated["features"][:, 0].double().numpy())[:, 1])
    # one outcome in training: its rate, as the per-task reference
    only_successes = train[torch.as_tensor(y == 1)]
    np.testing.assert_array_equal(fit_pooled_first_step_reference("logistic", "features", only_successes, seed=0)(evaluated), 1.0)


def test_the_pooled_reference_carries_over_a_shared_rule_but_not_each_tasks_own():
    gen = torch.Generator().manual_seed(8)
    x_train, x_new = torch.randn(120, 2, 2, generator=gen), torch.randn(50, 2, 2, generator=gen)
    new_task = torch.full((50,), 4)
    # every task fails on the same side: the pooled classifier ranks a new task's episodes as the truth does
    shared, _ = _tasks(x_train, [1, 1, 1, 1, 1], torch.arange(120) % 4)
    new, y_new = _tasks(x_new, [1, 1, 1, 1, 1], new_task)
    pooled = fit_pooled_first_step_reference("logistic", "features", shared, seed=0)
    assert roc_auc_score(y_new, pooled(new)[:, 0]) > 0.95
    # half the tasks fail on one side, half on the other: nothing carries over, while the new task's
    # own labels (the per-task reference cross-validates on them) still hold the rule
    own, _ = _tasks(x_train, [1, -1, 1, -1, 1], torch.arange(120) % 4)
    pooled = fit_pooled_first_step_reference("forest", "features", own, seed=0)
    assert 0.3 < roc_auc_score(y_new, pooled(new)[:, 0]) < 0.7
    per_task = fit_first_step_reference("logistic", "features", own, seed=0)
    assert roc_auc_score(y_new, per_task(new)[:, 0]) > 0.95
    # and it never reads an evaluated label: the new task's outcomes flipped, the same predictions
    flipped = new.clone()
    flipped["success"] = 1.0 - flipped["success"]
    np.testing.assert_array_equal(pooled(flipped), pooled(new))
    np.testing.assert_array_equal(pooled(new, other_suite=True), pooled(new))
