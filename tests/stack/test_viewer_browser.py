"""The map viewer in a real browser: the stack as processes (as ``fusemap up`` runs it), a small
synthetic job, and the page opened in headless Chromium (Debian's ``chromium``; the Makefile
installs it), driven over the Chrome DevTools protocol on a pipe (``--remote-debugging-pipe``,
no extra package). The page draws as many objects as the API lists, a class filter and the
minimum probability change that number as the API's filters do, the ground truth toggle tells
matched, missed and false-positive objects apart, a click shows where an object came from, a
live job's map arrives through server-sent events while it runs, nothing is fetched from
anywhere but the API, and a screenshot is saved.

    python -m tests.stack.test_viewer_browser URL OUT.png    # a screenshot of a running viewer
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from tests.conftest import wait_state
from tests.waiting import wait_until

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
SIZE = (1400, 900)


def chromium_binary() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


def _high(fd: int) -> int:
    """The same pipe end on a descriptor above 9, so moving the ends to 3 and 4 cannot clobber one."""
    import fcntl
    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


class Browser:
    """Headless Chromium with one page, spoken to over the DevTools protocol on fds 3 and 4."""

    def __init__(self, binary: str, size=SIZE):
        self.profile = tempfile.mkdtemp(prefix="fusemap-chromium-")
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()
        to_chrome_r, from_chrome_w = _high(to_chrome_r), _high(from_chrome_w)
        args = ["--headless=new", "--remote-debugging-pipe", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                f"--window-size={size[0]},{size[1]}", f"--user-data-dir={self.profile}", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--mute-audio", "--hide-scrollbars", "about:blank"]
        # a trampoline puts the pipe ends on fds 3 (commands in) and 4 (replies out), then runs Chromium
        trampoline = ("import os, sys; r, w = int(sys.argv[1]), int(sys.argv[2]); os.dup2(r, 3); os.dup2(w, 4); "
                      "os.close(r); os.close(w); os.execv(sys.argv[3], sys.argv[3:])")
        self.log = Path(self.profile) / "chromium.log"
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen([sys.executable, "-c", trampoline, str(to_chrome_r), str(from_chrome_w), binary,
                                          *args], pass_fds=(to_chrome_r, from_chrome_w),
                                         stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._next_id = 0
        self._replies: dict[int, dict] = {}
        self.events: list[dict] = []
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Network"):
            self.call(f"{domain}.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride", session=True, width=size[0], height=size[1],
                  deviceScaleFactor=1, mobile=False)

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_chrome, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self._cv:
                    self._cv.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                with self._cv:
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                    self._cv.notify_all()

    def call(self, method: str, session: bool = False, timeout: float = 60.0, **params) -> dict:
        with self._cv:
            self._next_id += 1
            ident = self._next_id
        msg = {"id": ident, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        with self._cv:
            while ident not in self._replies:
                if time.monotonic() > end or self.proc.poll() is not None:
                    tail = self.log.read_text(errors="replace")[-2000:] if self.log.is_file() else ""
                    raise TimeoutError(f"no reply to {method} (chromium exit status {self.proc.poll()}): {tail}")
                self._cv.wait(0.2)
            reply = self._replies.pop(ident)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", session=True, url=url)

    def js(self, expression: str):
        """The value of a JavaScript expression in the page (promises awaited)."""
        r = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression!r} threw: {r['exceptionDetails'].get('exception', {}).get('description')}")
        return r["result"].get("value")

    def wait(self, expression: str, timeout: float = 60.0, every: float = 0.25):
        """Wait until ``expression`` is truthy in the page; its value (AssertionError naming the
        expression and its last value after ``timeout`` seconds)."""
        def value():
            try:
                return self.js(expression)
            except RuntimeError:                 # the page is not there yet
                return None

        return wait_until(value, timeout, interval=every, what=repr(expression))

    def screenshot(self, path) -> bytes:
        png = base64.b64decode(self.call("Page.captureScreenshot", session=True, format="png")["data"])
        Path(path).write_bytes(png)
        return png

    def requested_urls(self) -> list[str]:
        with self._cv:
            return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]

    def exceptions(self) -> list[str]:
        with self._cv:
            return [json.dumps(e["params"]["exceptionDetails"])[:500] for e in self.events
                    if e.get("method") == "Runtime.exceptionThrown"]

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=5)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        for fd in (self._to_chrome, self._from_chrome):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)


# the share of the viewport's pixels that are not the scene's background: the boxes were drawn
# resolves once the page has drawn two more animation frames: its render loop has drawn what it holds
NEXT_FRAMES = "new Promise(done => requestAnimationFrame(() => requestAnimationFrame(() => done(true))))"

PAINTED = """(() => {
  const c = document.querySelector('#viewport canvas');
  const w = 320, h = Math.round(320 * c.height / c.width);
  const t = document.createElement('canvas'); t.width = w; t.height = h;
  const g = t.getContext('2d'); g.drawImage(c, 0, 0, w, h);
  const d = g.getImageData(0, 0, w, h).data; let n = 0;
  for (let i = 0; i < d.length; i += 4)
    if (Math.abs(d[i] - 0x1b) + Math.abs(d[i + 1] - 0x1e) + Math.abs(d[i + 2] - 0x24) > 40) n++;
  return n / (w * h);
})()"""


# -- the tests ------------------------------------------------------------------------------------
pytestmark = pytest.mark.slow
SOURCE = {"source": "office:5", "mode": "fused+propsel", "options": {"frames": 8, "size": "320x240", "time": "day"}}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    from tests.stack.conftest import started_stack

    with started_stack(tmp_path_factory.mktemp("viewer-stack")) as s:
        yield s



@pytest.fixture(scope="module")
def browser():
    binary = chromium_binary()
    if binary is None:
        pytest.fail("no chromium on PATH: `make test` installs Debian's chromium (apt-get install chromium)")
    b = Browser(binary)
    yield b
    b.close()


@pytest.fixture(scope="module")
def job(api):
    r = api.post("/jobs", json=SOURCE)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    state = wait_state(api, job, timeout=600)
    assert state["state"] == "completed", state
    return job


def open_viewer(browser, stack, job: str, extra: str = "") -> None:
    browser.goto(f"{stack.url}/viewer?job={job}{extra}")
    browser.wait(f"window.fusemapViewer && fusemapViewer.jobId === {json.dumps(job)} && fusemapViewer.ready", 60)


def test_the_page_draws_the_apis_objects_filters_them_and_saves_a_screenshot(stack, api, browser, job, tmp_path):
    objects = api.get(f"/jobs/{job}/map/objects").json()
    n = objects["count"]
    assert n >= 3, objects
    assert "viewer" in api.get("/").text                                 # the landing page links the viewer
    open_viewer(browser, stack, job)
    assert browser.js("fusemapViewer.webgl") is True
    assert browser.js("fusemapViewer.drawn") == n == browser.js("+document.getElementById('viewport').dataset.drawnObjects")
    browser.wait("fusemapViewer.frameAll() || true")
    assert browser.wait(PAINTED) > 0.01                                  # WebGL drew the boxes

    # a class filter, through the page's own select: the API's count for that class
    classes = [o["class"] for o in objects["objects"]]
    cls = max(set(classes), key=lambda c: (classes.count(c), c))
    want = api.get(f"/jobs/{job}/map/objects", params={"class": cls}).json()["count"]
    assert 1 <= want < n
    options = browser.js("[...document.querySelectorAll('#class-filter option')].map(o => o.value)")
    assert cls in options and "" in options
    browser.js(f"(() => {{ const s = document.getElementById('class-filter'); s.value = {json.dumps(cls)};"
               " s.dispatchEvent(new Event('change')); })()")
    assert browser.js("fusemapViewer.drawn") == want
    assert browser.js("+document.getElementById('viewport').dataset.drawnObjects") == want

    # the minimum probability slider, with every class again
    probs = sorted(o["probability"] for o in objects["objects"])
    steps = [round(0.05 * k, 2) for k in range(1, 20)]            # the slider's own values (step 0.05)
    threshold = next(t for t in steps if t > probs[len(probs) // 2] or t > probs[-1] - 0.05)
    expected = sum(p >= threshold for p in probs)
    browser.js("(() => { const s = document.getElementById('class-filter'); s.value = '';"
               " s.dispatchEvent(new Event('change'));"
               f" const r = document.getElementById('min-prob'); r.value = '{threshold}';"
               " r.dispatchEvent(new Event('input')); })()")
    assert 0 < browser.js("fusemapViewer.drawn") == expected < n
    browser.js("fusemapViewer.setFilter({cls: '', minProb: 0})")
    assert browser.js("fusemapViewer.drawn") == n

    # progress and OMQ as the API has them
    ev = api.get(f"/jobs/{job}/evaluation").json()
    assert browser.wait("document.getElementById('scores').textContent").startswith(f"OMQ {ev['OMQ']:.3f}")
    assert "8 of 8 frames fused" in browser.js("document.getElementById('progress-text').textContent")

    shot = tmp_path / "viewer.png"
    png = browser.screenshot(shot)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    print("screenshot", shot)

    assert not browser.exceptions()
    foreign = [u for u in browser.requested_urls() if not u.startswith(stack.url) and not u.startswith("data:")
               and u != "about:blank"]
    assert not foreign, foreign                                          # nothing from a CDN


def test_ground_truth_toggle_and_provenance_of_a_clicked_object(stack, api, browser, job, tmp_path):
    open_viewer(browser, stack, job)
    ev = api.get(f"/jobs/{job}/evaluation/objects").json()
    assert browser.js("document.getElementById('show-gt').disabled") is False
    browser.js("document.getElementById('show-gt').click()")
    legend = browser.wait("document.getElementById('legend').textContent.includes('missed') &&"
                          " document.getElementById('legend').textContent")
    missed = sum(g["status"] == "missed" for g in ev["ground_truth"])
    matched = sum(g["status"] == "matched" for g in ev["ground_truth"])
    fps = sum(o["status"] == "false_positive" for o in ev["objects"])
    assert f"matched {matched}" in legend and f"missed {missed}" in legend and f"false positive {fps}" in legend
    assert matched == ev["TP"] and missed == ev["FN"] and fps == ev["FP"]
    browser.screenshot(tmp_path / "viewer-ground-truth.png")

    # a real mouse click on an object's centre selects an object there; the panel shows its
    # frames and branches as the API has them, and the view joins each of those cameras to it
    objects = api.get(f"/jobs/{job}/map/objects").json()["objects"]
    target = max(objects, key=lambda o: o["extent"][0] * o["extent"][1] * o["extent"][2])
    at = browser.js(f"fusemapViewer.screenOf({target['id']})")
    assert at is not None, "the largest object is outside the view"
    for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
        browser.call("Input.dispatchMouseEvent", session=True, type=kind, x=at["x"], y=at["y"], button="left",
                     clickCount=0 if kind == "mouseMoved" else 1)
    picked = browser.wait("fusemapViewer.selected")
    assert picked in {o["id"] for o in objects}
    detail = browser.wait("document.getElementById('detail').textContent.includes('seen by') &&"
                          " document.getElementById('detail').textContent")
    one = api.get(f"/jobs/{job}/map/objects/{picked}").json()
    prov = one["provenance"]
    counts = prov["branch_counts"]
    assert sum(counts.values()) == one["observations"] >= 1
    assert all(f"{b} {counts[b]}" in detail for b in ("2d", "3d", "both"))
    assert all(str(s["seq"]) in detail for s in prov["sightings"])
    assert f"frames {one['first_seq']}–{one['last_seq']}" in detail
    lines = {(s["seq"], s["branch"]) for s in prov["sightings"]}       # one line per camera and branch
    assert browser.wait("fusemapViewer.sightLines") == len(lines)
    browser.screenshot(tmp_path / "viewer-selected.png")
    browser.js("document.getElementById('show-gt').click(); fusemapViewer.select(null)")


def test_a_live_job_updates_the_page_while_it_runs(stack, api, browser):
    from fusemap.runtime.bridge import LiveBridge
    from fusemap.runtime.bus import open_session, wait_for
    from fusemap.runtime.stack import stack_bus
    from fusemap.runtime.wire import frame_message
    from fusemap.sim.world import World

    created = api.post("/jobs", json={"source": "live", "mode": "fused+propsel"}).json()
    job = created["id"]
    assert wait_for(lambda: api.get(f"/jobs/{job}").json()["state"] == "running", 10)
    bridge = open_session(stack_bus(stack.router, "bridge"))             # a robot bridge's login
    live = LiveBridge(bridge, job, created["bridge_token"])
    try:
        open_viewer(browser, stack, job)
        assert browser.js("fusemapViewer.drawn") == 0
        n = 0
        for f in World.build("apartment:5", 0, "day").frames(5, 320, 240):
            live.send(frame_message(job, f))       # with the job's token; BLOCK, as a bridge must
            n += 1
        # the page hears the mapper's updates while the job runs: objects and camera poses arrive
        browser.wait("fusemapViewer.updates >= 3 && fusemapViewer.total > 0", 120)
        assert api.get(f"/jobs/{job}").json()["state"] == "running"
        assert browser.wait("fusemapViewer.poses") >= 3
        assert wait_for(lambda: api.get(f"/jobs/{job}").json()["frames"]["fused"] == n, 120)
        live.end(n)
        browser.wait("document.getElementById('job-state').textContent === 'completed'", 120)
    finally:
        bridge.close()
    browser.wait("fusemapViewer.ready")
    count = api.get(f"/jobs/{job}/map/objects").json()["count"]
    assert browser.wait(f"fusemapViewer.drawn === {count} && fusemapViewer.total === {count}", 30)
    assert browser.js("fusemapViewer.poses") == n == api.get(f"/jobs/{job}/trajectory").json()["count"]
    assert not browser.exceptions()


def main(argv: list[str]) -> int:
    """``URL OUT.png``: open a viewer URL, wait until it is ready, frame the map, save a screenshot."""
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    url, out = argv
    binary = chromium_binary()
    if binary is None:
        print("no chromium on PATH", file=sys.stderr)
        return 1
    b = Browser(binary)
    try:
        b.goto(url)
        b.wait("window.fusemapViewer && fusemapViewer.ready && fusemapViewer.settled", 120)
        b.js(NEXT_FRAMES)                                # the settled view drawn
        b.screenshot(out)
        print(f"{out}: {b.js('fusemapViewer.drawn')} objects drawn")
    finally:
        b.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
