"""examples/python/evaluate.py prints the table raptr-infer eval prints for the same scenes."""

from __future__ import annotations

import subprocess
import sys

from conftest import ROOT, cli


def test_the_worked_script_prints_the_cli_table(tmp_path):
    script = ROOT / "examples/python/evaluate.py"
    run = subprocess.run(
        [sys.executable, str(script), "--scenes", "6", "--seed", "7",
         "--plot", str(tmp_path / "per-joint.png")],
        capture_output=True, text=True, check=True, cwd=tmp_path,
    )
    table = "".join(line + "\n" for line in run.stdout.splitlines() if line.startswith("|") or not line)
    cli("synth", "-n", "6", "--seed", "7", "-o", tmp_path / "scenes")
    want = cli("eval", tmp_path / "scenes", "-q").stdout
    assert table.strip() == want.strip()
