"""`make bench` runs every benchmark: bench/run_all.py names each bench/bench_*.py, and each one's options parse."""

from __future__ import annotations

import runpy
import subprocess
import sys

import pytest

from test_api_support import REPO

sys.path.insert(0, str(REPO / "bench"))
import run_all  # noqa: E402


def test_every_benchmark_is_run_by_make_bench():
    on_disk = sorted(p.stem.removeprefix("bench_") for p in (REPO / "bench").glob("bench_*.py"))
    assert sorted(run_all.BENCHMARKS) == on_disk
    assert "bench/run_all.py" in (REPO / "Makefile").read_text(encoding="utf-8")


def test_each_benchmark_accepts_the_options_make_bench_gives(monkeypatch, capsys):
    # argparse's --help exits before anything is measured; an option run_all passes that a benchmark lacks fails.
    monkeypatch.syspath_prepend(str(REPO / "bench"))
    for command in run_all.commands(list(run_all.BENCHMARKS)):
        script, *args = command[1:]
        monkeypatch.setattr(sys, "argv", [script, "--help"])
        with pytest.raises(SystemExit) as exited:
            runpy.run_path(str(REPO / script), run_name="__main__")
        assert exited.value.code == 0, script
        usage = capsys.readouterr().out
        for option in (a for a in args if a.startswith("--")):
            assert option in usage, f"{script} has no option {option}"


def test_list_prints_the_commands_and_runs_nothing():
    done = subprocess.run([sys.executable, "bench/run_all.py", "--list", "--only", "focus", "afva"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["bench/bench_focus.py --write", "bench/bench_afva.py accuracy",
                                        "bench/bench_afva.py realtex", "bench/bench_afva.py lightfield",
                                        "bench/bench_afva.py repeat", "bench/bench_afva.py cost",
                                        "bench/bench_afva.py --write"]
