"""What happens when things go wrong, tried as a new user would: every promise of docs/usage.md's "What
happens when things go wrong" section, run through the real command line on the tiny cross scenario.

- an OS error (a read-only folder) is one line naming the path and the OS's reason, exit 1, nothing written;
- an empty writable ``--out`` under a read-only parent works;
- outputs follow the user's umask; a rerun removes the temporary leftovers of a killed run;
- gzipped nets and routes are read by every stage, as SUMO reads them;
- an option error is one line naming the option; SUMO's refusal keeps SUMO's message;
- no command writes over one of its inputs; a damaged dataset index is one line naming what is missing;
- an empty result is an error (or a warning naming the option to change), never a silent success.

Root bypasses file permissions, so as root the read-only cases run the command without the capabilities
that do (``setpriv`` drops CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH), which is what a normal user sees.
"""

from __future__ import annotations

import gzip
import os
import resource
import shutil
import stat
import subprocess
import sys
from pathlib import Path
from time import monotonic as time_now
from time import sleep

import pandas as pd
import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[2]
CROSS = ROOT / "sumo_scenarios" / "tiny" / "cross"
PASUBIO_CFG = ROOT / "sumo_scenarios" / "data" / "bologna-pasubio" / "run.sumocfg"
ATTNIMP = [sys.executable, "-m", "attnimp_sumo"]
NO_DAC = ["setpriv", "--inh-caps=-dac_override,-dac_read_search", "--bounding-set=-dac_override,-dac_read_search"]


def attnimp(*args: str, cwd: Path, unprivileged: bool = False, umask: int | None = None,
            timeout: float = 300, max_file_bytes: int | None = None) -> subprocess.CompletedProcess:
    """Run the command; ``max_file_bytes``: every file it writes fails (EFBIG, as on a full disk) past this
    size (RLIMIT_FSIZE: Python ignores SIGXFSZ, so the write itself fails, in pyarrow and SUMO alike)."""
    cmd = [*ATTNIMP, *map(str, args)]
    if unprivileged and os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv: file permissions cannot be tested")
        cmd = NO_DAC + cmd

    def limits() -> None:
        if umask is not None:
            os.umask(umask)
        if max_file_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, resource.RLIM_INFINITY))

    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, preexec_fn=limits)


def error_lines(r: subprocess.CompletedProcess) -> list[str]:
    """stderr without progress bars and notes: what the user reads as the error."""
    return [ln for ln in r.stderr.replace("\r", "\n").splitlines()
            if ln.strip() and ("error" in ln or "Traceback" in ln)]


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A recorded run, its dataset, a small checkpoint, its scores and a one-scene counterfactual folder."""
    w = tmp_path_factory.mktemp("world")
    assert attnimp("simulate", CROSS, "--seed", "0", "--end", "95", "--out", "run", "--quiet", cwd=w,
                   umask=0o022).returncode == 0
    assert attnimp("dataset", "build", "run", "--out", "data", cwd=w, umask=0o022).returncode == 0
    code = ("from attnimp_sumo.common.config import ModelConfig; from attnimp_sumo.model.network import build_model; "
            "from attnimp_sumo.model.checkpoints import save_checkpoint; "
            "save_checkpoint('ck.pt', build_model(ModelConfig(hidden=16, actor_channels=(8, 16), num_modes=2), seed=0))")
    subprocess.run([sys.executable, "-c", code], cwd=w, check=True)
    assert attnimp("score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "scores.parquet", "--quiet",
                   cwd=w, umask=0o022).returncode == 0
    r = attnimp("counterfactual", "run", "--scenes", "1", "--out", "cf", "--no-progress", cwd=w, umask=0o022)
    assert r.returncode == 0, r.stderr
    return {"dir": w, "run": w / "run", "data": w / "data", "ck": w / "ck.pt", "scores": w / "scores.parquet",
            "cf": w / "cf"}


@pytest.fixture()
def read_only(world) -> Path:
    d = world["dir"] / "ro"
    d.mkdir(exist_ok=True)
    d.chmod(0o555)
    yield d
    d.chmod(0o755)


STAGES = {
    "scenarios generate": ["scenarios", "generate", "--family", "grid", "--seed", "1", "--out", "{ro}/x"],
    "scenarios import": ["scenarios", "import", str(PASUBIO_CFG), "--out", "{ro}/x", "--end", "60"],
    "simulate": ["simulate", str(CROSS), "--seed", "0", "--end", "95", "--out", "{ro}/x", "--quiet"],
    "dataset build": ["dataset", "build", "run", "--out", "{ro}/x"],
    "score": ["score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "{ro}/x.parquet", "--quiet"],
    "counterfactual": ["counterfactual", "run", "--scenes", "1", "--out", "{ro}/x", "--no-progress"],
    "report": ["report", "--scores", "scores.parquet", "--counterfactuals", "cf", "--out", "{ro}/x",
               "--bootstrap", "20"],
    "evaluate": ["evaluate", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "{ro}/x"],
    "demo": ["demo", "--smallest", "--out", "{ro}/x"],
}


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_a_read_only_folder_is_one_line_naming_it_and_nothing_is_written(world, read_only, stage) -> None:
    args = [a.replace("{ro}", str(read_only)) for a in STAGES[stage]]
    r = attnimp(*args, cwd=world["dir"], unprivileged=True)
    errs = error_lines(r)
    assert r.returncode == 1, r.stderr
    assert len(errs) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(read_only) in errs[0], errs[0]  # the read-only folder itself is named
    assert "Permission denied" in errs[0]
    assert list(read_only.iterdir()) == []


# the file size at which each command's writes fail: past its small files (config.toml, the lock), before
# its outputs (scenarios import: past SUMO's option template, which SUMO writes to a temporary folder)
DISK_FULL_AT = {"simulate": 20_000, "score": 2_000, "report": 2_000, "counterfactual": 2_000,
                "scenarios import": 1_000_000}


@pytest.mark.parametrize("stage", sorted(DISK_FULL_AT))
def test_a_full_disk_is_one_line_naming_the_output(world, tmp_path, stage) -> None:
    out = tmp_path / "full"
    args = [a.replace("{ro}/x", str(out)) for a in STAGES[stage]]
    r = attnimp(*args, cwd=world["dir"], max_file_bytes=DISK_FULL_AT[stage])
    errs = error_lines(r)
    assert r.returncode == 1, r.stderr
    assert len(errs) == 1 and "Traceback" not in r.stderr, r.stderr
    # the output, and the OS's reason (SUMO goes on when its FCD output cannot be written: no reason to pass on)
    reason = "is the disk full?" if stage == "simulate" else "File too large"
    assert str(out) in errs[0] and reason in errs[0], errs[0]
    assert str(PASUBIO_CFG.parent) not in errs[0], errs[0]  # not the input


@pytest.mark.parametrize("stage", ["simulate", "dataset build"])
def test_an_empty_writable_out_under_a_read_only_parent_is_built_in_place(world, read_only, stage) -> None:
    read_only.chmod(0o755)
    out = read_only / f"out-{stage.replace(' ', '-')}"
    out.mkdir()
    out.chmod(0o777)
    read_only.chmod(0o555)
    args = [a.replace("{ro}/x", str(out)) for a in STAGES[stage]]
    r = attnimp(*args, cwd=world["dir"], unprivileged=True)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert "config.toml" in names and not [n for n in names if n.endswith(".tmp")]
    read_only.chmod(0o755)
    shutil.rmtree(out)


def _modes(folder: Path) -> set[int]:
    return {stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*") if p.is_file()}


def test_outputs_follow_the_umask(world, tmp_path) -> None:
    # the fixture ran every stage under umask 022: every output file is 0644, whatever wrote it
    for key in ("run", "data", "cf"):
        assert _modes(world[key]) == {0o644}, key
    assert stat.S_IMODE(world["scores"].stat().st_mode) == 0o644
    assert stat.S_IMODE((world["dir"] / "scores.config.toml").stat().st_mode) == 0o644
    assert stat.S_IMODE(world["data"].stat().st_mode) == 0o755
    r = attnimp("dataset", "build", world["run"], "--out", "private", cwd=tmp_path, umask=0o077)
    assert r.returncode == 0, r.stderr
    assert _modes(tmp_path / "private") == {0o600}
    assert stat.S_IMODE((tmp_path / "private").stat().st_mode) == 0o700


def test_a_rerun_removes_the_leftovers_of_a_killed_run_and_keeps_a_live_ones(world, tmp_path) -> None:
    dead, live = dead_pid(), os.getpid()
    (tmp_path / f".data.{dead}.abc.tmp").mkdir()
    (tmp_path / f".data.{dead}.abc.tmp" / "shard-00000.npz").write_bytes(b"half")
    (tmp_path / f".data.{live}.def.tmp").mkdir()
    (tmp_path / f".s.parquet.{dead}.part.tmp").write_bytes(b"half")
    assert attnimp("dataset", "build", world["run"], "--out", "data", cwd=tmp_path).returncode == 0
    r = attnimp("score", "--checkpoint", world["ck"], "--dataset", "data", "--out", "s.parquet", "--quiet",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp"))
    assert left == [f".data.{live}.def.tmp"]


def test_gzipped_nets_and_routes_are_read_by_every_stage(world, tmp_path) -> None:
    gz = tmp_path / "cross-gz"
    shutil.copytree(CROSS, gz)
    for name in ("cross.net.xml", "cross.rou.xml"):
        (gz / f"{name}.gz").write_bytes(gzip.compress((gz / name).read_bytes()))
        (gz / name).unlink()
    cfg = gz / "scenario.sumocfg"
    cfg.write_text(cfg.read_text().replace("cross.net.xml", "cross.net.xml.gz").replace("cross.rou.xml", "cross.rou.xml.gz"))
    r = attnimp("simulate", gz, "--seed", "0", "--end", "95", "--out", "run", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for table in ("vehicles.parquet", "lanes.parquet", "scenes.parquet"):
        assert pq.read_table(tmp_path / "run" / table).equals(pq.read_table(world["run"] / table)), table
    assert attnimp("dataset", "build", "run", "--out", "data", cwd=tmp_path).returncode == 0
    a, b = pd.read_parquet(tmp_path / "data" / "index.parquet"), pd.read_parquet(world["data"] / "index.parquet")
    pd.testing.assert_frame_equal(a, b)
    r = attnimp("counterfactual", "run", "--scenes", "1", "--out", "cf", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    keep = ["scene_id", "branch", "sim_traj_delta", "ego_x", "ego_y"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "cf" / "counterfactuals.parquet")[keep],
                                  pd.read_parquet(world["cf"] / "counterfactuals.parquet")[keep])


@pytest.mark.parametrize(("args", "option"), [
    (["simulate", str(CROSS), "--seed", "-1", "--out", "x"], "--seed"),
    (["simulate", str(CROSS), "--seed", "99999999999", "--out", "x"], "--seed"),
    (["counterfactual", "run", "--scenes", "abc", "--out", "x"], "--scenes"),
    (["counterfactual", "run", "--seed", "-1", "--out", "x"], "--seed"),
    (["score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "x.parquet", "--batch-size", "0"], "--batch-size"),
    (["scenarios", "generate", "--family", "grid", "--seed", "-3", "--out", "x"], "--seed"),
    (["counterfactual", "run", "--prune", "--prune-validate", "2", "--out", "x"], "--prune-validate"),
    (["bench", "counterfactual", str(CROSS), "--prune", "--t0", "5000"], "--t0"),
])
def test_an_option_error_is_one_line_naming_the_option(world, args, option) -> None:
    r = attnimp(*args, cwd=world["dir"])
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and option in lines[0] and "usage:" not in r.stderr, r.stderr
    assert not (world["dir"] / "x").exists()


def test_sumos_refusal_keeps_sumos_own_message(tmp_path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(CROSS, bad)
    rou = bad / "cross.rou.xml"
    text = rou.read_text()
    i = text.index('edges="')
    rou.write_text(text[:i] + 'edges="no_such_edge' + text[text.index('"', i + 7):])
    r = attnimp("simulate", bad, "--seed", "1", "--out", "run", cwd=tmp_path)
    errs = error_lines(r)
    assert r.returncode == 2 and len(errs) == 1, r.stderr
    assert "no_such_edge" in errs[0] and "is not known" in errs[0]
    assert not (tmp_path / "run").exists()


def test_no_command_writes_over_one_of_its_inputs(world) -> None:
    index = world["data"] / "index.parquet"
    before = index.read_bytes()
    for target in (index, world["run"] / "vehicles.parquet"):
        old = target.read_bytes()
        r = attnimp("score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", target, "--quiet",
                    cwd=world["dir"])
        assert r.returncode == 2 and "not written by `attnimp score`" in r.stderr, r.stderr
        assert target.read_bytes() == old
    assert index.read_bytes() == before
    # a scores file that `attnimp score` wrote may be written again
    r = attnimp("score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "scores.parquet", "--quiet",
                cwd=world["dir"])
    assert r.returncode == 0, r.stderr


def test_a_damaged_dataset_index_is_one_line_naming_the_file_and_what_is_missing(world, tmp_path) -> None:
    data = tmp_path / "data"
    shutil.copytree(world["data"], data)
    pd.read_parquet(data / "index.parquet").drop(columns=["shard"]).to_parquet(data / "index.parquet")
    for args in (["dataset", "info", data], ["score", "--checkpoint", world["ck"], "--dataset", data,
                                             "--out", tmp_path / "s.parquet"]):
        r = attnimp(*args, cwd=tmp_path)
        errs = error_lines(r)
        assert r.returncode == 2 and len(errs) == 1 and "Traceback" not in r.stderr, r.stderr
        assert "index.parquet" in errs[0] and "'shard'" in errs[0]


def test_an_empty_result_says_why_and_names_the_option(world, tmp_path) -> None:
    r = attnimp("simulate", CROSS, "--seed", "0", "--end", "30", "--out", "early", "--quiet", cwd=tmp_path)
    assert r.returncode == 0 and "0 branch points" in r.stderr and "--end" in r.stderr, r.stderr
    r = attnimp("dataset", "build", "early", "--out", "data", cwd=tmp_path)
    errs = error_lines(r)
    assert r.returncode == 2 and len(errs) == 1 and "no scene built" in errs[0] and "--end" in errs[0], r.stderr
    assert not (tmp_path / "data").exists()
    r = attnimp("score", "--checkpoint", world["ck"], "--dataset", world["data"], "--split", "train",
                "--out", "s.parquet", cwd=tmp_path)
    assert r.returncode == 2 and "no scenes to score" in r.stderr, r.stderr
    assert not (tmp_path / "s.parquet").exists()


# ------------------------------------------------------------------------------ runs that fail or die


def test_a_start_that_did_no_work_leaves_nothing_and_the_corrected_rerun_runs(world, tmp_path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(CROSS, bad)
    rou = bad / "cross.rou.xml"
    text = rou.read_text()
    i = text.index('edges="')
    rou.write_text(text[:i] + 'edges="no_such_edge' + text[text.index('"', i + 7):])
    r = attnimp("counterfactual", bad, "--scenes", "1", "--out", "cf", "--no-progress", cwd=tmp_path)
    assert r.returncode == 2 and "no_such_edge" in r.stderr
    assert not (tmp_path / "cf").exists()
    # too early an --end: no scene to run; the corrected command then runs in the same --out
    r = attnimp("counterfactual", CROSS, "--scenes", "1", "--end", "20", "--out", "cf", "--no-progress", cwd=tmp_path)
    assert r.returncode == 2 and "no scenes" in r.stderr, r.stderr
    assert not (tmp_path / "cf").exists()
    r = attnimp("counterfactual", CROSS, "--scenes", "1", "--end", "95", "--out", "cf", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def test_cosim_after_a_rejected_checkpoint_accepts_the_corrected_rerun(world, tmp_path) -> None:
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    r = attnimp("cosim", CROSS, "--checkpoint", "broken.pt", "--end", "75", "--out", "co", cwd=tmp_path)
    assert r.returncode != 0 and len(error_lines(r)) == 1, r.stderr
    assert not (tmp_path / "co").exists() or not any((tmp_path / "co").iterdir())
    r = attnimp("cosim", CROSS, "--checkpoint", world["ck"], "--end", "75", "--out", "co", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


def _parts(out: Path) -> set[str]:
    return {p.name for p in (out / "parts").glob("*.parquet")} if (out / "parts").is_dir() else set()


def test_an_out_in_use_is_refused_and_killing_the_command_stops_its_workers(world, tmp_path) -> None:
    args = [*ATTNIMP, "counterfactual", str(world["run"]), "--out", "cf", "--no-progress", "--workers", "1"]
    main = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time_now() + 120
        while not _parts(tmp_path / "cf") and time_now() < deadline and main.poll() is None:
            sleep(0.1)
        assert _parts(tmp_path / "cf"), "no part appeared before the kill"
        r = attnimp("counterfactual", world["run"], "--out", "cf", "--no-progress", cwd=tmp_path)
        assert r.returncode == 2 and f"process {main.pid}" in r.stderr and "in use" in r.stderr, r.stderr
        main.kill()  # the main process only: its worker must stop on its own
        main.wait()
        sleep(3.0)  # the worker notices within its 0.5 s watch interval
        before = _parts(tmp_path / "cf")
        sleep(3.0)
        assert _parts(tmp_path / "cf") == before, "a worker went on writing parts after the command was killed"
    finally:
        if main.poll() is None:
            main.kill()
    r = attnimp("counterfactual", world["run"], "--out", "cf", "--no-progress", cwd=tmp_path)  # the lock is taken over
    assert r.returncode == 0, r.stderr
    ref = attnimp("counterfactual", world["run"], "--out", "cf-ref", "--no-progress", cwd=tmp_path)
    assert ref.returncode == 0
    assert pq.read_table(tmp_path / "cf" / "counterfactuals.parquet").equals(
        pq.read_table(tmp_path / "cf-ref" / "counterfactuals.parquet"))


def test_every_retry_is_in_the_summary(world, tmp_path) -> None:
    from attnimp_sumo.common.config import RunnerConfig
    from attnimp_sumo.sim import runner

    settings = runner.Settings(*_default_sim_settings(), RunnerConfig(workers=1, task_retries=1))
    victim = runner.resolve_source(world["run"]).scenes[0].scene_id
    s = runner.run_batch([world["run"]], tmp_path / "a", settings, scenes_n=2, progress=False,
                         fault={"scene_id": victim, "branch": "control2", "mode": "exit", "times": 1})
    branch = [r for r in s["retries"] if r["what"] == "branch"]
    assert s["scenes_failed"] == 0 and len(branch) == 1
    assert branch[0]["scene_id"] == victim and branch[0]["attempt"] == 1 and branch[0]["retried"]
    assert "exited with code 3" in branch[0]["error"] and branch[0]["time"] > 0
    s = runner.run_batch([world["run"]], tmp_path / "b", settings, scenes_n=2, progress=False,
                         fault={"scene_id": victim, "mode": "worker_exit", "times": 1})
    worker = [r for r in s["retries"] if r["what"] == "worker"]
    assert s["scenes_failed"] == 0 and len(worker) == 1 and worker[0]["scene_id"] == victim
    assert "worker died" in worker[0]["error"] and worker[0]["retried"]


def _default_sim_settings():
    from attnimp_sumo.common.config import (
        CounterfactualConfig,
        HorizonConfig,
        SamplingConfig,
        SceneConfig,
        SimConfig,
    )

    return SimConfig(), HorizonConfig(), SceneConfig(), SamplingConfig(), CounterfactualConfig()


def test_the_report_refuses_scores_and_counterfactuals_of_different_scenes(world, tmp_path) -> None:
    (tmp_path / "small.toml").write_text("[scene]\nradius = 30.0\n")
    assert attnimp("dataset", "build", world["run"], "--out", "data30", "--config", "small.toml",
                   cwd=tmp_path).returncode == 0
    assert attnimp("score", "--checkpoint", world["ck"], "--dataset", "data30", "--out", "s30.parquet", "--quiet",
                   cwd=tmp_path).returncode == 0
    r = attnimp("report", "--scores", "s30.parquet", "--counterfactuals", world["cf"], "--out", "rep",
                "--bootstrap", "20", cwd=tmp_path)
    errs = error_lines(r)
    assert r.returncode == 2 and len(errs) == 1, r.stderr
    assert "[scene] radius" in errs[0] and "30.0" in errs[0] and "100.0" in errs[0]
    assert not (tmp_path / "rep").exists()


def _stage_processes(out: Path, stage: str = "") -> list[int]:
    """Live ``attnimp`` stage processes (python -m attnimp_sumo [stage] ...) on ``out`` (Linux /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(") ", 1)[1][:1]
        except OSError:
            continue
        if f"attnimp_sumo {stage}" in cmd and str(out) in cmd and " demo " not in cmd and state != "Z":
            pids.append(int(d.name))
    return pids


def test_killing_the_demo_stops_its_stages(tmp_path) -> None:
    out = tmp_path / "demo-out"
    demo = subprocess.Popen([*ATTNIMP, "demo", "--smallest", "--out", str(out)], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time_now() + 300
        while time_now() < deadline and demo.poll() is None and not _stage_processes(out, "counterfactual"):
            sleep(0.05)  # the counterfactual stage runs for many seconds: long enough to outlive the demo
        assert demo.poll() is None and _stage_processes(out, "counterfactual"), "the stage was not seen running"
        demo.kill()  # the demo's main process only
        demo.wait()
        sleep(1.0)  # a stage that dies with its parent is gone at once; the first stage runs for seconds
        assert _stage_processes(out) == [], "a stage of the killed demo is still running"
    finally:
        if demo.poll() is None:
            demo.kill()
        for pid in _stage_processes(out):
            os.kill(pid, 9)


NON_UTF8 = {
    "simulate --out": ["simulate", str(CROSS), "--seed", "0", "--end", "95", "--out", "{bad}", "--quiet"],
    "simulate scenario": ["simulate", "{bad}", "--seed", "0", "--end", "95", "--out", "x", "--quiet"],
    "scenarios import --out": ["scenarios", "import", str(PASUBIO_CFG), "--out", "{bad}", "--end", "60"],
    "score --out": ["score", "--checkpoint", "ck.pt", "--dataset", "data", "--out", "{bad}.parquet", "--quiet"],
    "report --out": ["report", "--scores", "scores.parquet", "--counterfactuals", "cf", "--out", "{bad}",
                     "--bootstrap", "20"],
    "counterfactual --out": ["counterfactual", "run", "--scenes", "1", "--out", "{bad}", "--no-progress"],
    "counterfactual scenario": ["counterfactual", "{bad}", "--scenes", "1", "--end", "95", "--out", "x",
                                "--no-progress"],
}


@pytest.mark.parametrize("case", sorted(NON_UTF8))
def test_a_path_that_is_not_utf8_works_or_is_one_line_naming_it(world, tmp_path, case) -> None:
    bad = tmp_path / os.fsdecode(b"out-\xff")  # Linux allows any bytes in a name
    if case.endswith(" scenario"):
        shutil.copytree(CROSS, bad)
    args = [os.fsencode(a.replace("{bad}", str(bad))) for a in NON_UTF8[case]]
    r = subprocess.run([*ATTNIMP, *args], cwd=world["dir"], capture_output=True, text=True, errors="replace",
                       timeout=300)
    assert "Traceback" not in r.stderr, r.stderr
    if r.returncode != 0:
        errs = error_lines(r)
        assert r.returncode == 2 and len(errs) == 1, r.stderr
        assert "out-\\xff" in errs[0] and "not valid UTF-8" in errs[0], errs[0]  # the path, printably
        assert not (tmp_path / "x").exists() and not (world["dir"] / "x").exists()
