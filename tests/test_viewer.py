"""pinvi.viewer as a person sees it: the server's page loaded in headless Chromium (Debian's `chromium`; a missing
browser is a CI setup error, not a skip), screenshots showing the robot where it stands and moving between two
sample indices, the page's own JavaScript (no request leaves the machine), the conditional model's y control,
the markers of the experts, the still image, and `pinvi show` from the command line."""

import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pinvi import solve
from pinvi.cli import main
from pinvi.problems import make_problem
from pinvi.viewer import Scene, Viewer, markers, show, still

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=800,600"]


def chromium_binary():
    exe = os.environ.get("PINVI_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    assert exe, ("headless Chromium is missing: the browser test needs Debian's chromium "
                 "(apt-get install -y chromium, as .ci/run does); this is a setup error, not a skip")
    return exe


class Browser:
    """Headless Chromium driven through the DevTools protocol (its websocket): open a page, wait, screenshot."""

    def __init__(self):
        from websockets.sync.client import connect
        self.profile = tempfile.mkdtemp(prefix="pinvi-chromium-")
        self.proc = subprocess.Popen([chromium_binary(), *FLAGS, f"--user-data-dir={self.profile}",
                                      "--remote-debugging-port=0", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        url, deadline = None, time.time() + 60
        while url is None and time.time() < deadline:
            line = self.proc.stderr.readline()
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            url = m.group(1) if m else None
            assert line or self.proc.poll() is None, "chromium exited before it listened"
        assert url, "chromium did not report its DevTools address"
        self.ws = connect(url, max_size=2 ** 28, open_timeout=30)
        self.next_id, self.session = 0, None
        self.requests = []

    def call(self, method, session=True, **params):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if session and self.session:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        while True:
            reply = json.loads(self.ws.recv(timeout=120))
            if reply.get("method") == "Network.requestWillBeSent":
                self.requests.append(reply["params"]["request"]["url"])
            if reply.get("id") == self.next_id:
                assert "error" not in reply, reply
                return reply.get("result", {})

    def open(self, url):
        target = self.call("Target.createTarget", session=False, url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", session=False, targetId=target, flatten=True)["sessionId"]
        self.call("Network.enable")
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def screenshot(self):
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path = Path(self.profile) / f"shot{self.next_id}.png"
        path.write_bytes(base64.b64decode(data))
        return np.asarray(Image.open(path).convert("RGB")).astype(int)

    def settle(self, seconds, stable=2, timeout=150):
        """Screenshots every `seconds` until `stable` consecutive ones are equal (the scene has arrived and is
        drawn), at most `timeout` seconds: the last one."""
        last, same, t0 = None, 0, time.time()
        while time.time() - t0 < timeout:
            time.sleep(seconds)
            img = self.screenshot()
            same = same + 1 if last is not None and np.array_equal(img, last) else 0
            last = img
            if same >= stable - 1 and _robot_pixels(img) > 0.01:
                break
        return last

    def close(self):
        try:
            self.ws.close()
        finally:
            self.proc.kill()
            self.proc.wait()
            shutil.rmtree(self.profile, ignore_errors=True)


def _scene_region(img):
    """The middle of the page: where the camera frames the robot, away from the control panel (top right) and the
    software-rendering notice (top left)."""
    h, w, _ = img.shape
    return img[int(0.3 * h):int(0.95 * h), int(0.08 * w):int(0.62 * w)]


def _robot_pixels(img):
    """Share of the scene region that is neither the white background nor the light grey grid."""
    r = _scene_region(img)
    return float(np.mean(np.min(r, axis=2) < 185))


@pytest.fixture(scope="module")
def browser():
    b = Browser()
    yield b
    b.close()


@pytest.fixture(scope="module")
def panda_model():
    p = make_problem("panda7")
    return p, solve(p, components=6, steps=40, samples=10, seed=0, progress=False, evaluate=False).model


def test_the_page_draws_the_robot_and_moves_it_between_samples(browser, panda_model, tmp_path):
    problem, model = panda_model
    viewer = Viewer(Scene(problem, model, n=8, seed=1), port=0, ghosts=True, opacity=0.5)
    try:
        # the ghosts' colours: blue for the samples that pass every check, red for the others
        ok = viewer.scene.ok
        colours = np.asarray(viewer.ghost_handles[0].batched_colors)
        np.testing.assert_array_equal(colours[ok], np.broadcast_to([60, 120, 220], (ok.sum(), 3)))
        np.testing.assert_array_equal(colours[~ok], np.broadcast_to([220, 50, 40], ((~ok).sum(), 3)))
        browser.open(viewer.url)
        first = browser.settle(2.0)
        Image.fromarray(first.astype(np.uint8)).save(os.environ.get("PINVI_SCREENSHOT", tmp_path / "first.png"))
        assert _robot_pixels(first) > 0.02, "no robot drawn in the middle of the page"
        region = _scene_region(first)
        assert np.mean(region[..., 2] > region[..., 0] + 15) > 0.01, "no blue ghosts drawn"
        # another sample (what the slider does): the robot is drawn elsewhere
        Q = viewer.scene.Q
        far = int(np.argmax(np.linalg.norm(Q - Q[0], axis=1)))
        viewer.set_sample(far)
        second = browser.settle(2.0)
        changed = np.mean(np.any(_scene_region(first) != _scene_region(second), axis=2))
        assert changed > 0.01, f"sample 0 and sample {far} look the same ({changed:.4f} of the pixels differ)"
        assert _robot_pixels(second) > 0.02
        # everything the page loaded came from the viewer itself (no CDN)
        outside = [u for u in browser.requests if not u.startswith((viewer.url, "data:", "blob:", "about:"))
                   and not u.startswith(viewer.url.replace("http", "ws"))]
        assert browser.requests and not outside, outside
    finally:
        viewer.close()


def test_markers_are_the_experts_targets():
    talos = make_problem("talos34")
    m = markers(talos)
    points = dict(m["points"])
    np.testing.assert_allclose(points["gripper"], [0.1, 0.5, 1.0])
    np.testing.assert_allclose(points["left_sole"], [-0.01, 0.085, 0.0])
    (name, V), = m["polygons"]
    assert name == "balance" and V.shape == (4, 3)
    np.testing.assert_allclose(np.sort(V[:, 0]), [-0.11, -0.11, 0.09, 0.09])
    obstacles = make_problem("obstacles")
    (ob,) = markers(obstacles)["obstacles"]
    assert ob.kind == "sphere" and ob.radius == 0.1
    # talos34f's support polygon is the hull of both target soles, and moves with y
    f = make_problem("talos34f")
    V0 = dict(markers(f, np.zeros(3))["polygons"])["balance"]
    np.testing.assert_allclose(np.sort(np.unique(np.round(V0[:, 0], 6))), [-0.11, 0.09])
    V1 = dict(markers(f, np.array([0.1, 0.1, 0.0]))["polygons"])["balance"]
    assert V1[:, 0].max() == pytest.approx(0.19) and V1[:, 1].max() == pytest.approx(0.235)


def test_a_conditional_model_resamples_when_y_moves():
    problem = make_problem("panda7c")
    model = solve(problem, components=4, steps=10, tasks=2, samples=1, seed=0, progress=False,
                  evaluate=False).model
    viewer = Viewer(Scene(problem, model, n=6, seed=0), port=0)
    try:
        assert len(viewer.y_inputs) == 3
        np.testing.assert_allclose(viewer.scene.y, [0.5, 0.0, 0.4])
        X0, ghosts0 = viewer.scene.X.copy(), list(viewer.ghost_handles)
        viewer.y_inputs[0].value = 0.65                   # what moving the slider in the page does
        deadline = time.time() + 30
        while viewer.scene.y[0] != 0.65 and time.time() < deadline:
            time.sleep(0.1)
        assert viewer.scene.y[0] == pytest.approx(0.65)
        assert not np.allclose(viewer.scene.X, X0)
        np.testing.assert_allclose(dict(viewer.scene.markers["points"])["gripper"], [0.65, 0.0, 0.4])
        assert viewer.ghost_handles and not set(map(id, ghosts0)) & set(map(id, viewer.ghost_handles))
        ok, _ = problem.success(viewer.scene.X, viewer.scene.y)
        np.testing.assert_array_equal(ok, viewer.scene.ok)
    finally:
        viewer.close()


def test_the_still_image_without_a_browser(panda_model, tmp_path):
    problem, model = panda_model
    path = still(problem, model, tmp_path / "panda.png", n=4, views=("front", "perspective"))
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    h, w, _ = img.shape
    left, right = img[:, : w // 2], img[:, w // 2:]
    for half in (left, right):                          # each view draws the robot
        blue = (half[..., 2] > half[..., 0] + 30) & (half[..., 2] > 120)
        assert blue.mean() > 0.01
    other = still(problem, model, tmp_path / "other.png", n=4, seed=5, views=("front", "perspective"))
    assert not np.array_equal(np.asarray(Image.open(other)), np.asarray(Image.open(path)))


def test_pinvi_show_from_the_command_line(tmp_path, capsys, panda_model):
    problem, model = panda_model
    f = tmp_path / "m.npz"
    model.save(f, metadata={"problem": "panda7", "seed": 0})
    assert main(["show", str(f), "--image", str(tmp_path / "s.png"), "--samples", "3"]) == 0
    assert (tmp_path / "s.png").stat().st_size > 10000
    assert "wrote" in capsys.readouterr().err
    bare = tmp_path / "bare.npz"
    model.save(bare)
    assert main(["show", str(bare), "--image", str(tmp_path / "x.png")]) == 2
    assert "names no problem" in capsys.readouterr().err
    assert main(["show", str(bare), "--problem", "panda7", "--image", str(tmp_path / "x.png")]) == 0
    assert main(["show", str(tmp_path / "none.npz")]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert main(["show", str(f), "--problem", "talos34", "--image", str(tmp_path / "y.png")]) == 2
    assert "dimension 7" in capsys.readouterr().err


def test_show_serves_a_model_file(panda_model, tmp_path):
    """`pinvi.show(path)`: the problem from the file's metadata; the page answers with its own client."""
    import urllib.request
    problem, model = panda_model
    f = tmp_path / "m.npz"
    model.save(f, metadata={"problem": "panda7", "seed": 0})
    v = show(f, port=0, n=4)
    try:
        assert v.scene.problem.name == "panda7" and v.scene.n == 4
        with urllib.request.urlopen(v.url, timeout=30) as page:
            html = page.read().decode()
        assert page.status == 200 and "<script" in html and "http://" not in html.replace("http://www.w3.org", "")
    finally:
        v.close()
