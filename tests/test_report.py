"""report.html and compare.html: self-contained, interactive, and drawn in a real browser.

The browser tests open the pages in headless Chromium (Debian's ``chromium``, software GL
through SwiftShader), driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``,
no port, no extra package): every request the page makes is recorded (there must be none but
the page itself and inline ``data:``/``blob:`` URLs), and the screenshot must show the object
(pixels inside each 3D view that differ from the view's background). They skip when no
Chromium is installed (``scripts/setup.sh`` installs it).

``python tests/test_report.py PAGE.html OUT.png [WIDTH HEIGHT]`` takes a screenshot the same
way (used for docs/images/report.png and compare.png).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "p2v" / "examples" / "sample"
VIEW_BACKGROUND = (0xF3, 0xF4, 0xF6)  # viewer.js's default scene background


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _fd_above(fd: int, lowest: int) -> int:
    """A duplicate of ``fd`` numbered ``lowest`` or more (the original closed)."""
    import fcntl

    dup = fcntl.fcntl(fd, fcntl.F_DUPFD, lowest)
    os.close(fd)
    return dup


class Browser:
    """Headless Chromium over the DevTools protocol on a pipe (fd 3 in, fd 4 out, NUL-framed JSON)."""

    def __init__(self, executable: str, width: int = 1280, height: int = 900):
        self.width, self.height = width, height
        self.profile = tempfile.mkdtemp(prefix="p2v-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        to_browser_r, from_browser_w = (_fd_above(fd, 10) for fd in (to_browser_r, from_browser_w))  # clear of 3 and 4
        # The browser reads the pipe at fd 3 and writes at fd 4: bash moves the ends there and execs it (dash takes only fds 0-9).
        wire = f'exec "$@" 3<&{to_browser_r} 4>&{from_browser_w} {to_browser_r}<&- {from_browser_w}>&-'
        args = [
            "bash", "-c", wire, "bash", executable, "--headless", "--remote-debugging-pipe", "--no-sandbox", f"--user-data-dir={self.profile}",
            "--use-angle=swiftshader", "--use-gl=angle", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
            f"--window-size={width},{height}", "--hide-scrollbars", "--force-device-scale-factor=1", "--no-first-run",
            "--no-default-browser-check", "--disable-extensions", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--disable-dev-shm-usage", "--mute-audio", "about:blank",
        ]  # fmt: skip
        self.proc = subprocess.Popen(args, pass_fds=(to_browser_r, from_browser_w), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]

    def _read(self, timeout: float) -> dict:
        import select

        deadline = time.monotonic() + timeout
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise TimeoutError("no answer from chromium")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, timeout: float = 30.0, session: bool = False, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._read(timeout)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def page(self, method: str, **params) -> dict:
        return self.call(method, session=True, **params)

    def evaluate(self, expression: str):
        res = self.page("Runtime.evaluate", expression=expression, returnByValue=True)
        return res.get("result", {}).get("value")

    def open(self, path: Path, timeout: float = 30.0) -> dict:
        """Load a page, wait until its viewer says it is ready; returns window.p2vStatus."""
        self.page("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height, deviceScaleFactor=1, mobile=False)
        self.page("Network.enable")
        self.page("Page.enable")
        self.events.clear()
        self.page("Page.navigate", url=path.resolve().as_uri())
        deadline = time.monotonic() + timeout
        status = None
        while time.monotonic() < deadline:
            status = self.evaluate("window.p2vStatus && JSON.stringify(window.p2vStatus)")
            if status and json.loads(status)["ready"]:
                break
            time.sleep(0.2)
        else:
            raise TimeoutError(f"{path.name}: the viewer did not get ready in {timeout:g} s (status {status})")
        time.sleep(0.3)  # one more frame on screen
        return json.loads(status)

    def scroll_to_first_view(self) -> dict:
        """Scroll the first 3D view to the middle of the window; window.p2vStatus after the next frame."""
        frames = json.loads(self.evaluate("JSON.stringify(window.p2vStatus)"))["frames"]
        self.evaluate("document.querySelector('.view').scrollIntoView({block: 'center'}); window.scrollBy(0, 1); true")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            status = json.loads(self.evaluate("JSON.stringify(window.p2vStatus)"))
            if status["frames"] > frames:
                break
            time.sleep(0.1)
        time.sleep(0.3)
        return status

    def drag(self, x0: float, y0: float, x1: float, y1: float, steps: int = 8) -> None:
        """A left-button drag, as a user turns a view."""
        self.page("Input.dispatchMouseEvent", type="mouseMoved", x=x0, y=y0)
        self.page("Input.dispatchMouseEvent", type="mousePressed", x=x0, y=y0, button="left", buttons=1, clickCount=1)
        for k in range(1, steps + 1):
            x, y = x0 + (x1 - x0) * k / steps, y0 + (y1 - y0) * k / steps
            self.page("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="left", buttons=1)
        self.page("Input.dispatchMouseEvent", type="mouseReleased", x=x1, y=y1, button="left", buttons=0, clickCount=1)
        time.sleep(0.4)

    def requests(self) -> list[str]:
        return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        png = base64.b64decode(self.page("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def view_rects(self) -> list[dict]:
        js = "JSON.stringify([...document.querySelectorAll('.view')].map(e => e.getBoundingClientRect()))"
        return json.loads(self.evaluate(js))

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing anyway
            self.call("Browser.close", timeout=5)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_browser)
        os.close(self._from_browser)
        shutil.rmtree(self.profile, ignore_errors=True)


def object_fraction(shot: np.ndarray, rect: dict) -> float:
    """Fraction of a view's pixels (1 px border left out) that differ clearly from its background."""
    h, w = shot.shape[:2]
    x0, y0 = max(int(rect["left"]) + 2, 0), max(int(rect["top"]) + 2, 0)
    x1, y1 = min(int(rect["right"]) - 2, w), min(int(rect["bottom"]) - 2, h)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    crop = shot[y0:y1, x0:x1].astype(np.int32)
    diff = np.abs(crop - np.asarray(VIEW_BACKGROUND)).max(-1)
    return float((diff > 24).mean())


# --------------------------------------------------------------------------- fixtures


def _run_cli(argv: list[str]) -> None:
    from p2v.cli import main

    assert main(argv) == 0


@pytest.fixture(scope="module")
def pages(tmp_path_factory) -> dict[str, Path]:
    """report.html of a 3-view uncalibrated reconstruction and compare.html of three routes on
    the bundled example (3 objects, 1 and 2 views), plus a report with cameras and points."""
    import torch

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("report")
    tax, mid = "02691156", "2a330de180c2257ed4d1df2541045369"
    views = sorted((SAMPLE / "ShapeNetRendering" / tax / mid / "rendering").glob("*.png"))[:3]
    _run_cli(["reconstruct", *map(str, views), "--out", str(out / "recon"), "--no-preview", "--formats", "ply"])
    _run_cli(["compare", "--data", str(SAMPLE), "--views", "1", "2", "--routes", "uncalibrated", "calibrated-gt", "visual-hull-gt", "--no-fscore", "--out", str(out / "compare")])
    return {"report": out / "recon" / "report.html", "compare": out / "compare" / "compare.html", "cameras": _camera_report(out / "cameras.html")}


def _camera_report(path: Path) -> Path:
    """A report with two cameras on R2N2's orbit and a ring of sparse points around a box."""
    from calib import Cameras
    from calib.cameras import r2n2_camera
    from p2v.export import volume_to_mesh
    from p2v.grid import DEFAULT_GRID
    from p2v.report import write_report_html

    prob = np.zeros((32, 32, 32), np.float32)
    prob[8:24, 10:20, 6:26] = 0.9
    Ks, Rs, ts = zip(*(r2n2_camera(az, 25.0, 0.0, 0.9, 137) for az in (30.0, 120.0)))
    cams = Cameras(np.stack(Ks), np.stack(Rs), np.stack(ts), np.full((2, 2), 137.0))
    ang = np.linspace(0, 2 * np.pi, 400)
    points = np.stack([0.45 * np.cos(ang), 0.1 * np.sin(5 * ang), 0.45 * np.sin(ang)], 1)
    report = {"route": "calibrated", "images": ["a.png", "b.png"], "views_used": ["a.png", "b.png"], "dropped": [], "pose_estimation": {"num_points": 400}}
    imgs = [np.full((64, 64, 3), 200, np.uint8)] * 2
    return write_report_html(path, report, imgs, prob, DEFAULT_GRID, 0.3, mesh=volume_to_mesh(prob, DEFAULT_GRID, 0.3), cameras=cams, points=points)


@pytest.fixture(scope="module")
def browser():
    exe = find_chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium; scripts/setup.sh does)")
    b = Browser(exe)
    yield b
    b.close()


# --------------------------------------------------------------------------- tests


def test_pages_are_self_contained(pages):
    for name, path in pages.items():
        text = path.read_text(encoding="utf-8")
        assert "three.js" in text.lower() and 'id="p2v-data"' in text, name
        for marker in ("<script src", "<link ", 'src="http', "url(", "@import"):  # (three.js quotes URLs in its messages)
            assert marker not in text, (name, marker)
        assert path.stat().st_size < 1_500_000, (name, path.stat().st_size)
    report = json.loads((pages["report"].parent / "report.json").read_text())
    assert str(pages["report"]) in report["files"]
    assert report["report_html_seconds"] < 10


def test_report_says_why_the_route_was_taken():
    """The fallback reason and the registered views are on the page, escaped as text."""
    from p2v.grid import DEFAULT_GRID
    from p2v.report import build_report_html

    prob = np.zeros((32, 32, 32), np.float32)
    prob[10:20, 10:20, 10:20] = 0.8
    report = {"route": "uncalibrated (fallback)", "fallback_reason": "structure from motion registered 1 of 2 views <need 2>", "images": ["a.png", "b.png"]}
    text = build_report_html(report, [np.zeros((40, 40, 4), np.uint8)] * 2, prob, DEFAULT_GRID)
    assert "Fell back to the uncalibrated route" in text and "registered 1 of 2 views &lt;need 2&gt;" in text
    assert "<need 2>" not in text
    with pytest.raises(ValueError, match="cubic"):
        build_report_html(report, [], np.zeros((4, 4, 5)), DEFAULT_GRID)


def test_report_lists_the_calibrated_models_silhouette_steps():
    """hull_blend, hull_clip and silhouette_fill of report.json are facts of the page."""
    from p2v.grid import DEFAULT_GRID
    from p2v.report import build_report_html

    prob = np.zeros((32, 32, 32), np.float32)
    prob[10:20, 10:20, 10:20] = 0.8
    report = {"route": "calibrated", "hull_blend": {"weight": 0.1, "level": 0.25}, "hull_clip": {"weight": 0.3}, "silhouette_fill": {"voxels": 17}}
    text = build_report_html(report, [np.zeros((40, 40, 4), np.uint8)], prob, DEFAULT_GRID)
    assert "averaged with the visual hull</th><td>weight 0.1" in text
    assert "multiplied with the visual hull</th><td>weight 0.3" in text
    assert "filled to explain every silhouette</th><td>17 voxels raised" in text
    assert "filled to explain" not in build_report_html({"route": "calibrated"}, [np.zeros((40, 40, 4), np.uint8)], prob, DEFAULT_GRID)


def test_compare_picks_best_median_worst():
    from p2v.report import PredictionStore, select_objects

    store = PredictionStore(views=2)
    import torch

    gt = torch.zeros(1, 4, 4, 4)
    for k, (a, b) in enumerate([(0.5, 0.9), (0.6, 0.6), (0.7, 0.2), (0.4, 0.5), (0.1, 0.1)]):
        sample = {"taxonomy_id": ["t"], "model_id": [f"m{k}"], "voxels": gt}
        store.add("uncalibrated", 2, sample, torch.zeros(4, 4, 4), a)
        store.add("calibrated-gt", 2, sample, torch.zeros(4, 4, 4), b)
        store.add("calibrated-gt", 1, sample, torch.zeros(4, 4, 4), 0.0)  # other view counts are not kept
    picks = select_objects(store, ["uncalibrated", "calibrated-gt"])["t"]
    # gaps sorted: m2 -0.5, m1 0, m4 0 (a tie: by id), m3 +0.1, m0 +0.4 → best m0, median m4 (3rd of 5), worst m2
    assert [(role, mid) for role, mid, _ in picks] == [("best", "m0"), ("median", "m4"), ("worst", "m2")]


def test_compare_table_reports_pose_and_reconstruction_seconds():
    """compare.html's table: each row's time to get its cameras ("–" where they are given) and to reconstruct."""
    from p2v.report import build_compare_html

    def entry(iou, seconds, pose=None):
        e = {"iou": iou, "fscore": None, "objects": 1, "failed_poses": 0, "seconds_per_object": seconds, "per_category": {}}
        return e if pose is None else {**e, "pose_seconds_per_object": pose}

    result = {"data": "d", "subset": "test", "objects": 1, "threshold": 0.3, "routes": {
        "calibrated-shape": {"4": entry(0.7, 1.25, pose=3.5)}, "visual-hull-gt": {"4": entry(0.6, 0.0123)}}}
    page = build_compare_html(result)
    assert "<th>s/object (poses)</th><th>s/object (reconstruction)</th>" in page
    assert "<td>calibrated-shape</td><td>4</td><td>0.7000</td><td>–</td><td>1</td><td>0</td><td>–</td><td>3.50</td><td>1.250</td>" in page
    assert "<td>visual-hull-gt</td><td>4</td><td>0.6000</td><td>–</td><td>1</td><td>0</td><td>–</td><td>–</td><td>0.012</td>" in page


def test_pages_render_in_chromium_without_requests(pages, browser):
    for name, path in pages.items():
        status = browser.open(path)
        assert status["error"] is None, (name, status)
        status = browser.scroll_to_first_view()  # compare.html's views start below the table and the plot
        assert status["views"] >= 1, (name, status)
        urls = browser.requests()
        outside = [u for u in urls if u != path.resolve().as_uri() and not u.startswith(("data:", "blob:"))]
        assert not outside, (name, outside)
        shot = browser.screenshot()
        rects = [r for r in browser.view_rects() if min(r["bottom"], shot.shape[0]) - max(r["top"], 0) > 100 and r["width"] > 20]
        assert rects, name
        fractions = [object_fraction(shot, r) for r in rects]
        assert min(fractions) > 0.01, (name, fractions)  # every visible view shows its object


def _crop(shot: np.ndarray, r: dict) -> np.ndarray:
    return shot[int(r["top"]) + 2 : int(r["bottom"]) - 2, int(r["left"]) + 2 : int(r["right"]) - 2].astype(np.int32)


def test_compare_views_turn_together_and_threshold_slider(pages, browser):
    """Dragging in the ground-truth view turns every view of its row; the slider grows or
    shrinks the predictions, not the ground truth."""
    browser.open(pages["compare"])
    browser.scroll_to_first_view()
    rects = browser.view_rects()[:3]  # ground truth, uncalibrated, calibrated-gt of the first object
    before = browser.screenshot()
    gt = rects[0]
    cx, cy = (gt["left"] + gt["right"]) / 2, (gt["top"] + gt["bottom"]) / 2
    browser.drag(cx - 50, cy, cx + 50, cy + 20)
    turned = browser.screenshot()
    for r in rects:
        assert np.abs(_crop(turned, r) - _crop(before, r)).max(-1).mean() > 1.0, r  # every view of the row changed
    browser.evaluate("const s = document.getElementById('threshold'); s.value = '0.05'; s.dispatchEvent(new Event('input')); true")
    time.sleep(0.4)
    low = browser.screenshot()
    assert np.array_equal(_crop(low, rects[0]), _crop(turned, rects[0]))  # ground truth is binary
    assert object_fraction(low, rects[1]) > object_fraction(turned, rects[1])  # more voxels at p >= 0.05


def test_blank_view_is_detected(browser, tmp_path):
    """The pixel check above is not vacuous: an empty reconstruction leaves its view blank."""
    from p2v.grid import DEFAULT_GRID
    from p2v.report import write_report_html

    page = write_report_html(tmp_path / "empty.html", {"route": "uncalibrated"}, [np.full((64, 64, 3), 200, np.uint8)], np.zeros((32, 32, 32), np.float32), DEFAULT_GRID)
    assert browser.open(page)["error"] is None
    browser.scroll_to_first_view()
    shot = browser.screenshot()
    assert object_fraction(shot, browser.view_rects()[0]) < 0.001


def main(argv: list[str]) -> int:
    """``PAGE.html OUT.png [WIDTH HEIGHT]``: a screenshot of a page as the test takes it."""
    page, out = Path(argv[0]), Path(argv[1])
    width, height = (int(argv[2]), int(argv[3])) if len(argv) >= 4 else (1280, 900)
    exe = find_chromium()
    if exe is None:
        print("no chromium", file=sys.stderr)
        return 1
    b = Browser(exe, width, height)
    try:
        status = b.open(page)
        print(json.dumps(status), "requests other than data:", [u for u in b.requests() if not u.startswith("data:")])
        from PIL import Image

        Image.fromarray(b.screenshot()).save(out, optimize=True)
    finally:
        b.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
