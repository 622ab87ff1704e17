"""`attnimp bench sim`: the recorder beside the sumo binary, and beside the binary writing the same FCD output
(what the recorder's own share of the cost is)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from attnimp_sumo.cli import main

CROSS = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny" / "cross"


def test_bench_sim_sets_the_recorder_beside_the_binary_writing_the_same_fcd(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", str(CROSS), "--end", "30", "--runs", "binary,binary-fcd,fcd"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0] for line in out.splitlines() if line[:1].isalpha()}
    assert {"binary", "binary-fcd", "fcd", "libsumo"} <= rows
    own = re.search(r"SUMO's own FCD writing: .* runs at ([0-9.]+)x the bare binary", out)
    rec = re.search(r"recorder fcd against the binary writing the same FCD: ([0-9.]+)x wall", out)
    assert own and rec, out
    assert float(own.group(1)) > 0 and float(rec.group(1)) > 0


def test_bench_sim_refuses_an_unknown_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", str(CROSS), "--runs", "binary,fcdd"]) == 2
    assert "unknown run(s) ['fcdd']" in capsys.readouterr().err
