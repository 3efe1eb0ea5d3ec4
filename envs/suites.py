"""Task suites of the MetaWorld benchmark.

``mt10`` is MetaWorld's MT10 (the LIBERO-10 stand-in, the default); ``mt5x`` holds five
other MetaWorld v3 tasks with scripted experts, for cross-suite generalisation; ``mt50`` is every
MetaWorld v3 task (MetaWorld's MT50, in its order), for transfer to tasks the predictor never saw.
:data:`ML45_TEST_TASKS` are MetaWorld's ML45 held-out tasks, a fixed unseen set of ``mt50``.
"""
from __future__ import annotations

__all__ = ["SUITES", "ML45_TEST_TASKS", "suite_tasks", "task_index"]

SUITES: dict[str, tuple[str, ...]] = {
    "mt10": (
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "door-open-v3",
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "peg-insert-side-v3",
        "window-open-v3",
        "window-close-v3",
    ),
    "mt5x": (
        "button-press-v3",
        "door-close-v3",
        "reach-wall-v3",
        "push-wall-v3",
        "faucet-open-v3",
    ),
    "mt50": (
        "assembly-v3",
        "basketball-v3",
        "bin-picking-v3",
        "box-close-v3",
        "button-press-topdown-v3",
        "button-press-topdown-wall-v3",
        "button-press-v3",
        "button-press-wall-v3",
        "coffee-button-v3",
        "coffee-pull-v3",
        "coffee-push-v3",
        "dial-turn-v3",
        "disassemble-v3",
        "door-close-v3",
        "door-lock-v3",
        "door-open-v3",
        "door-unlock-v3",
        "hand-insert-v3",
        "drawer-close-v3",
        "drawer-open-v3",
        "faucet-open-v3",
        "faucet-close-v3",
        "hammer-v3",
        "handle-press-side-v3",
        "handle-press-v3",
        "handle-pull-side-v3",
        "handle-pull-v3",
        "lever-pull-v3",
        "pick-place-wall-v3",
        "pick-out-of-hole-v3",
        "pick-place-v3",
        "plate-slide-v3",
        "plate-slide-side-v3",
        "plate-slide-back-v3",
        "plate-slide-back-side-v3",
        "peg-insert-side-v3",
        "peg-unplug-side-v3",
        "soccer-v3",
        "stick-push-v3",
        "stick-pull-v3",
        "push-v3",
        "push-wall-v3",
        "push-back-v3",
        "reach-v3",
        "reach-wall-v3",
        "shelf-place-v3",
        "sweep-into-v3",
        "sweep-v3",
        "window-open-v3",
        "window-close-v3",
    ),
}

#: MetaWorld's ML45 test tasks: held out from the 45 training tasks of its meta-learning benchmark.
ML45_TEST_TASKS: tuple[str, ...] = ("bin-picking-v3", "box-close-v3", "door-lock-v3", "door-unlock-v3", "hand-insert-v3")


def suite_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of ``suite``, in one-hot order.

    Examples:
        >>> suite_tasks("mt10")[:2]
        ('reach-v3', 'push-v3')
    """
    if suite not in SUITES:
        raise ValueError(f"suite_tasks: unknown suite {suite!r}; expected one of {sorted(SUITES)}")
    return SUITES[suite]


def task_index(suite: str, task: str) -> int:
    """The index of ``task`` in ``suite`` (its ``"task_id"``)."""
    tasks = suite_tasks(suite)
    if task not in tasks:
        raise ValueError(f"task_index: unknown task {task!r} for suite {suite!r}; expected one of {list(tasks)}")
    return tasks.index(task)
