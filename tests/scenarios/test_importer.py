"""The importer against SUMO itself: each kind of config SUMO accepts is imported, and the imported scenario
departs the same vehicles at the same steps as the original config (both run with libsumo, one session per
subprocess); what SUMO refuses is refused in one line with SUMO's reason."""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import sumo_scenarios
from sumo_scenarios import _sumo

TINY = Path(sumo_scenarios.__file__).parent / "tiny"
NET = TINY / "cross" / "cross.net.xml"
ROUTES = (TINY / "cross" / "cross.rou.xml").read_text()
HORIZON = 60.0

_RUN = r"""
import json, sys
import libsumo
cfg, end, extra = sys.argv[1], float(sys.argv[2]), json.loads(sys.argv[3])
libsumo.start(["sumo", "-c", cfg, "--seed", "42", "--end", repr(end), "--no-step-log", "true",
               "--no-warnings", "true", *extra])
steps = []
while libsumo.simulation.getTime() < end - 1e-6:
    libsumo.simulationStep()
    steps.append([libsumo.simulation.getTime(), list(libsumo.simulation.getDepartedIDList())])
libsumo.close()
print(json.dumps(steps))
"""


def departures(cfg: Path, end: float, extra: tuple[str, ...] = ()) -> list[list]:
    """[[time, [departed ids]] per step] of ``cfg`` run with libsumo until ``end`` (in a subprocess)."""
    proc = subprocess.run([sys.executable, "-c", _RUN, str(cfg), repr(end), json.dumps(list(extra))],
                          capture_output=True, text=True, env=_sumo.tool_env(), cwd=cfg.parent, timeout=120)
    assert proc.returncode == 0, f"{cfg}: {proc.stderr}"
    return json.loads(proc.stdout.splitlines()[-1])


def assert_same_departures(original: Path, folder: Path, end: float = HORIZON,
                           extra: tuple[str, ...] = ()) -> None:
    """The imported scenario departs the same vehicles per step as the original run as given."""
    before = sorted(p.relative_to(folder) for p in folder.rglob("*"))
    want = departures(original, end, extra)
    got = departures(folder / "scenario.sumocfg", end)
    assert sum(len(ids) for _, ids in want) > 10, "the original departs (almost) nothing"
    assert got == want
    assert sorted(p.relative_to(folder) for p in folder.rglob("*")) == before  # it wrote nothing there


def vtypes_and_rest(routes: str = ROUTES) -> tuple[str, str]:
    """The cross demand split into a vType-only route file and the routes and flows."""
    lines = routes.splitlines()[1:-1]
    types = [ln for ln in lines if "<vType" in ln]
    rest = [ln for ln in lines if "<vType" not in ln]
    return ("<routes>\n" + "\n".join(types) + "\n</routes>\n", "<routes>\n" + "\n".join(rest) + "\n</routes>\n")


def write_cfg(path: Path, body: str, root: str = "configuration") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'<?xml version="1.0" encoding="UTF-8"?>\n<{root}>\n{body}\n</{root}>\n')
    return path


def cross_folder(tmp_path: Path) -> Path:
    d = tmp_path / "src"
    d.mkdir()
    shutil.copyfile(NET, d / "cross.net.xml")
    (d / "cross.rou.xml").write_text(ROUTES)
    return d


def sumocfg_of(folder: Path) -> ET.Element:
    return ET.parse(folder / "scenario.sumocfg").getroot()


# ------------------------------------------------------------------------------------------- accepted


def test_sumo_configuration_root_synonyms_and_hms_times(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    cfg = write_cfg(d / "cross.sumocfg", '<input><net value="cross.net.xml"/><r value="cross.rou.xml"/></input>'
                    '<time><begin value="0:00:05"/><end value="0:01:05"/></time>', root="sumoConfiguration")
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out")
    m = sumo_scenarios.read_manifest(out)["scenario"]
    assert (m["name"], m["begin"], m["end"]) == ("cross", 5.0, 65.0)
    root = sumocfg_of(out)
    assert root.find("input/net-file").get("value") == "cross.net.xml"
    assert root.find("input/route-files").get("value") == "cross.rou.xml"
    assert_same_departures(cfg, out, end=65.0)


def test_gzipped_net_and_routes_are_copied_as_they_are(tmp_path: Path) -> None:
    d = tmp_path / "src"
    d.mkdir()
    (d / "cross.net.xml.gz").write_bytes(gzip.compress(NET.read_bytes()))
    (d / "cross.rou.xml.gz").write_bytes(gzip.compress(ROUTES.encode()))
    cfg = write_cfg(d / "gz.sumocfg", '<input><net-file value="cross.net.xml.gz"/>'
                    '<route-files value="cross.rou.xml.gz"/></input><time><end value="60"/></time>')
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out")
    for name in ("cross.net.xml.gz", "cross.rou.xml.gz"):
        assert (out / name).read_bytes() == (d / name).read_bytes()
    assert_same_departures(cfg, out)


def test_route_files_separated_by_commas_and_spaces(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    types, rest = vtypes_and_rest()
    (d / "types.rou.xml").write_text(types)
    lines = rest.splitlines()
    west = [ln for ln in lines if 'id="w_' in ln]
    (d / "west.rou.xml").write_text("<routes>\n" + "\n".join(west) + "\n</routes>\n")
    (d / "rest.rou.xml").write_text("\n".join(ln for ln in lines if ln not in west) + "\n")
    cfg = write_cfg(d / "mixed.sumocfg", '<input><net-file value="cross.net.xml"/>'
                    '<route-files value=" types.rou.xml ,rest.rou.xml,  west.rou.xml"/></input>')
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out", end=HORIZON)
    assert sumocfg_of(out).find("input/route-files").get("value") == "types.rou.xml,rest.rou.xml,west.rou.xml"
    assert_same_departures(cfg, out)


def test_space_only_list_is_taken_although_sumo_reads_it_as_one_file(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    types, rest = vtypes_and_rest()
    (d / "types.rou.xml").write_text(types)
    (d / "rest.rou.xml").write_text(rest)
    spaces = write_cfg(d / "spaces.sumocfg", '<input><net-file value="cross.net.xml"/>'
                       '<route-files value="types.rou.xml rest.rou.xml"/></input>')
    sumo = subprocess.run([_sumo.binary("sumo"), "-c", str(spaces), "--end", "1"], capture_output=True,
                          text=True, env=_sumo.tool_env(), cwd=tmp_path)
    assert sumo.returncode != 0 and "types.rou.xml rest.rou.xml' is not accessible" in sumo.stderr
    out = sumo_scenarios.import_scenario(spaces, tmp_path / "out", end=HORIZON)
    assert sumocfg_of(out).find("input/route-files").get("value") == "types.rou.xml,rest.rou.xml"
    commas = write_cfg(d / "commas.sumocfg", '<input><net-file value="cross.net.xml"/>'
                       '<route-files value="types.rou.xml,rest.rou.xml"/></input>')
    assert_same_departures(commas, out)


def test_vtype_file_listed_among_the_route_files(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    types, rest = vtypes_and_rest()
    (d / "vtypes.xml").write_text(types)
    (d / "flows.rou.xml").write_text(rest)
    cfg = write_cfg(d / "vt.sumocfg", '<input><net-file value="cross.net.xml"/>'
                    '<route-files value="vtypes.xml,flows.rou.xml"/></input><time><end value="60"/></time>')
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out")
    assert sumocfg_of(out).find("input/route-files").get("value") == "vtypes.xml,flows.rou.xml"
    assert_same_departures(cfg, out)


def test_files_in_other_folders_with_the_same_name_stay_distinct_and_references_follow(tmp_path: Path) -> None:
    """Config in scn/, net in scn/net/, two demand/demand.rou.xml from a/ and b/, vTypes included from
    shared/, detectors in c/ including more/: every file copied, names kept apart, references rewritten."""
    (tmp_path / "scn" / "net").mkdir(parents=True)
    shutil.copyfile(NET, tmp_path / "scn" / "net" / "cross.net.xml")
    types, rest = vtypes_and_rest()
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "types.xml").write_text(types)
    lines = rest.splitlines()[1:-1]
    first = [ln for ln in lines if '"r_w_' in ln or '"r_e_' in ln]
    second = [ln for ln in lines if ln not in first]
    for top, part, head in (("a", first, '<include href="../../shared/types.xml"/>'), ("b", second, "")):
        (tmp_path / top / "demand").mkdir(parents=True)
        (tmp_path / top / "demand" / "demand.rou.xml").write_text(
            "<routes>\n" + head + "\n" + "\n".join(part) + "\n</routes>\n")
    (tmp_path / "c" / "more").mkdir(parents=True)
    (tmp_path / "c" / "det.add.xml").write_text(
        '<additional>\n    <e1Detector id="d_w" lane="w2c_0" pos="50" freq="30" file="det_w.out.xml"/>\n'
        '    <include href="more/extra.add.xml"/>\n</additional>\n')
    (tmp_path / "c" / "more" / "extra.add.xml").write_text(
        '<additional>\n    <inductionLoop id="d_e" lane="e2c_0" pos="50" period="30" file="../det_e.out.xml"/>\n'
        '    <edgeData id="ed" period="30" file="edges.out.xml"/>\n</additional>\n')
    cfg = write_cfg(tmp_path / "scn" / "run.sumocfg", '<input><net-file value="net/cross.net.xml"/>'
                    '<route-files value="../a/demand/demand.rou.xml,../b/demand/demand.rou.xml"/>'
                    f'<additional-files value="{tmp_path / "c" / "det.add.xml"}"/></input>')
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out", end=HORIZON)
    root = sumocfg_of(out)
    assert root.find("input/net-file").get("value") == "net/cross.net.xml"
    assert root.find("input/route-files").get("value") == "ext/demand/demand.rou.xml,ext/demand-2/demand.rou.xml"
    assert root.find("input/additional-files").get("value") == "ext/c/det.add.xml"
    data = tomllib.loads((out / "scenario.toml").read_text())
    assert set(data["files"]) == {"scenario.sumocfg", "net/cross.net.xml", "ext/demand/demand.rou.xml",
                                  "ext/demand-2/demand.rou.xml", "ext/shared/types.xml", "ext/c/det.add.xml",
                                  "ext/more/extra.add.xml"}
    assert data["params"]["relocated"]["ext/demand-2/demand.rou.xml"] == str(tmp_path / "b/demand/demand.rou.xml")
    assert (out / "ext/demand-2/demand.rou.xml").read_bytes() == (tmp_path / "b/demand/demand.rou.xml").read_bytes()
    assert '<include href="../shared/types.xml"/>' in (out / "ext/demand/demand.rou.xml").read_text()
    det = (out / "ext/c/det.add.xml").read_text()
    assert '<include href="../more/extra.add.xml"/>' in det and 'file="NUL"' in det
    assert (out / "ext/more/extra.add.xml").read_text().count('file="NUL"') == 2
    assert sorted(data["params"]["outputs_disabled"]) == ["ext/c/det.add.xml", "ext/more/extra.add.xml"]
    assert_same_departures(cfg, out)
    assert (tmp_path / "c" / "det_w.out.xml").is_file()  # the original wrote its outputs, the import did not


def test_time_on_the_command_line_overrides_the_config(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    cfg = write_cfg(d / "cross.sumocfg", '<input><net-file value="cross.net.xml"/><route-files '
                    'value="cross.rou.xml"/></input><time><begin value="0"/><end value="200"/></time>')
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out", begin=10, end=70)
    m = sumo_scenarios.read_manifest(out)["scenario"]
    assert (m["begin"], m["end"]) == (10.0, 70.0)
    time = sumocfg_of(out).find("time")
    assert (time.find("begin").get("value"), time.find("end").get("value")) == ("10.0", "70.0")
    assert_same_departures(cfg, out, end=70.0, extra=("--begin", "10"))


def test_outputs_logs_and_gui_settings_are_dropped(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    (d / "gui.xml").write_text('<viewsettings><delay value="100"/></viewsettings>')
    (d / "lanes.add.xml").write_text('<additional><laneData id="ld" period="20" file="lanes.out.xml"/>'
                                     '</additional>')
    cfg = write_cfg(d / "outputs.sumocfg", (
        '<input><net-file value="cross.net.xml"/><route-files value="cross.rou.xml"/>'
        '<additional-files value="lanes.add.xml"/></input>'
        '<output><fcd-output value="fcd.xml"/><summary value="summary.xml"/></output>'
        '<processing><tripinfo-output value="tripinfo.xml"/><time-to-teleport value="120"/></processing>'
        '<report><log value="sumo.log"/><verbose value="true"/><no-step-log value="true"/></report>'
        '<gui_only><gui-settings-file value="gui.xml"/><start value="true"/><delay value="50"/></gui_only>'))
    out = sumo_scenarios.import_scenario(cfg, tmp_path / "out", end=HORIZON)
    text = (out / "scenario.sumocfg").read_text()
    for word in ("fcd", "summary", "tripinfo", "log", "verbose", "gui", "start", "delay", "output", "report"):
        assert word not in text, word
    assert sumocfg_of(out).find("processing/time-to-teleport").get("value") == "120"
    params = sumo_scenarios.read_manifest(out)["params"]
    assert set(params["dropped_options"]) == {"fcd-output", "summary-output", "tripinfo-output", "log", "verbose",
                                              "no-step-log", "gui-settings-file", "start", "delay"}
    assert 'file="NUL"' in (out / "lanes.add.xml").read_text()
    assert_same_departures(cfg, out)
    assert (d / "fcd.xml").is_file() and (d / "tripinfo.xml").is_file()  # the original ran with its outputs


# ------------------------------------------------------------------------------------------- refused


def refusal(cfg: Path, out: Path) -> str:
    with pytest.raises(ValueError) as e:
        sumo_scenarios.import_scenario(cfg, out)
    msg = str(e.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(cfg)), msg
    assert not out.exists()
    return msg


def test_unknown_edge_in_a_route_file_is_refused_with_sumos_reason(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    (d / "bad.rou.xml").write_text('<routes><vehicle id="late" depart="900"><route edges="w2c nope"/></vehicle>'
                                   '</routes>')  # departs long after begin: the whole demand is checked
    cfg = write_cfg(d / "bad.sumocfg", '<input><net-file value="cross.net.xml"/>'
                    '<route-files value="cross.rou.xml,bad.rou.xml"/></input>')
    msg = refusal(cfg, tmp_path / "out")
    assert "SUMO refuses" in msg and "The edge 'nope' within the route for vehicle 'late' is not known" in msg


def test_missing_net_file_is_refused_naming_the_entry_and_the_file(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    cfg = write_cfg(d / "nonet.sumocfg", '<input><net-file value="gone.net.xml"/>'
                    '<route-files value="cross.rou.xml"/></input>')
    msg = refusal(cfg, tmp_path / "out")
    assert "net-file 'gone.net.xml' does not exist" in msg and str(d / "gone.net.xml") in msg


def test_what_sumo_refuses_is_refused_with_its_reason(tmp_path: Path) -> None:
    d = cross_folder(tmp_path)
    types, rest = vtypes_and_rest()
    (d / "vtypes.xml").write_text(types)
    (d / "flows.rou.xml").write_text(rest)
    late_types = write_cfg(d / "late.sumocfg", '<input><net-file value="cross.net.xml"/>'
                           '<route-files value="flows.rou.xml,vtypes.xml"/></input>')
    assert "The vehicle type 'truck' for flow 'w_through' is not known" in refusal(late_types, tmp_path / "o1")
    unknown = write_cfg(d / "unknown.sumocfg", '<input><net-file value="cross.net.xml"/></input>'
                        '<processing><no-such-option value="1"/></processing>')
    assert "No option with the name 'no-such-option' exists" in refusal(unknown, tmp_path / "o2")
    twice = write_cfg(d / "twice.sumocfg", '<input><net-file value="cross.net.xml"/>'
                      '<route-files value="vtypes.xml"/><route-files value="flows.rou.xml"/></input>')
    assert "Could not set option 'route-files' (probably defined twice)" in refusal(twice, tmp_path / "o3")
    missing_include = d / "inc.rou.xml"
    missing_include.write_text('<routes><include href="parts/gone.xml"/></routes>')
    inc = write_cfg(d / "inc.sumocfg", '<input><net-file value="cross.net.xml"/>'
                    '<route-files value="inc.rou.xml"/></input>')
    with pytest.raises(ValueError, match=r"inc.rou.xml: <include href='parts/gone.xml'> does not exist"):
        sumo_scenarios.import_scenario(inc, tmp_path / "o4")
