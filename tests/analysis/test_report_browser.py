"""The report page opened in a real browser (Debian's chromium, headless): every figure loads, the page
loads with no error (script errors, failed images and console errors, caught by the page's own hook into
#page-errors and by chromium's console log), and the first figure is in the first screen (1280 x 800).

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


SKIP = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed here (apt-get install -y chromium); "
                                                  "CI installs it in .ci/run")

# Appended to a copy of the page: after load, where the first figure and the three sentences are.
SCREEN = """
<script>
window.addEventListener("load", function () {
  var img = document.querySelector("#headline-figure img");
  var r = img ? img.getBoundingClientRect() : {top: -1, bottom: -1, width: -1};
  var ans = document.querySelector("p.answer");
  var a = ans ? ans.getBoundingClientRect() : {top: -1, bottom: -1};
  var out = document.createElement("pre");
  out.textContent = "SCREEN top=" + r.top + " bottom=" + r.bottom + " width=" + r.width +
      " first=" + (document.images.length > 0 && document.images[0] === img) +
      " answer_top=" + a.top + " answer_bottom=" + a.bottom + " END";
  document.body.appendChild(out);
});
</script>
"""


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("browser")
    sp, cd, _ = write_synthetic(tmp / "in", n_scenes=24, seed=7)
    return build_report([sp], [cd], tmp / "rep", ReportConfig(bootstrap=50, gallery=2))


def _chromium(page: str, tmp_path: Path, name: str, *extra: str) -> subprocess.CompletedProcess:
    """Open ``page`` (HTML text) in headless chromium with a 1280 x 800 window; stdout = the DOM after load,
    stderr = chromium's log, the page's console messages included."""
    probe = tmp_path / f"{name}.html"
    probe.write_text(page, encoding="utf-8")
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
           "--disable-extensions", f"--user-data-dir={tmp_path / f'profile-{name}'}", "--virtual-time-budget=10000",
           "--window-size=1280,800", *extra, "--dump-dom", probe.as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


def _console(stderr: str) -> list[str]:
    """The page's console messages and uncaught errors in chromium's log."""
    return [ln for ln in stderr.splitlines() if ":CONSOLE" in ln or "Uncaught" in ln]


@SKIP
def test_every_figure_of_the_report_loads_in_headless_chromium(report, tmp_path):
    n_img = report.read_text(encoding="utf-8").count("<img ")
    assert n_img >= 7
    res = _chromium(report.read_text(encoding="utf-8").replace("</body>", CHECK + "</body>"), tmp_path, "imgs")
    m = re.search(r"IMGCHECK loaded=(\d+) total=(\d+) bad=(.*?) END", res.stdout)
    assert m, f"chromium did not run the check (exit {res.returncode}): {res.stderr[-800:]}"
    loaded, total, bad = int(m.group(1)), int(m.group(2)), m.group(3)
    assert total == n_img
    assert loaded == total, f"figures that did not load: {bad}"
    assert Path(report).is_file()


@SKIP
def test_the_page_loads_with_no_error_and_the_first_figure_is_in_the_first_screen(report, tmp_path):
    page = report.read_text(encoding="utf-8")
    res = _chromium(page.replace("</body>", SCREEN + "</body>"), tmp_path, "screen", "--enable-logging=stderr", "--v=0")
    m = re.search(r"SCREEN top=([-\d.]+) bottom=([-\d.]+) width=([-\d.]+) first=(\w+) answer_top=([-\d.]+) "
                  r"answer_bottom=([-\d.]+) END", res.stdout)
    assert m, f"chromium did not run the check (exit {res.returncode}): {res.stderr[-800:]}"
    top, bottom, width, first, a_top, a_bottom = (float(m.group(1)), float(m.group(2)), float(m.group(3)),
                                                  m.group(4), float(m.group(5)), float(m.group(6)))
    # no error: the page's hook wrote none into #page-errors, and chromium logged no console message
    errs = re.search(r'<pre id="page-errors"[^>]*>(.*?)</pre>', res.stdout, re.S)
    assert errs and errs.group(1) == "PAGE-ERRORS 0 END", errs.group(1) if errs else res.stdout[:500]
    assert _console(res.stderr) == []
    # the first screen: the three sentences, then the headline figure, the page's first image
    assert first == "true"
    assert 0 < a_top < a_bottom <= top
    assert 0 < top < 800, f"the headline figure starts at {top} px"
    assert bottom <= 800, f"the headline figure ends at {bottom} px, below the first screen"
    assert width > 900


@SKIP
def test_the_error_checks_do_see_errors(report, tmp_path):
    # the same page with a script error and an image that does not decode: both are caught
    page = report.read_text(encoding="utf-8").replace(
        "</body>", '<img src="data:image/png;base64,AAAA" alt="broken probe"><script>notAFunctionOfThePage();</script></body>')
    res = _chromium(page, tmp_path, "broken", "--enable-logging=stderr", "--v=0")
    errs = re.search(r'<pre id="page-errors"[^>]*>(.*?)</pre>', res.stdout, re.S)
    assert errs, res.stdout[:500]
    assert errs.group(1).startswith("PAGE-ERRORS 2: ")
    assert "notAFunctionOfThePage" in errs.group(1) and "failed to load IMG broken probe" in errs.group(1)
    assert any("Uncaught" in ln and "notAFunctionOfThePage" in ln for ln in _console(res.stderr))
