"""sumo_scenarios: generated families, determinism, the manifest contract, the importer, bad input."""

from __future__ import annotations

import hashlib
import shutil
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import sumo_scenarios
from attnimp_sumo.cli import main as cli_main
from sumo_scenarios import suites as suite_mod

SHORT_END = 120.0  # [s] enough demand to check routes, cheap to generate
PASUBIO = Path(__file__).resolve().parents[1].parent / "shared" / "scenarios" / "bologna-pasubio" / "run.sumocfg"


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short scenario of every family (seed 1), generated once for the module."""
    base = tmp_path_factory.mktemp("families")
    return {f: sumo_scenarios.generate(f, 1, base / f, end=SHORT_END) for f in sumo_scenarios.FAMILIES}


def _sha(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _net(folder: Path) -> ET.Element:
    (net,) = folder.glob("*.net.xml")
    return ET.parse(net).getroot()


def _junction_types(root: ET.Element) -> dict[str, str]:
    return {j.get("id"): j.get("type") for j in root.iter("junction") if j.get("type") != "internal"}


def _connections(root: ET.Element) -> list[ET.Element]:
    return [c for c in root.iter("connection") if not c.get("from", "").startswith(":")]


@pytest.mark.parametrize("family", ["grid", "spider", "rand", "arterial"])
def test_same_family_params_and_seed_give_byte_identical_files_in_another_folder(
        family: str, generated: dict[str, Path], tmp_path: Path) -> None:
    again = sumo_scenarios.generate(family, 1, tmp_path / "some" / "other" / "place", end=SHORT_END)
    assert _sha(again) == _sha(generated[family])
    assert not any(b"generated on" in p.read_bytes()[:2000] for p in again.iterdir())


@pytest.mark.parametrize("family", ["grid", "spider", "rand", "arterial"])
def test_another_seed_gives_another_network_in_every_family(
        family: str, generated: dict[str, Path], tmp_path: Path) -> None:
    other = sumo_scenarios.generate(family, 2, tmp_path / "s2", end=SHORT_END)
    (net,) = other.glob("*.net.xml")
    assert _sha(other)[net.name] != _sha(generated[family])[net.name]


def _grid_layout(root: ET.Element) -> tuple[list[float], set[int], dict[str, str]]:
    """Sorted x of the inner junctions, through-lane counts of the streets, inner junction types."""
    inner = {j.get("id"): j for j in root.iter("junction")
             if len(j.get("id", "")) == 2 and j.get("id", "")[0].isalpha() and j.get("id", "")[1].isdigit()}
    xs = sorted({round(float(j.get("x")), 1) for j in inner.values()})
    through = {len(e.findall("lane")) for e in root.iter("edge")
               if e.get("function") != "internal" and not e.get("id", "").endswith(".turn")}
    return xs, through, {k: j.get("type") for k, j in inner.items()}


def test_grid_draws_blocks_lanes_junction_types_and_signals_from_the_seed(
        generated: dict[str, Path], tmp_path: Path) -> None:
    roots = [_net(generated["grid"])] + [
        _net(sumo_scenarios.generate("grid", s, tmp_path / f"g{s}", end=SHORT_END)) for s in (2, 3)]
    layouts = [_grid_layout(r) for r in roots]
    gaps = [tuple(round(b - a, 1) for a, b in zip(xs[:-1], xs[1:], strict=True)) for xs, _, _ in layouts]
    assert len(set(gaps)) == 3 and len({g for gs in gaps for g in gs}) > 3  # blocks differ within and across
    assert set().union(*(t for _, t, _ in layouts)) == {1, 2}  # streets of one and of two through lanes
    kinds = [t for _, _, types in layouts for t in types.values()]
    assert {"traffic_light", "priority", "right_before_left"} <= set(kinds)
    assert len({tuple(sorted(types.items())) for _, _, types in layouts}) == 3
    cycles = {sum(int(ph.get("duration")) for ph in r.find("tlLogic").iter("phase")) for r in roots}
    assert len(cycles) >= 2


def test_every_grid_approach_to_a_junction_has_its_own_left_turn_lane(generated: dict[str, Path]) -> None:
    root = _net(generated["grid"])
    types = _grid_layout(root)[2]
    approaches = [e for e in root.iter("edge") if e.get("id", "").endswith(".turn")]
    assert len(approaches) == sum(4 for _ in types)  # four approaches into every inner junction
    dirs_of_lane: dict[tuple[str, str], set[str]] = {}
    for c in _connections(root):
        dirs_of_lane.setdefault((c.get("from"), c.get("fromLane")), set()).add(c.get("dir"))
    for e in approaches:
        top = str(len(e.findall("lane")) - 1)
        assert dirs_of_lane[(e.get("id"), top)] == {"l"}, e.get("id")
    signalised = {k for k, t in types.items() if t == "traffic_light"}
    assert len(root.findall("tlLogic")) == len(signalised) > 0
    assert all(c.get("tl") in signalised for c in _connections(root) if c.get("tl"))


def test_spider_draws_arms_radii_and_lanes_from_the_seed(generated: dict[str, Path], tmp_path: Path) -> None:
    roots = [_net(generated["spider"])] + [
        _net(sumo_scenarios.generate("spider", s, tmp_path / f"s{s}", end=SHORT_END)) for s in (2, 3, 4)]
    arms = [len(r.find("roundabout").get("nodes").split()) for r in roots]
    assert len(set(arms)) >= 2 and set(arms) <= {5, 6, 7}
    radii = []
    for r in roots:
        pts = [(float(j.get("x")), float(j.get("y"))) for j in r.iter("junction") if j.get("type") != "internal"]
        cx, cy = sum(x for x, _ in pts) / len(pts), sum(y for _, y in pts) / len(pts)
        radii.append(round(max(((x - cx) ** 2 + (y - cy) ** 2) ** 0.5 for x, y in pts)))
    assert len(set(radii)) == 4
    lanes = {len(e.findall("lane")) for r in roots for e in r.iter("edge") if e.get("function") != "internal"}
    assert lanes == {1, 2}


def test_spider_centre_is_an_unsignalised_roundabout_where_entering_arms_yield(
        generated: dict[str, Path]) -> None:
    root = _net(generated["spider"])
    assert root.findall("tlLogic") == []
    (rb,) = root.findall("roundabout")
    ring_nodes, ring_edges = set(rb.get("nodes").split()), set(rb.get("edges").split())
    assert len(ring_nodes) == len(ring_edges) >= 5
    types = _junction_types(root)
    assert {types[n] for n in ring_nodes} == {"priority"}
    assert set(types.values()) <= {"priority", "dead_end"}
    into_ring = [c for c in _connections(root) if c.get("to") in ring_edges]
    entering = {c.get("state") for c in into_ring if c.get("from") not in ring_edges}
    circulating = {c.get("state") for c in into_ring if c.get("from") in ring_edges}
    assert entering == {"m"} and circulating == {"M"}


def test_rand_network_mixes_junction_types(generated: dict[str, Path]) -> None:
    types = set(_junction_types(_net(generated["rand"])).values())
    assert "traffic_light" in types
    assert len(types & {"traffic_light", "priority", "right_before_left", "priority_stop"}) >= 3


def test_arterial_side_streets_yield_to_the_corridor(generated: dict[str, Path]) -> None:
    root = _net(generated["arterial"])
    assert root.findall("tlLogic") == []
    corridor = {e.get("id") for e in root.iter("edge") if e.get("priority") == "3"}
    side = [c for c in _connections(root) if c.get("from") not in corridor]
    main_straight = [c for c in _connections(root) if c.get("from") in corridor and c.get("to") in corridor]
    assert side and main_straight
    assert {c.get("state") for c in side} <= {"m", "s"}  # yield or stop, never right of way
    assert {c.get("state") for c in main_straight if c.get("dir") == "s"} == {"M"}


@pytest.mark.parametrize("family", ["grid", "spider", "rand", "arterial"])
def test_routes_use_connected_edges_unique_ids_and_the_vehicle_type_mix(
        family: str, generated: dict[str, Path]) -> None:
    folder = generated[family]
    root = _net(folder)
    edges = {e.get("id") for e in root.iter("edge") if e.get("function") != "internal"}
    links = {(c.get("from"), c.get("to")) for c in _connections(root)}
    vtypes = {v.get("id"): v for v in ET.parse(folder / "vtypes.add.xml").getroot().iter("vType")}
    assert {v.get("vClass") for v in vtypes.values()} == {"passenger", "delivery", "truck", "bus"}
    assert {v.get("sigma") for v in vtypes.values()} == {"0.5"}
    assert len({v.get("length") for v in vtypes.values()}) >= 3
    vehicles = list(ET.parse(folder / "routes.rou.xml").getroot().iter("vehicle"))
    assert len(vehicles) > 10
    ids = [v.get("id") for v in vehicles]
    assert len(set(ids)) == len(ids)
    departs = [float(v.get("depart")) for v in vehicles]
    assert departs == sorted(departs) and max(departs) < SHORT_END
    for v in vehicles:
        assert v.get("type") in vtypes and v.get("id").startswith(v.get("type"))
        route = v.find("route").get("edges").split()
        assert set(route) <= edges
        assert all((a, b) in links for a, b in zip(route[:-1], route[1:], strict=True)), v.get("id")


def test_scenario_toml_follows_the_contract_and_hashes_every_other_file(generated: dict[str, Path]) -> None:
    folder = generated["grid"]
    data = tomllib.loads((folder / "scenario.toml").read_text())
    sc = data["scenario"]
    assert sc == {"name": "grid-s1", "family": "grid", "seed": 1, "split": "train", "begin": 0.0,
                  "end": SHORT_END, "sumo_version": "1.28.0"}
    assert data["params"]["lanes"] == 2 and data["params"]["density"] == "medium"
    others = {p.name for p in folder.iterdir()} - {"scenario.toml"}
    assert set(data["files"]) == others
    assert data["files"] == {k: v for k, v in _sha(folder).items() if k != "scenario.toml"}
    cfg = ET.parse(folder / "scenario.sumocfg").getroot()
    assert [s.tag for s in cfg] == ["input", "time"]
    assert [o.tag for o in cfg.find("time")] == ["begin", "end"]


def test_density_levels_change_the_number_of_vehicles(tmp_path: Path) -> None:
    counts = {}
    for d in ("light", "heavy"):
        folder = sumo_scenarios.generate("arterial", 1, tmp_path / d, d, end=SHORT_END)
        counts[d] = len(ET.parse(folder / "routes.rou.xml").getroot().findall("vehicle"))
        assert sumo_scenarios.read_manifest(folder)["scenario"]["name"] == f"arterial-s1-{d}"
    assert counts["heavy"] > 2 * counts["light"]


@pytest.mark.parametrize("seed", ["3", 3.0, True, None, -1])
def test_non_integer_seed_is_one_line_error(seed: object, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="seed") as e:
        sumo_scenarios.generate("grid", seed, tmp_path / "x")  # type: ignore[arg-type]
    assert "\n" not in str(e.value)
    assert not (tmp_path / "x").exists()


def test_unknown_family_density_and_param_are_one_line_errors(tmp_path: Path) -> None:
    for kwargs, word in (({"family": "hexagon"}, "family"), ({"density": "jam"}, "density"),
                         ({"lanse": 3}, "lanse"), ({"lanes": 5}, "lanes")):
        args = {"family": "grid", "seed": 1, "out_dir": tmp_path / "x"} | kwargs
        with pytest.raises(ValueError, match=word) as e:
            sumo_scenarios.generate(**args)
        assert "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_output_folder_with_other_data_is_refused(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not empty"):
        sumo_scenarios.generate("grid", 1, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]


def test_cli_bad_seed_prints_one_line_and_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = cli_main(["scenarios", "generate", "--family", "grid", "--seed", "x", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--seed" in err and len(err.splitlines()) == 1


def test_cli_generate_with_param_writes_the_param(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "a"
    rc = cli_main(["scenarios", "generate", "--family", "arterial", "--seed", "2", "--out", str(out),
                   "--param", "side_streets=3", "--end", "60"])
    assert rc == 0
    data = sumo_scenarios.read_manifest(out)
    assert data["params"]["side_streets"] == 3 and data["scenario"]["name"].startswith("arterial-s2-p")


def test_default_suite_splits_seeds_1_to_4_train_5_val_6_test_per_family() -> None:
    entries = suite_mod.PRESETS["default"].entries
    for fam in sumo_scenarios.FAMILIES:
        splits = {e.seed: e.split for e in entries if e.family == fam}
        assert splits == {1: "train", 2: "train", 3: "train", 4: "train", 5: "val", 6: "test"}


def test_suite_writes_suite_toml_and_the_split_into_each_scenario(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    mini = suite_mod.Preset((suite_mod.SuiteEntry("arterial", 1, "train"),
                             suite_mod.SuiteEntry("arterial", 2, "test")), end=60.0)
    monkeypatch.setitem(suite_mod.PRESETS, "mini", mini)
    out = sumo_scenarios.suite(tmp_path / "suite", preset="mini")
    rows = sumo_scenarios.read_suite(out)
    assert [(r["name"], r["split"]) for r in rows] == [("arterial-s1", "train"), ("arterial-s2", "test")]
    for r in rows:
        m = sumo_scenarios.read_manifest(r["path"])["scenario"]
        assert (m["split"], m["end"]) == (r["split"], 60.0)


# ------------------------------------------------------------------------------------------- importer


def test_builtin_pasubio_is_an_unchanged_copy_with_license_and_source() -> None:
    cfg = sumo_scenarios.builtin_scenario_cfg("bologna-pasubio")
    folder = cfg.parent
    assert (folder / "LICENSE").is_file() and (folder / "SOURCE.md").is_file()
    if PASUBIO.is_file():
        for p in folder.iterdir():
            if p.name != "SOURCE.md":
                assert p.read_bytes() == (PASUBIO.parent / p.name).read_bytes(), p.name
    with pytest.raises(ValueError, match="expected one of"):
        sumo_scenarios.builtin_scenario_cfg("atlantis")


def test_imported_pasubio_runs_with_buses_and_writes_nothing_into_its_folder(tmp_path: Path) -> None:
    from attnimp_sumo.sim.session import SumoSession

    src = PASUBIO if PASUBIO.is_file() else sumo_scenarios.builtin_scenario_cfg("bologna-pasubio")
    out = sumo_scenarios.import_scenario(src, tmp_path / "pasubio", end=600)
    data = tomllib.loads((out / "scenario.toml").read_text())
    assert data["scenario"]["family"] == "imported" and data["scenario"]["split"] == "test"
    assert data["scenario"]["name"] == "bologna-pasubio" and data["scenario"]["end"] == 600.0
    assert "pasubio_busses.rou.xml" in data["files"] and "pasubio_tls.add.xml" in data["files"]
    cfg = ET.parse(out / "scenario.sumocfg").getroot()
    assert cfg.find("output") is None and cfg.find("report") is None
    before = {p.name for p in out.iterdir()}
    with SumoSession(out / "scenario.sumocfg", seed=1) as s:
        for _ in range(30):
            s.step()
        ids = s.vehicle_ids()
        classes = {s.static_of(v)[2] for v in ids}
    assert len(ids) > 10 and "bus" in classes
    assert {p.name for p in out.iterdir()} == before  # detectors went to NUL, no tripinfo or log


def _pasubio_copy(tmp_path: Path) -> Path:
    src = sumo_scenarios.builtin_scenario_cfg("bologna-pasubio").parent
    dst = tmp_path / "src"
    shutil.copytree(src, dst)
    return dst / "run.sumocfg"


def test_importer_bad_inputs_are_one_line_errors_naming_file_and_field(tmp_path: Path) -> None:
    cfg = _pasubio_copy(tmp_path)
    text = cfg.read_text()
    cases = []  # (sumocfg, the error, the file the error must name)
    cases.append((tmp_path / "missing.sumocfg", "not found", "missing.sumocfg"))
    bad = tmp_path / "bad.sumocfg"
    bad.write_text("<configuration><input>")
    cases.append((bad, "not valid XML", "bad.sumocfg"))
    nonet = cfg.with_name("nonet.sumocfg")
    nonet.write_text(text.replace("pasubio_buslanes.net.xml", "gone.net.xml"))
    cases.append((nonet, "net-file 'gone.net.xml' does not exist", "nonet.sumocfg"))
    noroute = cfg.with_name("noroute.sumocfg")
    noroute.write_text(text.replace("pasubio.rou.xml", "gone.rou.xml"))
    cases.append((noroute, "route-files 'gone.rou.xml'", "noroute.sumocfg"))
    (cfg.parent / "broken.rou.xml").write_text("<routes><vehicle id='a' depart='0'>")
    broken = cfg.with_name("broken.sumocfg")
    broken.write_text(text.replace("pasubio.rou.xml", "broken.rou.xml"))
    cases.append((broken, "broken.rou.xml: route-files is not valid XML", "broken.rou.xml"))
    (cfg.parent / "notnet.net.xml").write_text("<routes/>")
    notnet = cfg.with_name("notnet.sumocfg")
    notnet.write_text(text.replace("pasubio_buslanes.net.xml", "notnet.net.xml"))
    cases.append((notnet, "net-file: expected root element <net>", "notnet.net.xml"))
    for path, msg, names in cases:
        with pytest.raises(ValueError, match=msg) as e:
            sumo_scenarios.import_scenario(path, tmp_path / "out")
        err = str(e.value)
        assert "\n" not in err, f"{path.name}: not one line: {err!r}"
        assert names in err, f"{path.name}: the error does not name {names}: {err!r}"
        assert not (tmp_path / "out").exists()


def test_importer_keeps_time_and_processing_options_and_space_separated_lists(tmp_path: Path) -> None:
    cfg = _pasubio_copy(tmp_path)
    custom = cfg.with_name("custom.sumocfg")
    custom.write_text(
        '<configuration><input><net-file value="pasubio_buslanes.net.xml"/>'
        '<route-files value="pasubio.rou.xml"/>'
        '<additional-files value="pasubio_vtypes.add.xml pasubio_bus_stops.add.xml, pasubio_busses.rou.xml"/>'
        '</input><time><begin value="100"/><end value="400"/><step-length value="0.1"/></time>'
        '<processing><ignore-route-errors value="true"/><tripinfo-output value="/read/only/x.xml"/>'
        '</processing><output><fcd-output value="/read/only/fcd.xml"/></output>'
        '<report><log value="/read/only/log.txt"/></report></configuration>')
    out = sumo_scenarios.import_scenario(custom, tmp_path / "out")
    m = sumo_scenarios.read_manifest(out)
    assert (m["scenario"]["name"], m["scenario"]["begin"], m["scenario"]["end"]) == ("custom", 100.0, 400.0)
    root = ET.parse(out / "scenario.sumocfg").getroot()
    assert root.find("input/additional-files").get("value") == (
        "pasubio_vtypes.add.xml,pasubio_bus_stops.add.xml,pasubio_busses.rou.xml")
    assert root.find("time/step-length").get("value") == "0.1"
    assert root.find("processing/ignore-route-errors").get("value") == "true"
    assert b"read/only" not in (out / "scenario.sumocfg").read_bytes()


def test_cli_list_names_every_family_and_parameter(capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["scenarios", "list"]) == 0
    out = capsys.readouterr().out
    for name, fam in sumo_scenarios.FAMILIES.items():
        assert f"{name}: " in out
        assert all(f"    {k} = " in out for k in fam.params)
    assert "bologna-pasubio" in out


def test_cli_param_of_the_wrong_type_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = cli_main(["scenarios", "generate", "--family", "grid", "--seed", "1", "--out", str(tmp_path / "o"),
                   "--param", "lanes=two"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "lanes=two" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_network_too_small_for_any_trip_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no trip of at least") as e:
        sumo_scenarios.generate("grid", 5, tmp_path / "tiny", end=60.0, x_number=2, y_number=2,
                                block_length=80.0, block_jitter=0.0, attach_length=20.0)
    assert "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_a_killed_suite_resumes_with_the_scenarios_it_finished(tmp_path: Path) -> None:
    pre = suite_mod.PRESETS["demo"]
    done, stale = pre.entries[0], pre.entries[1]
    parts = tmp_path / ".demo.parts"
    sumo_scenarios.generate(done.family, done.seed, parts / suite_mod._folder_name(done), end=pre.end,
                            split=done.split)
    sumo_scenarios.generate(stale.family, stale.seed, parts / suite_mod._folder_name(stale), end=pre.end / 2,
                            split=stale.split)  # made for another end: not this suite's, so regenerated
    kept = (parts / suite_mod._folder_name(done) / "scenario.toml").stat().st_mtime_ns
    out = sumo_scenarios.suite(tmp_path / "demo", "demo")
    assert (out / suite_mod._folder_name(done) / "scenario.toml").stat().st_mtime_ns == kept
    again = sumo_scenarios.read_manifest(out / suite_mod._folder_name(stale))["scenario"]
    assert again["end"] == pre.end
    assert not parts.exists()
    assert [r["dir"] for r in sumo_scenarios.read_suite(out)] == [suite_mod._folder_name(e) for e in pre.entries]
