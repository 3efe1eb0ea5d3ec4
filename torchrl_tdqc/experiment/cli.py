"""The trainers' command-line entry: hydra's ``main`` with expected errors as one message.

A user who mistypes a key, points at a folder that is not a dataset or asks for an infeasible
protocol should read what is wrong, not a traceback. :func:`hydra_cli` wraps a task function like
``hydra.main`` does and turns the errors that mean "your input is wrong" into one message on
standard error and exit status 2 (the shell's convention for a usage error). Any other exception
is a bug and keeps its traceback; ``HYDRA_FULL_ERROR=1`` shows the traceback of every error.
"""
from __future__ import annotations

import errno
import functools
import os
import sys
from pathlib import Path
from typing import Any, Callable

import hydra
from hydra.errors import HydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

USAGE_ERROR = 2

# The input's own fault: what the project's checks raise (ValueError, TypeError; StorageError is a
# ValueError), hydra's composition errors (unknown group, option or key) and files that are missing,
# already there, unreadable or on a full disk.
_EXPECTED = (ValueError, TypeError, HydraException, OmegaConfBaseException, FileNotFoundError, FileExistsError,
             NotADirectoryError, IsADirectoryError, PermissionError)
_EXPECTED_ERRNO = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def is_expected_error(error: BaseException) -> bool:
    """Whether ``error`` says the user's input or machine is wrong (bad config, data or request, full disk)."""
    if isinstance(error, _EXPECTED):
        return True
    return isinstance(error, OSError) and error.errno in _EXPECTED_ERRNO


def error_message(error: BaseException) -> str:
    """The message of ``error``; for hydra's composition errors also of the omegaconf error they wrap
    (which names the key). The project's own errors say everything in their first line."""
    parts = [str(error).strip() or type(error).__name__]
    while isinstance(error, HydraException) and error.__cause__ is not None:
        error = error.__cause__
        text = str(error).strip()
        if text and text not in parts:
            parts.append(text)
    return "\n".join(parts)


def _exit_if_expected(error: BaseException) -> None:
    """Prints ``error`` as one message and exits 2 if it is the input's fault; returns otherwise."""
    if not is_expected_error(error):
        return
    print(f"{Path(sys.argv[0]).name}: error: {error_message(error)}\n"
          f"(set HYDRA_FULL_ERROR=1 to see the traceback)", file=sys.stderr, flush=True)
    sys.exit(USAGE_ERROR)


def hydra_cli(*, config_name: str, config_path: str = "config") -> Callable[[Callable[[DictConfig], Any]],
                                                                          Callable[[], None]]:
    """``hydra.main(version_base=None, ...)`` whose expected errors print one message and exit 2.

    Args:
        config_name: the primary config, as for ``hydra.main``.
        config_path: its folder, relative to the script (``trainers/config``).

    Returns:
        a decorator: the decorated task function becomes the script's ``main()``.

    Examples:
        >>> from torchrl_tdqc.experiment.cli import hydra_cli
        >>> @hydra_cli(config_name="offline_calibrate")
        ... def main(cfg):
        ...     print(cfg.seeds)
    """
    def decorate(task: Callable[[DictConfig], Any]) -> Callable[[], None]:
        show_traceback = False

        @functools.wraps(task)  # hydra finds the script's config folder through __wrapped__
        def job(cfg: DictConfig) -> Any:
            try:
                return task(cfg)
            except Exception as error:  # sorted into expected (exit 2) and bugs (re-raised)
                if not show_traceback:
                    _exit_if_expected(error)
                raise

        hydra_main = hydra.main(version_base=None, config_path=config_path, config_name=config_name)(job)

        @functools.wraps(task)
        def main() -> None:
            nonlocal show_traceback
            previous = os.environ.get("HYDRA_FULL_ERROR")
            show_traceback = previous == "1"
            # hydra prints composition errors (an unknown key, group or option) itself and exits 1; under
            # HYDRA_FULL_ERROR it re-raises them, so they end like the job's own errors. The user's setting
            # is put back afterwards.
            os.environ["HYDRA_FULL_ERROR"] = "1"
            try:
                hydra_main()
            except Exception as error:
                if not show_traceback:
                    _exit_if_expected(error)
                raise
            finally:
                if previous is None:
                    os.environ.pop("HYDRA_FULL_ERROR", None)
                else:
                    os.environ["HYDRA_FULL_ERROR"] = previous

        return main

    return decorate
