"""The benchmark protocol's map rule: tiers on disjoint networks, checkpoints never evaluated on their maps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import sumo_scenarios
from attnimp_sumo.common import provenance
from attnimp_sumo.pipeline import check_networks, load_study
from sumo_scenarios import networks
from sumo_scenarios.suites import PRESETS

CHECKPOINTS = Path(provenance.PROVENANCE).parent


@pytest.fixture(scope="module")
def registry() -> dict[str, list[dict]]:
    return networks.read_registry()


def test_the_registry_lists_every_entry_of_every_shipped_suite(registry: dict[str, list[dict]]) -> None:
    assert set(registry) == set(PRESETS)
    for name, pre in PRESETS.items():
        rows = registry[name]
        assert [(r["family"], r["seed"], r["split"]) for r in rows] == [(e.family, e.seed, e.split) for e in pre.entries]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_train_val_and_test_networks_of_every_shipped_suite_are_pairwise_disjoint(
        preset: str, registry: dict[str, list[dict]]) -> None:
    rows = registry[preset]
    by_tier = {t: {r["net_sha256"] for r in rows if r["split"] == t} for t in networks.TIERS}
    for a in networks.TIERS:
        for b in networks.TIERS:
            if a < b:
                assert not by_tier[a] & by_tier[b], (preset, a, b)
    networks.check_tiers_disjoint(rows, preset)


def test_the_registry_is_what_the_generators_make(registry: dict[str, list[dict]]) -> None:
    """A sample (one train and one test entry per family of the benchmark, one of the default suite)
    regenerated: a generator change without `attnimp scenarios networks --write` fails here."""
    picked = []
    for fam in sumo_scenarios.FAMILIES:
        for preset, split in (("benchmark", "train"), ("benchmark", "test"), ("default", "test")):
            picked.append(next(r for r in registry[preset] if r["family"] == fam and r["split"] == split))
    for r in picked:
        assert networks.network_sha256(r["family"], r["seed"], r["density"]) == r["net_sha256"], r["name"]


def test_a_generated_folder_hashes_like_the_registry(tmp_path: Path, registry: dict[str, list[dict]]) -> None:
    row = next(r for r in registry["demo"] if r["family"] == "arterial")
    d = sumo_scenarios.generate("arterial", row["seed"], tmp_path / "a", end=60.0)
    assert networks.file_network_sha256(d / "arterial.net.xml") == row["net_sha256"]


def test_a_dataset_knows_the_network_of_each_of_its_runs(tmp_path: Path) -> None:
    from attnimp_sumo.scenes.dataset import run_network_sha256

    d = sumo_scenarios.generate("spider", 7, tmp_path / "s", end=60.0)
    run = tmp_path / "run"
    run.mkdir()
    (run / "scenario.toml").write_bytes((d / "scenario.toml").read_bytes())  # what simulate copies into a run
    assert run_network_sha256(run) == networks.file_network_sha256(d / "spider.net.xml") != ""


def test_no_shipped_checkpoint_was_trained_on_a_test_network(registry: dict[str, list[dict]]) -> None:
    recs = provenance.read_provenance()
    assert set(recs) == {p.stem for p in CHECKPOINTS.glob("*.pt")}
    pasubio = networks.file_network_sha256(
        Path(sumo_scenarios.__file__).parent / "data" / "bologna-pasubio" / "pasubio_buslanes.net.xml")
    tests = {r["net_sha256"]: (p, r["name"]) for p, rows in registry.items() for r in rows if r["split"] == "test"}
    for name, rec in recs.items():
        assert provenance.sha256_file(CHECKPOINTS / rec["file"]) == rec["sha256"], f"{name}: provenance is stale"
        seen = set(rec["training_networks"]) | set(rec["validation_networks"])
        assert pasubio not in seen, name
        assert not seen & set(tests), (name, [tests[h] for h in seen & set(tests)][:3])


def test_tiers_sharing_a_network_are_refused_naming_both_runs() -> None:
    rows = [{"name": "grid-s1", "split": "train", "net_sha256": "a" * 64},
            {"name": "rand-s1", "split": "test", "net_sha256": "b" * 64},
            {"name": "grid-s9", "split": "test", "net_sha256": "a" * 64}]
    with pytest.raises(ValueError, match="test run grid-s9 has the network of train run grid-s1") as e:
        networks.check_tiers_disjoint(rows)
    assert "\n" not in str(e.value)


def _study(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "study.toml"
    p.write_text('[study]\nsuite_preset = ""\npasubio = false\ncheckpoints = ["lanegcn"]\n' + body)
    return p


def test_a_study_testing_on_its_own_training_map_is_refused_before_anything_runs(tmp_path: Path) -> None:
    d = sumo_scenarios.generate("rand", 3, tmp_path / "rand-map", end=60.0)
    cfg = _study(tmp_path, f'''
[[study.scenario]]
name = "mine-train"
path = "{d}"
split = "train"

[[study.scenario]]
name = "mine-test"
path = "{d}"
split = "test"
''')
    with pytest.raises(ValueError, match="test run mine-test has the network of train run mine-train"):
        check_networks(load_study(cfg))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rand-map", "study.toml"]


def test_a_study_on_a_map_a_checkpoint_was_trained_on_is_refused(tmp_path: Path) -> None:
    d = sumo_scenarios.generate("arterial", 4, tmp_path / "art", end=60.0)
    fake = tmp_path / "mine.pt"
    fake.write_bytes(b"not a real checkpoint, only its bytes are hashed")
    rec = {"format": "attnimp-provenance", "version": 1, "checkpoints": {"mine": {
        "file": "mine.pt", "sha256": provenance.sha256_file(fake), "validation_networks": [],
        "training_networks": [networks.file_network_sha256(d / "arterial.net.xml")]}}}
    prov = tmp_path / "PROVENANCE.json"
    prov.write_text(json.dumps(rec))
    runs = [{"name": "art-s4", "split": "test", "net_sha256": networks.file_network_sha256(d / "arterial.net.xml")}]
    (clash,) = provenance.network_clashes(runs, [fake], prov)
    assert "test run art-s4 runs on a network checkpoint mine" in clash
    assert provenance.network_clashes(runs, [CHECKPOINTS / "lanegcn.pt"], prov) == []


def test_a_rerun_with_another_checkpoint_file_than_the_recorded_one_is_refused() -> None:
    with pytest.raises(ValueError, match="checkpoint lanegcn was recorded with sha256 aaaaaaaaaaaa… but the file "
                                         "given now has sha256 bbbbbbbbbbbb…"):
        provenance.check_recorded_checkpoints({"lanegcn": "a" * 64}, {"lanegcn": "b" * 64}, "study")
    provenance.check_recorded_checkpoints({"lanegcn": "a" * 64}, {"lanegcn": "a" * 64, "other": "c" * 64}, "s")
