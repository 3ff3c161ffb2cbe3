"""The report opened in headless Chromium: every image decoded, the 3-D views drawn (with WebGL,
and on a 2-D canvas without it), turned by a drag and recoloured by their buttons, no console
error, no request other than the file itself and its data: URIs.

Drives Chromium over the DevTools protocol on a pipe (`--remote-debugging-pipe`: JSON messages
separated by NUL bytes on file descriptors 3 and 4), stdlib only. Set KIDMESH_REPORT_SCREENSHOT
to a path to keep a full-page screenshot of the report.
"""
import base64
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from report_fixtures import shared_report

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).is_file(),
                                reason="headless Chromium not installed (/usr/bin/chromium; "
                                       "Debian package 'chromium')")


class DevTools:
    """A minimal DevTools-protocol client over Chromium's debugging pipe."""

    def __init__(self, profile: Path, timeout_s: float = 60.0, extra_flags: tuple[str, ...] = ()):
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def plumbing():  # in the child: the pipe ends become fds 3 (read) and 4 (write)
            # copy first, so that neither dup2 clobbers the other end, and so that an end that
            # already is fd 3 or 4 still loses its close-on-exec flag (dup2 onto itself would not)
            read_end, write_end = os.dup(to_chrome_r), os.dup(from_chrome_w)
            os.dup2(read_end, 3)
            os.dup2(write_end, 4)

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--disable-extensions", "--hide-scrollbars", f"--user-data-dir={profile}", "--remote-debugging-pipe",
             *extra_flags, "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            close_fds=False, preexec_fn=plumbing)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self.deadline = time.monotonic() + timeout_s
        self.events: list[dict] = []
        self._buffer = b""
        self._next_id = 0

    def _read_message(self) -> dict:
        while b"\0" not in self._buffer:
            remaining = self.deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("Chromium did not answer in time")
            ready, _, _ = select.select([self._from_chrome], [], [], remaining)
            if ready:
                chunk = os.read(self._from_chrome, 1 << 20)
                if not chunk:
                    raise RuntimeError("Chromium closed the debugging pipe")
                self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self._next_id += 1
        request = {"id": self._next_id, "method": method, "params": params}
        if session:
            request["sessionId"] = session
        os.write(self._to_chrome, json.dumps(request).encode() + b"\0")
        while True:
            message = self._read_message()
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def wait_for(self, method: str) -> dict:
        for event in self.events:
            if event.get("method") == method:
                return event
        while True:
            message = self._read_message()
            self.events.append(message)
            if message.get("method") == method:
                return message

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_chrome)
        os.close(self._from_chrome)


def test_report_renders_in_chromium(tmp_path):
    report = shared_report()
    url = report.resolve().as_uri()
    chrome = DevTools(tmp_path / "profile")
    try:
        target = chrome.call("Target.createTarget", url="about:blank")["targetId"]
        session = chrome.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            chrome.call(f"{domain}.enable", session)
        chrome.call("Emulation.setDeviceMetricsOverride", session, width=1280, height=900,
                    deviceScaleFactor=1, mobile=False)
        chrome.call("Page.navigate", session, url=url)
        chrome.wait_for("Page.loadEventFired")
        state = chrome.call("Runtime.evaluate", session, returnByValue=True, expression=(
            "JSON.stringify({images: Array.from(document.images).map(i => [i.complete, i.naturalWidth, "
            "i.naturalHeight, i.alt]), title: document.title, height: document.documentElement.scrollHeight, "
            "tables: document.querySelectorAll('table').length})"))
        shot = chrome.call("Page.captureScreenshot", session, format="png", captureBeyondViewport=True)
    finally:
        chrome.close()
    page = json.loads(state["result"]["value"])
    assert page["title"] == "KidMesh urodynamic report: P001"
    assert len(page["images"]) == 14
    not_loaded = [alt for complete, w, h, alt in page["images"] if not (complete and w > 0 and h > 0)]
    assert not not_loaded, f"images that did not load: {not_loaded}"
    assert page["tables"] >= 6
    errors = [e for e in chrome.events if (e.get("method") == "Runtime.consoleAPICalled"
                                          and e["params"].get("type") in ("error", "assert"))
              or e.get("method") == "Runtime.exceptionThrown"
              or (e.get("method") == "Log.entryAdded" and e["params"]["entry"].get("level") == "error")]
    assert not errors, errors
    requests = [e["params"]["request"]["url"] for e in chrome.events if e.get("method") == "Network.requestWillBeSent"]
    external = [u for u in requests if not (u == url or u.startswith("data:"))]
    assert not external, f"the report requested {external}"
    assert not [e for e in chrome.events if e.get("method") == "Network.loadingFailed"]
    png = base64.b64decode(shot["data"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(png[16:20], "big") == 1280
    assert int.from_bytes(png[20:24], "big") >= 3000  # the whole page, not one screen
    keep = os.environ.get("KIDMESH_REPORT_SCREENSHOT")
    if keep:
        Path(keep).write_bytes(png)


# The pixels of every 3-D view once each has drawn a frame: the share of non-white pixels and a
# hash of the image, per canvas.
_VIEW_PIXELS = """
new Promise(function (resolve) {
  function pixels() {
    return JSON.stringify(Array.from(document.querySelectorAll('canvas.view3d')).map(function (c) {
      var copy = document.createElement('canvas');
      copy.width = c.width; copy.height = c.height;
      var ctx = copy.getContext('2d');
      ctx.drawImage(c, 0, 0);
      var d = ctx.getImageData(0, 0, c.width, c.height).data, coloured = 0, hash = 0;
      for (var i = 0; i < d.length; i += 4) {
        if (d[i] < 235 || d[i + 1] < 235 || d[i + 2] < 235) { coloured++; }
        hash = (hash * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) | 0;
      }
      return {stage: c.dataset.stage, renderer: c.dataset.renderer, frames: +(c.dataset.frames || 0),
              coloured: coloured / (c.width * c.height), hash: hash};
    }));
  }
  var seen = -1;
  function check() {
    var canvases = Array.from(document.querySelectorAll('canvas.view3d'));
    var frames = canvases.map(function (c) { return +(c.dataset.frames || 0); }).reduce(function (a, b) { return a + b; }, 0);
    if (canvases.length && canvases.every(function (c) { return +(c.dataset.frames || 0) >= 1; }) && frames === seen) {
      resolve(pixels());
    } else { seen = frames; setTimeout(check, 100); }
  }
  check();
})
"""


def _views(chrome, session) -> list[dict]:
    state = chrome.call("Runtime.evaluate", session, expression=_VIEW_PIXELS, awaitPromise=True, returnByValue=True)
    return json.loads(state["result"]["value"])


def _console_errors(chrome) -> list[dict]:
    return [e for e in chrome.events if (e.get("method") == "Runtime.consoleAPICalled"
                                        and e["params"].get("type") in ("error", "assert"))
            or e.get("method") == "Runtime.exceptionThrown"
            or (e.get("method") == "Log.entryAdded" and e["params"]["entry"].get("level") == "error")]


def _open_report(chrome, url: str) -> str:
    target = chrome.call("Target.createTarget", url="about:blank")["targetId"]
    session = chrome.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
    for domain in ("Page", "Runtime", "Log", "Network"):
        chrome.call(f"{domain}.enable", session)
    chrome.call("Emulation.setDeviceMetricsOverride", session, width=1280, height=900, deviceScaleFactor=1,
                mobile=False)
    chrome.call("Page.navigate", session, url=url)
    chrome.wait_for("Page.loadEventFired")
    return session


def test_the_3d_views_render_turn_and_recolour_in_chromium(tmp_path):
    report = shared_report()
    url = report.resolve().as_uri()
    chrome = DevTools(tmp_path / "profile")
    try:
        session = _open_report(chrome, url)
        first = _views(chrome, session)
        box = json.loads(chrome.call("Runtime.evaluate", session, returnByValue=True, expression=(
            "(function () { var c = document.getElementById('view3d-pre'); c.scrollIntoView(); "
            "var r = c.getBoundingClientRect(); return JSON.stringify([r.left + r.width / 2, r.top + r.height / 2]); })()"
        ))["result"]["value"])
        x, y = box
        chrome.call("Input.dispatchMouseEvent", session, type="mousePressed", x=x, y=y, button="left", clickCount=1)
        chrome.call("Input.dispatchMouseEvent", session, type="mouseMoved", x=x + 120, y=y + 40, button="left",
                    buttons=1)
        chrome.call("Input.dispatchMouseEvent", session, type="mouseReleased", x=x + 120, y=y + 40, button="left",
                    clickCount=1)
        turned = _views(chrome, session)
        chrome.call("Runtime.evaluate", session,
                    expression="document.querySelector('[data-view3d-field=pressure]').click()")
        recoloured = _views(chrome, session)
    finally:
        chrome.close()
    assert [v["stage"] for v in first] == ["pre", "post"]
    for view in first:
        assert view["renderer"] == "webgl"
        assert view["coloured"] > 0.02, view          # a surface was drawn, not a blank canvas
    assert turned[0]["hash"] != first[0]["hash"] and turned[0]["frames"] > first[0]["frames"]
    assert turned[1]["hash"] == first[1]["hash"]       # only the dragged view turned
    assert all(r["hash"] != t["hash"] for r, t in zip(recoloured, turned))
    assert not _console_errors(chrome), _console_errors(chrome)
    requests = [e["params"]["request"]["url"] for e in chrome.events if e.get("method") == "Network.requestWillBeSent"]
    assert all(u == url or u.startswith("data:") for u in requests), requests


def test_the_3d_views_draw_without_webgl(tmp_path):
    report = shared_report()
    chrome = DevTools(tmp_path / "profile", extra_flags=("--disable-webgl",))
    try:
        session = _open_report(chrome, report.resolve().as_uri())
        views = _views(chrome, session)
    finally:
        chrome.close()
    assert [v["renderer"] for v in views] == ["2d", "2d"]
    assert all(v["coloured"] > 0.02 for v in views), views
    assert not _console_errors(chrome), _console_errors(chrome)
