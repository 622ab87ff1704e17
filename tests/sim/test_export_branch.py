"""``attnimp export-branch``: the exported SUMO folder, run with plain libsumo (``sumo -c branch.sumocfg`` and
nothing else), gives the ego the counterfactual table's track; deterministic drivers; bad ids.

A small study-like setup on the tiny cross: ``attnimp simulate`` to 95 s and ``attnimp counterfactual`` on
2 of its scenes; a copy of the cross with its vTypes in an additional file for deterministic drivers.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.cli import main as cli_main
from attnimp_sumo.sim import export, export_study

ROOT = Path(__file__).resolve().parents[2]
CROSS = ROOT / "sumo_scenarios" / "tiny" / "cross"

# Run a branch.sumocfg with libsumo and nothing but the file; the ego in the harness's ego frame: centre =
# front bumper moved back by length / 2 (SumoSession.ego_state), frame = the ego at t0 (to_ego_frame), as the
# harness saw it live (branch.toml's [ego_at_t0]) or, with frame null, as the loaded state shows it.
REPLAY = """
import json, math, sys
import libsumo
import numpy as np
from attnimp_sumo.common.geometry import sumo_angle_to_yaw
from attnimp_sumo.sim.branching import BranchTrack
from attnimp_sumo.sim.counterfactual import to_ego_frame

cfg, ego, steps, frame = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
libsumo.start(["sumo", "-c", cfg])
length = libsumo.vehicle.getLength(ego)

def centre():
    fx, fy = libsumo.vehicle.getPosition(ego)
    h = float(sumo_angle_to_yaw(libsumo.vehicle.getAngle(ego)))
    return fx - 0.5 * length * math.cos(h), fy - 0.5 * length * math.sin(h), h

t0 = libsumo.simulation.getTime()
pose0 = centre()
x0, y0, yaw0 = frame or pose0
xs, ys, yaws = [], [], []
for _ in range(steps):
    libsumo.simulationStep()
    if ego in libsumo.simulation.getArrivedIDList():
        break
    x, y, h = centre()
    xs.append(x); ys.append(y); yaws.append(h)
n = len(xs)
track = BranchTrack(np.array(xs), np.array(ys), np.array(yaws), np.zeros(n), ("",) * n, n < steps)
ex, ey, _ = to_ego_frame(track, np.array([x0, y0]), yaw0)
libsumo.close()
print(json.dumps({"t0": t0, "pose0": pose0, "x": ex.tolist(), "y": ey.tolist()}))
"""


def attnimp(*argv: str) -> None:
    subprocess.run([sys.executable, "-m", "attnimp_sumo", *argv], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def replay(cfg: Path, ego: str, steps: int, own_frame: bool = False) -> dict:
    """The exported folder run by plain libsumo: the ego over ``steps`` in the ego frame of branch.toml's
    [ego_at_t0] (the harness's live pose at t0), or of the pose the loaded state gives (``own_frame``)."""
    pose = tomllib.loads((cfg.parent / "branch.toml").read_text())["ego_at_t0"]
    frame = None if own_frame else [pose["x"], pose["y"], pose["yaw"]]
    out = subprocess.run([sys.executable, "-c", REPLAY, str(cfg.resolve()), ego, str(steps), json.dumps(frame)], check=True,
                         capture_output=True, text=True, cwd=cfg.parent).stdout
    return json.loads(out.strip().splitlines()[-1])


def table(cf: Path) -> pd.DataFrame:
    return pd.read_parquet(cf / "counterfactuals.parquet")


def row_of(df: pd.DataFrame, scene_id: str, removed: list[str]) -> pd.Series:
    rows = df[(df.scene_id == scene_id) & df.removed_ids.apply(lambda r: list(r) == removed)]
    assert len(rows), (scene_id, removed)
    return rows.iloc[0]


def assert_same_track(got: dict, row: pd.Series) -> None:
    """The replayed ego equals the table's ego_x / ego_y to float32 precision (the table's dtype): bit-equal."""
    assert len(got["x"]) == len(row.ego_x)
    assert np.array_equal(np.array(got["x"]).astype(np.float32), row.ego_x)
    assert np.array_equal(np.array(got["y"]).astype(np.float32), row.ego_y)


def export_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli_main(["export-branch", *argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """runs/cross (simulate to 95 s) and counterfactuals/ (2 of its scenes), as a study folder holds them."""
    base = tmp_path_factory.mktemp("export-study")
    attnimp("simulate", str(CROSS), "--seed", "1", "--end", "95", "--out", str(base / "runs" / "cross"), "--quiet")
    attnimp("counterfactual", str(base / "runs" / "cross"), "--scenes", "2", "--out", str(base / "counterfactuals"),
            "--workers", "1", "--no-progress")
    return base


@pytest.fixture(scope="module")
def loo(study: Path) -> pd.Series:
    """The loo branch that moved the ego most (so the test tells a deletion from the control)."""
    df = table(study / "counterfactuals")
    d = df[df.branch == "loo"].sort_values("sim_traj_delta", ascending=False)
    assert d.iloc[0].sim_traj_delta > 0.5
    return d.iloc[0]


def test_a_loo_branch_replays_the_tables_ego_track(study: Path, loo: pd.Series, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "loo"
    vid = str(loo.removed_ids[0])
    rc, msg, err = export_cli(capsys, str(study), loo.scene_id, "--remove", vid, "--out", str(out))
    assert rc == 0, err
    assert "bit for bit" in msg and "loo row" in msg and "sumo-gui -c" in msg
    names = {p.name for p in out.iterdir()}
    assert {"branch.sumocfg", "state.xml", "branch.toml", "README.txt", "cross.net.xml", "cross.rou.xml"} == names
    cfg = (out / "branch.sumocfg").read_text()
    assert '<load-state value="state.xml"/>' in cfg
    assert f'<load-state.remove-vehicles value="{vid}"/>' in cfg
    assert f'<begin value="{float(loo.t0)!r}"/>' in cfg and f'<end value="{float(loo.t0) + 8.0!r}"/>' in cfg
    for opt in ("seed", "step-length", "thread-rngs", "time-to-teleport"):
        assert f"<{opt} value=" in cfg
    assert "-output" not in cfg and "save-state" not in cfg
    assert (out / "cross.net.xml").read_bytes() == (CROSS / "cross.net.xml").read_bytes()
    assert "sumo-gui -c branch.sumocfg" in (out / "README.txt").read_text()

    got = replay(out / "branch.sumocfg", loo.ego_id, len(loo.ego_x))
    assert got["t0"] == float(loo.t0)
    assert_same_track(got, loo)
    # In the frame of the pose the loaded state shows at t0: the same centre; SUMO recomputes the heading
    # on loading (1 ulp off the live one on some nets), so the track agrees to far below float32 precision.
    own = replay(out / "branch.sumocfg", loo.ego_id, len(loo.ego_x), own_frame=True)
    pose = tomllib.loads((out / "branch.toml").read_text())["ego_at_t0"]
    assert own["pose0"][:2] == [pose["x"], pose["y"]] and abs(own["pose0"][2] - pose["yaw"]) < 1e-12
    np.testing.assert_allclose(np.array(own["x"], dtype=np.float32), loo.ego_x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array(own["y"], dtype=np.float32), loo.ego_y, rtol=0, atol=1e-9)
    control = row_of(table(study / "counterfactuals"), loo.scene_id, [])
    assert not np.array_equal(np.array(got["x"], dtype=np.float32), control.ego_x)  # the deletion shows


def test_the_control_branch_replays_the_tables_control(study: Path, loo: pd.Series, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "control"
    rc, msg, err = export_cli(capsys, str(study / "counterfactuals"), loo.scene_id, "--out", str(out))
    assert rc == 0, err
    assert "control row" in msg
    assert "remove-vehicles" not in (out / "branch.sumocfg").read_text()
    control = row_of(table(study / "counterfactuals"), loo.scene_id, [])
    assert_same_track(replay(out / "branch.sumocfg", loo.ego_id, len(control.ego_x)), control)


def test_sumos_own_tools_open_the_folder(study: Path, loo: pd.Series, tmp_path: Path) -> None:
    from attnimp_sumo.sim.session import sumo_binary

    out = tmp_path / "tools"
    export.export_branch(study / "runs" / "cross", loo.scene_id, [str(loo.removed_ids[0])], out, verify=False)
    sumo = Path(sumo_binary())
    if not sumo.is_file():
        pytest.skip("no sumo binary in the eclipse-sumo wheel")
    run = subprocess.run([str(sumo), "-c", "branch.sumocfg"], cwd=out, capture_output=True, text=True)
    assert run.returncode == 0 and "Error" not in run.stderr, run.stderr
    gui = sumo.with_name("sumo-gui")
    if gui.is_file():  # no display here: sumo-gui parses the whole config and writes it back, then exits
        run = subprocess.run([str(gui), "-c", "branch.sumocfg", "--save-configuration", str(tmp_path / "gui.cfg")],
                             cwd=out, capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert "load-state" in (tmp_path / "gui.cfg").read_text()


def test_an_unknown_scene_lists_the_nearest_scene_ids(study: Path, loo: pd.Series, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    spec = export_study.parse_scene_id(loo.scene_id)
    assert spec is not None
    wrong = f"{spec.scenario}/s{spec.seed}/t{round(spec.t0 * 10) + 30:07d}/{spec.ego_id}"
    rc, _, err = export_cli(capsys, str(study), wrong, "--out", str(tmp_path / "x"))
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "is not in" in err and "nearest existing" in err and loo.scene_id in err
    rc, _, err = export_cli(capsys, str(study), "not-a-scene", "--out", str(tmp_path / "x"))
    assert rc == 2 and "is not a scene id" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_an_unknown_vehicle_lists_the_agents_nearest_the_ego(study: Path, loo: pd.Series, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = export_cli(capsys, str(study), loo.scene_id, "--remove", "no_such_car", "--out", str(tmp_path / "x"))
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "'no_such_car' not in the simulation" in err and "nearest the ego" in err
    agents = table(study / "counterfactuals")
    agents = agents[(agents.scene_id == loo.scene_id) & (agents.branch == "loo")]
    nearest = str(agents.iloc[0].removed_ids[0])  # loo branches are in the agents' order: nearest first
    assert f"{nearest} (" in err
    rc, _, err = export_cli(capsys, str(study), loo.scene_id, "--remove", loo.ego_id, "--out", str(tmp_path / "x"))
    assert rc == 2 and "that is the ego" in err
    assert not (tmp_path / "x").exists()


def test_zero_sigma_rewrites_only_vtypes() -> None:
    text = ('<routes><vType id="a" sigma="0.5" accel="2"/><vType id="b" accel=\'2\'/>'
            '<vType id="c" carFollowModel="IDM"/><vType id="d"><carFollowing-Krauss sigma="0.3"/></vType>'
            '<vehicle id="v" sigma="0.5"/></routes>')
    new, n = export.zero_sigma(text)
    assert n == 4
    assert '<vType id="a" sigma="0" accel="2"/>' in new and '<vType sigma="0" id="b"' in new
    assert '<vType id="c" carFollowModel="IDM"/>' in new  # no sigma in IDM: left as it is
    assert '<carFollowing-Krauss sigma="0"/>' in new and '<vehicle id="v" sigma="0.5"/>' in new


@pytest.fixture(scope="module")
def det_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cross with its vTypes in an additional file (loaded before the state: the case where the
    state's sigma-0 types do not win), run by `attnimp counterfactual --deterministic-drivers`."""
    base = tmp_path_factory.mktemp("export-det")
    scen = base / "cross-add"
    scen.mkdir()
    shutil.copy(CROSS / "cross.net.xml", scen)
    shutil.copy(CROSS / "scenario.toml", scen)
    routes = (CROSS / "cross.rou.xml").read_text().splitlines()
    (scen / "cross.rou.xml").write_text("\n".join(x for x in routes if "<vType" not in x) + "\n")
    (scen / "vtypes.add.xml").write_text("<additional>\n" + "\n".join(x for x in routes if "<vType" in x)
                                         + "\n</additional>\n")
    cfg = (CROSS / "scenario.sumocfg").read_text()
    (scen / "scenario.sumocfg").write_text(cfg.replace('<route-files value="cross.rou.xml"/>',
                                                       '<route-files value="cross.rou.xml"/>\n'
                                                       '        <additional-files value="vtypes.add.xml"/>'))
    attnimp("counterfactual", str(scen), "--scenes", "1", "--end", "95", "--seed", "1", "--deterministic-drivers",
            "--out", str(base / "cf"), "--workers", "1", "--no-progress")
    return base


def test_deterministic_drivers_become_sigma_0_vtypes_that_reproduce_the_branch(
        det_study: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    df = table(det_study / "cf")
    row = df[df.branch == "loo"].iloc[0]
    vid = str(row.removed_ids[0])
    e = export.export_branch(det_study / "cf", row.scene_id, [vid], tmp_path / "det")
    assert e.check.identical and e.check.table == "equal"
    assert e.sigma_zeroed == {"cross.rou.xml": 0, "vtypes.add.xml": 2}
    add = (tmp_path / "det" / "vtypes.add.xml").read_text()
    assert add.count('sigma="0"') == 2 and "0.5" not in add
    assert "deterministic drivers" in (tmp_path / "det" / "README.txt").read_text()
    assert_same_track(replay(tmp_path / "det" / "branch.sumocfg", row.ego_id, len(row.ego_x)), row)

    # Without the sigma-0 vTypes the vehicles departing after t0 drive with sigma 0.5: the check refuses.
    monkeypatch.setattr(export, "zero_sigma", lambda text: (text, 0))
    with pytest.raises(ValueError, match="not the traffic"):
        export.export_branch(det_study / "cf", row.scene_id, [vid], tmp_path / "det-raw")
    assert not (tmp_path / "det-raw").exists()
