"""scripts/side_venv.sh, the venv and logging helpers of the LeRobot check scripts, with a stub `pip`
(nothing installed, nothing downloaded)."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def bash(script: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "-c", f"set -euo pipefail; source {ROOT}/scripts/side_venv.sh; {script}"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )


def fake_venv(path: Path, pip_exit: int) -> None:
    (path / "bin").mkdir(parents=True)
    pip = path / "bin" / "pip"
    pip.write_text(f'#!/bin/sh\necho "pip $*"\nexit {pip_exit}\n')
    pip.chmod(0o755)


def test_stamp_round_trip(tmp_path):
    v = tmp_path / "v"
    v.mkdir()
    r = bash(
        f'venv_stale lab {v} "a==1 b==2" && echo stale; venv_stamp lab {v} "a==1 b==2"; '
        f'venv_stale lab {v} "a==1 b==2" || echo fresh; venv_stale lab {v} "a==1 b==3" && echo other',
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["stale", "fresh", "other"]
    assert (v / ".unilact-lab").read_text() == "a==1 b==2\n"  # the name the scripts' venvs already carry


def test_pip_failure_names_what_and_log(tmp_path):
    v = tmp_path / "v"
    fake_venv(v, pip_exit=3)
    r = bash(f'venv_pip lab {v} "installing the plugin" -e .; echo unreachable', tmp_path)
    assert r.returncode == 1
    assert "unreachable" not in r.stdout
    assert "pip install -q -e ." in r.stdout  # the log's tail is shown
    assert f"lab: installing the plugin failed (whole log: {v}/pip.log)" in r.stderr


def test_pip_success_appends_to_log(tmp_path):
    v = tmp_path / "v"
    fake_venv(v, pip_exit=0)
    r = bash(f"venv_pip lab {v} one x; venv_pip lab {v} two y", tmp_path)
    assert r.returncode == 0, r.stderr
    assert (v / "pip.log").read_text().splitlines() == ["pip install -q x", "pip install -q y"]


def test_run_logged(tmp_path):
    log = tmp_path / "a.log"
    ok = bash(f"run_logged lab {log} step sh -c 'echo fine'; echo after", tmp_path)
    assert ok.returncode == 0 and "after" in ok.stdout
    assert log.read_text() == "fine\n"
    bad = bash(f"run_logged lab {log} 'the step' sh -c 'echo broken; exit 2'; echo after", tmp_path)
    assert bad.returncode == 1 and "after" not in bad.stdout
    assert "broken" in bad.stdout
    assert f"lab: the step failed (whole log: {log})" in bad.stderr


def test_work_folder_given_is_kept_temp_is_removed(tmp_path):
    given = tmp_path / "given" / "deeper"
    r = bash(f"work_folder lab {given}; touch $work/x", tmp_path)
    assert r.returncode == 0 and (given / "x").exists()
    r = bash('work_folder lab ""; touch "$work/x"; echo "$work"', tmp_path)
    temp = Path(r.stdout.split()[-1])
    assert r.returncode == 0 and temp.name and not temp.exists()  # removed when the script ends
