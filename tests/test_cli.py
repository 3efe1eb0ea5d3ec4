"""The trainers' entry (``hydra_cli``): an expected error is one message and exit 2, a bug keeps its traceback."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchrl_tdqc.experiment.cli import error_message, is_expected_error

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import errno, sys
    from torchrl_tdqc.experiment.cli import hydra_cli

    @hydra_cli(config_name="job")
    def main(cfg):
        if cfg.fail == "value":
            raise ValueError(f"fail={cfg.fail!r}: the value names what is wrong")
        if cfg.fail == "disk":
            raise OSError(errno.ENOSPC, "No space left on device", "/data/out")
        if cfg.fail == "bug":
            raise RuntimeError("an internal bug")
        print("ran with", cfg.fail)

    if __name__ == "__main__":
        main()
""")


def _run(args, *, cwd, env_extra=None, script="job.py"):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HYDRA_FULL_ERROR", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, script, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


@pytest.fixture()
def job_dir(tmp_path):
    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "job.yaml").write_text("fail: none\nhydra:\n  run:\n    dir: run\n")
    (tmp_path / "job.py").write_text(SCRIPT)
    return tmp_path


def test_a_valid_run_exits_zero(job_dir):
    result = _run([], cwd=job_dir)
    assert result.returncode == 0, result.stderr
    assert "ran with none" in result.stdout


@pytest.mark.parametrize("fail, says", [("value", "fail='value': the value names what is wrong"),
                                        ("disk", "No space left on device: '/data/out'")])
def test_an_expected_error_is_one_message_and_exit_2(job_dir, fail, says):
    result = _run([f"fail={fail}"], cwd=job_dir)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "job.py: error: " in result.stderr and says in result.stderr
    assert "HYDRA_FULL_ERROR=1" in result.stderr
    assert "Error executing job" not in result.stderr  # hydra's own line would come first


def test_a_config_composition_error_is_one_message_and_exit_2(job_dir):
    result = _run(["fial=value"], cwd=job_dir)  # a key the config does not have
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "fial" in result.stderr


def test_a_bug_keeps_its_traceback(job_dir):
    result = _run(["fail=bug"], cwd=job_dir)
    assert result.returncode == 1
    assert "Traceback" in result.stderr and "RuntimeError: an internal bug" in result.stderr


def test_hydra_full_error_shows_the_traceback_of_an_expected_error(job_dir):
    result = _run(["fail=value"], cwd=job_dir, env_extra={"HYDRA_FULL_ERROR": "1"})
    assert result.returncode == 1
    assert "Traceback" in result.stderr and "ValueError: fail='value'" in result.stderr


def test_a_trainer_names_the_bad_setting_without_a_traceback(tmp_path):
    result = _run(["seeds.tuning=[3]", "seeds.eval=[3]", f"run_dir={tmp_path}/run"], cwd=tmp_path,
                  script=str(ROOT / "trainers" / "offline_calibrate.py"),
                  env_extra={"TORCHRL_TDQC_HOME": str(tmp_path / "cache")})
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "offline_calibrate.py: error: seeds [3] are both tuning and evaluation seeds" in result.stderr
    assert not (tmp_path / "cache").exists()  # refused before any work


def test_expected_errors_are_sorted_by_kind_not_by_message():
    assert is_expected_error(ValueError("x")) and is_expected_error(FileNotFoundError("x"))
    assert is_expected_error(OSError(errno.ENOSPC, "No space left on device"))
    assert not is_expected_error(OSError(errno.EIO, "Input/output error"))
    assert not is_expected_error(RuntimeError("x")) and not is_expected_error(KeyError("x"))
    from hydra.errors import ConfigCompositionException

    def raised(error, cause):
        try:
            raise error from cause
        except Exception as caught:  # noqa: BLE001
            return caught

    wrapped = raised(ConfigCompositionException("Could not override 'train.epochz'"), KeyError("epochz"))
    assert error_message(wrapped) == "Could not override 'train.epochz'\n'epochz'"
    # the project's own errors are whole: the OSError a full disk raised is not repeated under them
    full = raised(OSError(errno.ENOSPC, "no space left on device writing /d (No space left on device)"),
                  OSError(errno.ENOSPC, "No space left on device"))
    assert error_message(full) == "[Errno 28] no space left on device writing /d (No space left on device)"
