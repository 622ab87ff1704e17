"""The report page opened in a real browser (Debian's chromium, headless): every figure loads.

CI installs chromium (.ci/run); locally the test skips, saying why, only when chromium is absent.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from analysis.report import build_report
from analysis.synthetic import write_synthetic
from attnimp_sumo.common.config import ReportConfig

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

# Appended to a copy of the page: after load, write how many <img> decoded with a real size.
CHECK = """
<script>
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var bad = imgs.filter(function (im) { return !(im.complete && im.naturalWidth > 0 && im.naturalHeight > 0); });
  var out = document.createElement("pre");
  out.id = "imgcheck";
  out.textContent = "IMGCHECK loaded=" + (imgs.length - bad.length) + " total=" + imgs.length +
      " bad=" + bad.map(function (im) { return im.alt; }).join("|") + " END";
  document.body.appendChild(out);
});
</script>
"""


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed here (apt-get install -y chromium); "
                                             "CI installs it in .ci/run")
def test_every_figure_of_the_report_loads_in_headless_chromium(tmp_path):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=24, seed=7)
    index = build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=2))
    n_img = index.read_text(encoding="utf-8").count("<img ")
    assert n_img >= 7
    page = index.read_text(encoding="utf-8").replace("</body>", CHECK + "</body>")
    probe = tmp_path / "probe.html"
    probe.write_text(page, encoding="utf-8")
    profile = tmp_path / "chromium-profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
           "--disable-extensions", f"--user-data-dir={profile}", "--virtual-time-budget=10000",
           "--dump-dom", probe.as_uri()]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    m = re.search(r"IMGCHECK loaded=(\d+) total=(\d+) bad=(.*?) END", res.stdout)
    assert m, f"chromium did not run the check (exit {res.returncode}): {res.stderr[-800:]}"
    loaded, total, bad = int(m.group(1)), int(m.group(2)), m.group(3)
    assert total == n_img
    assert loaded == total, f"figures that did not load: {bad}"
    assert Path(index).is_file()
