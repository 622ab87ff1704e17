"""Nothing a user puts into an output folder is lost (issue 24, item 1): ``simulate`` keeps files that
land in its --out while it runs and holds the folder with a lock (a second run on it is refused), and
``report --out`` over an earlier report refuses, rather than deletes, files a user added to figures/ or
tables/. Also: simulate's files follow the umask, a finished run is named as such, a dangling symlink
as --out is refused before any work (items 8, 9)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from attnimp_sumo.cli import main
from attnimp_sumo.common import files
from attnimp_sumo.sim import recorder
from sumo_scenarios import files as bottom_files

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"


def _simulate(capsys, out: Path, *extra: str) -> tuple[int, str]:
    code = main(["simulate", str(TINY / "straight"), "--seed", "1", "--end", "8", "--out", str(out), "--quiet", *extra])
    return code, capsys.readouterr().err.strip()


@pytest.mark.parametrize("existing", [False, True], ids=["new-out", "empty-out"])
def test_simulate_keeps_files_a_user_puts_into_its_out_while_it_runs(tmp_path, capsys, monkeypatch, existing):
    out = tmp_path / "run"
    if existing:
        out.mkdir()
    real = recorder.record

    def record_and_meddle(*a, **kw):
        res = real(*a, **kw)
        (out / "mydata").mkdir()
        (out / "mydata" / "notes.txt").write_text("mine")
        (out / "thesis.tex").write_text("mine too")
        return res

    monkeypatch.setattr(recorder, "record", record_and_meddle)
    code, err = _simulate(capsys, out)
    assert code == 0, err
    assert (out / "mydata" / "notes.txt").read_text() == "mine" and (out / "thesis.tex").read_text() == "mine too"
    assert (out / "run.toml").is_file() and (out / "vehicles.parquet").is_file()
    assert not [q for q in out.iterdir() if q.name.startswith(".")], "a lock or a temporary left behind"


def test_a_second_simulate_on_a_live_out_is_refused_and_the_first_run_is_kept(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    real = recorder.record
    second: list[tuple[int, str]] = []

    def record_then_start_another(*a, **kw):
        res = real(*a, **kw)
        if not second:
            second.append((-1, ""))
            second[0] = (main(["simulate", str(TINY / "straight"), "--seed", "2", "--end", "8", "--out", str(out),
                               "--quiet"]), "")
        return res

    monkeypatch.setattr(recorder, "record", record_then_start_another)
    code, err = _simulate(capsys, out)
    assert code == 0, err
    assert second[0][0] == 2
    assert "in use by a live run" in err and str(os.getpid()) in err, err
    import tomllib

    assert tomllib.loads((out / "run.toml").read_text())["seed"] == 1  # the first run's output, whole


def test_simulate_files_follow_the_umask_and_a_finished_run_is_named_as_such(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(bottom_files, "_UMASK", 0o077)  # where umask_mode reads it (the bottom layer)
    out = tmp_path / "run"
    code, err = _simulate(capsys, out)
    assert code == 0, err
    modes = {q.name: stat.S_IMODE(q.stat().st_mode) for q in out.iterdir()}
    assert set(modes.values()) == {0o600}, modes
    code, err = _simulate(capsys, out)
    assert code == 2 and "already holds a complete run" in err and len(err.splitlines()) == 1, err


def test_a_dangling_symlink_as_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    out.symlink_to(tmp_path / "nowhere")
    monkeypatch.setattr(recorder, "record", lambda *a, **kw: pytest.fail("simulated into a dangling --out"))
    code, err = _simulate(capsys, out)
    assert code == 2 and "symbolic link" in err and len(err.splitlines()) == 1, err
    assert out.is_symlink() and sorted(q.name for q in tmp_path.iterdir()) == ["run"]


def test_publish_never_deletes_or_overwrites_what_is_in_out(tmp_path):
    out = tmp_path / "out"
    tmp = files.stage_for(out)  # beside: out does not exist yet
    (tmp / "a.txt").write_text("ours")
    out.mkdir()  # appeared during the stage, with a user's file
    (out / "user.txt").write_text("theirs")
    files.publish(tmp, out)
    assert (out / "user.txt").read_text() == "theirs" and (out / "a.txt").read_text() == "ours"
    tmp = files.stage_for(tmp_path / "out2")
    (tmp / "a.txt").write_text("ours")
    (tmp_path / "out2").mkdir()
    (tmp_path / "out2" / "a.txt").write_text("theirs")
    with pytest.raises(ValueError, match="appeared there") as e:
        files.publish(tmp, tmp_path / "out2")
    assert (tmp_path / "out2" / "a.txt").read_text() == "theirs"
    kept = Path(str(e.value).rsplit(" ", 1)[1])
    assert (kept / "a.txt").read_text() == "ours"


@pytest.mark.parametrize("where", ["figures", "tables"])
def test_report_over_an_earlier_report_refuses_files_a_user_added_to_its_folders(tmp_path, capsys, where):
    from analysis.synthetic import write_synthetic

    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=6, seed=4)
    out = tmp_path / "r"
    argv = ["report", "--scores", str(sp), "--counterfactuals", str(cd), "--out", str(out), "--bootstrap", "20"]
    assert main(argv) == 0
    assert main(argv) == 0  # an earlier report alone is replaced
    mine = out / where / "my_notes.csv"
    mine.write_text("mine")
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert f"{where}/my_notes.csv" in err and len(err.splitlines()) == 1, err
    assert mine.read_text() == "mine"
    # one added while the report is being built is not deleted either
    mine.unlink()
    import analysis.report as rep

    real = rep.render_markdown

    def render_and_meddle(*a, **kw):
        mine.write_text("mine")
        return real(*a, **kw)

    rep.render_markdown, restore = render_and_meddle, real
    try:
        assert main(argv) == 2
    finally:
        rep.render_markdown = restore
    assert mine.read_text() == "mine"
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".r.")]


def test_a_second_train_on_a_live_out_is_refused_naming_the_first(tmp_path, capsys, monkeypatch):
    from attnimp_sumo.model import train as trainmod
    from tests.model.test_train import write_synthetic_dataset

    ds = write_synthetic_dataset(tmp_path / "ds", {"train": 2, "val": 1})
    cfg = tmp_path / "t.toml"
    cfg.write_text("[model]\nhidden = 16\nactor_channels = [8, 16]\nmapnet_blocks = 1\nm2m_blocks = 1\nheads = 2\n"
                   "dilation_scales = [1, 2, 4]\n[train]\nepochs = 1\nbatch_size = 2\n")
    argv = ["train", "--dataset", str(ds), "--out", str(tmp_path / "tr"), "--config", str(cfg), "--quiet"]
    real, second = trainmod.fit, []

    def fit_and_start_another(*a, **kw):
        if not second:
            second.append(main(argv))
        return real(*a, **kw)

    monkeypatch.setattr(trainmod, "fit", fit_and_start_another)
    import attnimp_sumo.cli.train as cli_train  # noqa: F401 - it imports fit when it runs

    assert main(argv) == 0
    assert second == [2]
    err = capsys.readouterr().err
    assert "in use by a live run" in err and f"process {os.getpid()}" in err, err
    assert (tmp_path / "tr" / "best.pt").is_file() and not (tmp_path / "tr" / ".lock").exists()
