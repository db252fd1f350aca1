"""`steinswarm perception` end to end: a tiny sweep, its files, resuming, and bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--nodes", "4", "--clutter", "2", "--runs", "1", "--particles", "10", "--particle-sweep", "6",
    "--svbp-iterations", "8", "--pbp-iterations", "4", "--gibbs-chains", "100", "--gibbs-sweeps", "20",
]  # fmt: skip


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", "steinswarm", "perception", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
        check=False,
    )


def test_tiny_sweep_writes_results_summary_and_figures_then_resumes(tmp_path):
    """A tiny run writes one JSONL record per task, the JSON summary, the table and four figures; a rerun resumes."""
    out = tmp_path / "out"
    summary = tmp_path / "summary.json"
    first = run_cli(*TINY, "--out", str(out), "--json", str(summary))
    assert first.returncode == 0, first.stderr
    records = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    # 3 methods x (clutter 2 at 10 particles, then clutter 0 and 2 at 6 particles)
    assert len(records) == 9
    assert {r["method"] for r in records} == {"svbp", "svbp-uniform", "pbp"}
    for r in records:
        assert len(r["errors"]) == 4 and len(r["mmd2_nodes"]) == 4
        assert all(0 <= e < 12 for e in r["errors"])
    results = json.loads(summary.read_text())["results"]
    assert {(s["method"], s["clutter"], s["particles"]) for s in results} == {
        (m, c, n) for m in ("svbp", "svbp-uniform", "pbp") for c, n in ((2, 10), (0, 6), (2, 6))
    }
    for s in results:
        assert s["runs"] == 1 and s["error"] >= 0 and "mmd2" in s
    names = {p.name for p in (out / "figures").iterdir()}
    assert names == {"error_vs_clutter.png", "mmd_vs_clutter.png", "error_vs_particles.png", "qualitative.png"}
    assert "| clutter |" in (out / "summary.md").read_text()
    assert "ground truth clutter=2 run=0" in first.stderr

    # An interrupted write leaves a torn last line: the rerun ignores it, runs nothing new, gives the same table.
    with (out / "runs.jsonl").open("a") as fh:
        fh.write('{"key": "torn')
    again = run_cli(*TINY, "--out", str(out), "--no-figures", "--quiet")
    assert again.returncode == 0, again.stderr
    assert "9 already in" in again.stderr and "0 to run" in again.stderr
    assert again.stdout == first.stdout
    assert (out / "runs.jsonl").read_text().endswith("}\n")  # the torn tail was cut before appending


def test_unknown_method_is_a_clear_error(tmp_path, capsys):
    """An unknown method exits with status 2 and names the known ones."""
    from steinswarm.cli import main

    assert main(["perception", "--methods", "svbp,gabp", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "gabp" in err and "svbp-uniform" in err


def test_help_explains_the_experiment(capsys):
    """--help describes the experiment and the quick command."""
    import pytest

    from steinswarm.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["perception", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "Gibbs" in out and "--runs 2 --clutter 4" in out


def test_shape_option_runs_fixed_topologies_and_names_bad_ones(tmp_path, capsys):
    """--shape loop runs loop instances (the record's instance is the generator's loop); a spider with too few
    nodes exits with status 2 and says what it needs."""
    from experiments.perception.problem import ProblemSettings, generate
    from experiments.perception.sweep import instance_seed
    from steinswarm.cli import main

    args = [*TINY, "--methods", "svbp", "--particle-sweep", "", "--no-figures", "--quiet"]
    assert main(["perception", *args, "--shape", "loop", "--out", str(tmp_path / "loop")]) == 0
    (record,) = [json.loads(line) for line in (tmp_path / "loop" / "runs.jsonl").read_text().splitlines()]
    assert (
        record["instance_key"] == generate(ProblemSettings(nodes=4, clutter=2, shape="loop"), instance_seed(0, 0)).key()
    )
    assert json.loads((tmp_path / "loop" / "summary.json").read_text())["config"]["shape"] == "loop"
    capsys.readouterr()
    assert main(["perception", *args, "--shape", "spider", "--nodes", "3", "--out", str(tmp_path / "bad")]) == 2
    assert "a spider needs nodes >= 4, got 3" in capsys.readouterr().err
