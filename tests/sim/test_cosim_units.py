"""Co-simulation pieces without SUMO or torch: the [importance] section is checked when the config is read
and reaches the scorer process as the same ImportanceConfig, the scorer pipe's and the holders' frames
(common/pipe.py) are read in whatever chunks they arrive, a holder's missing or garbled reply is an error."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from attnimp_sumo.common.config import (
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    ImportanceConfig,
    RecordConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
    from_dict,
    to_dict,
)
from attnimp_sumo.common.pipe import FrameReader, encode
from attnimp_sumo.sim.cosim import holders as hd
from attnimp_sumo.sim.cosim.settings import CosimSettings


def _cosim_args(tmp_path, config_text: str) -> argparse.Namespace:
    from attnimp_sumo.cli import cosim as cli_cosim

    cfg = tmp_path / "c.toml"
    cfg.write_text(config_text)
    parser = argparse.ArgumentParser()
    cli_cosim.register(parser.add_subparsers())
    return parser.parse_args(["cosim", str(tmp_path), "--checkpoint", "none.pt", "--out", str(tmp_path / "o"),
                              "--config", str(cfg)])


def test_the_importance_section_is_checked_when_the_config_is_read(tmp_path):
    from attnimp_sumo.cli.cosim import settings_from

    st = settings_from(_cosim_args(tmp_path, "[importance]\nsaliency_probes = 2\n"))
    assert st.importance == ImportanceConfig(saliency_probes=2)
    with pytest.raises(ValueError, match=r"importance: unknown key\(s\) \['saliency_probe'\]"):
        settings_from(_cosim_args(tmp_path, "[importance]\nsaliency_probe = 2\n"))
    with pytest.raises(ValueError, match="importance.removal_method"):
        settings_from(_cosim_args(tmp_path, '[importance]\nremoval_method = "both"\n'))


def test_cosim_settings_take_an_importance_config_not_a_dict():
    parts = (SimConfig(), HorizonConfig(), SceneConfig(), SamplingConfig(), CounterfactualConfig(), RecordConfig(),
             CosimConfig())
    with pytest.raises(TypeError, match="ImportanceConfig"):
        CosimSettings(*parts, {"saliency_probes": 2}, RunnerConfig())
    st = CosimSettings(*parts, ImportanceConfig(seed=3), RunnerConfig())
    # what the client passes as --importance and the scorer process rebuilds
    assert from_dict(ImportanceConfig, json.loads(json.dumps(to_dict(st.importance))), "importance") == st.importance


def test_the_scorer_process_answers_a_bad_importance_with_one_fatal_frame():
    p = subprocess.run([sys.executable, "-m", "attnimp_sumo.model.scorer_process", "--checkpoint", "none.pt",
                        "--importance", json.dumps({"bogus": 1})], capture_output=True, timeout=60, check=False)
    assert p.returncode == 2
    (msg,) = FrameReader().feed(p.stdout)
    assert msg[0] == "fatal" and "unknown key(s) ['bogus']" in msg[2] and "\n" not in msg[2]


def test_frames_are_read_in_any_chunks():
    data = b"".join(encode(m) for m in (("ready", {"names": ["a"]}), ("scores", 0, b"x" * 1000, 0.5), None))
    for size in (1, 7, 100, len(data)):
        r = FrameReader()
        got = [m for i in range(0, len(data), size) for m in r.feed(data[i:i + size])]
        assert got == [("ready", {"names": ["a"]}), ("scores", 0, b"x" * 1000, 0.5), None]


def test_a_holder_reply_is_one_frame_and_a_missing_or_garbled_one_is_an_error():
    h = hd.Holder(k0=600, pid=0, cmd_w=-1, res_r=-1)
    frame = encode(("ok", ["outcome"], 1.5))
    for i in range(0, len(frame), 5):
        h.take(frame[i:i + 5])
    assert hd.reply_of(h) == ("ok", ["outcome"], 1.5)
    assert hd.reply_of(hd.Holder(600, 0, -1, -1)) == ("error", "the holder died", 0.0)
    bad = hd.Holder(600, 0, -1, -1)
    bad.take(encode(("ok", [], 0.0))[:12])  # the holder died while writing its reply
    assert hd.reply_of(bad) == ("error", "the holder died", 0.0)
    garbled = hd.Holder(600, 0, -1, -1)
    garbled.take((3).to_bytes(8, "little") + b"abc")  # a whole frame that is not a pickle
    kind, text, _ = hd.reply_of(garbled)
    assert kind == "error" and text.startswith("unreadable holder reply")
