"""Task suites of the MetaWorld benchmark.

``mt10`` is MetaWorld's MT10 (the LIBERO-10 stand-in, the default); ``mt5x`` holds five
other MetaWorld v3 tasks with scripted experts, for cross-suite generalisation.
"""
from __future__ import annotations

__all__ = ["SUITES", "suite_tasks", "task_index"]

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
}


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
