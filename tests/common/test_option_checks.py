"""Options and config values that used to be accepted silently, or failed with a traceback or a line that
names nothing (issue 24, items 7 and 8): each is refused in one line naming the option or key."""

from __future__ import annotations

from pathlib import Path

import pytest

from attnimp_sumo.cli import main
from attnimp_sumo.common.config import CounterfactualConfig, SamplingConfig, read_toml

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"


def _one_line(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("kw, key", [
    ({"min_ego_separation": float("nan")}, "sampling.min_ego_separation"),
    ({"warmup": float("inf")}, "sampling.warmup"),
    ({"spacing": float("nan")}, "sampling.spacing"),
    ({"spacing": "abc"}, "sampling.spacing"),
])
def test_sampling_values_not_finite_or_of_another_type_are_refused(kw, key):
    with pytest.raises(ValueError, match=f"{key}: expected a"):
        SamplingConfig(**kw)


@pytest.mark.parametrize("kw, key", [
    ({"branch_timeout": float("inf")}, "branch_timeout"),
    ({"branch_timeout": float("nan")}, "branch_timeout"),
    ({"prune_validate": 0.5}, "prune_validate"),
])
def test_counterfactual_values_that_would_fail_every_scene_or_do_nothing_are_refused(kw, key):
    with pytest.raises(ValueError, match=f"counterfactual.{key}"):
        CounterfactualConfig(**kw)


def test_a_deeply_nested_or_non_utf8_toml_is_one_line(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError, match="nested too deeply"):
        read_toml(p)
    q = tmp_path / "latin.toml"
    q.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ValueError, match="not UTF-8"):
        read_toml(q)


def test_counterfactual_end_nan_and_cosim_options_are_refused_in_one_line(tmp_path, capsys):
    err = _one_line(capsys, ["counterfactual", str(TINY / "cross"), "--scenes", "1", "--end", "nan", "--out",
                             str(tmp_path / "cf"), "--no-progress"])
    assert "--end" in err
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    base = ["cosim", str(TINY / "cross"), "--checkpoint", str(junk), "--out", str(tmp_path / "co"), "--no-progress"]
    assert "--end 5" in _one_line(capsys, [*base, "--end", "5"])  # before the warm-up (60 s): no branch point
    assert "not a torch checkpoint" in _one_line(capsys, base)
    assert "sampling.spacing" in _one_line(capsys, [*base, "--every", "inf"])
    assert "sampling.spacing" in _one_line(capsys, [*base, "--every", "nan"])
    assert not (tmp_path / "co").exists() and not (tmp_path / "cf").exists()


def test_progress_bars_update_every_few_seconds_when_stderr_is_a_log_file(tmp_path):
    import os
    import subprocess
    import sys

    probe = ("from attnimp_sumo.cli import progress_for_logs; progress_for_logs(); "
             "from tqdm import tqdm; print(tqdm(total=1, disable=False).mininterval)")
    env = {k: v for k, v in os.environ.items() if k != "TQDM_MININTERVAL"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    with (tmp_path / "log").open("w") as log:
        out = subprocess.run([sys.executable, "-c", probe], stdout=subprocess.PIPE, stderr=log, text=True, env=env,
                             check=True)
    assert float(out.stdout.strip()) >= 5.0  # a log file: one update every few seconds, not every 0.1 s
