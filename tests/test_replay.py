"""The interactive replay (codegen.report.replay): its numbers, the page, and a real browser.

The browser test drives Debian's chromium headless (WebGL through SwiftShader) over the
DevTools protocol. Under CI (CI=true, or CNMPC_REQUIRE_BROWSER=1) a missing browser fails it.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from codegen.report.replay import (
    REPLAY_NAME,
    page_template,
    replay_data,
    replay_html,
    replay_run,
    write_replay,
)
from codegen.sim.log import SimLog
from codegen.spec.loader import load_problem

K = 40  # steps of the synthetic flight (2 s at ts = 0.05)
CLOSE = range(16, 25)  # steps where agents 1 and 2 are pulled inside the cylinder


def synthetic_log(predictions: bool = False) -> SimLog:
    """A formation flight without a solver: straight lines from the starts to the targets,
    agents 1 and 2 squeezed together around the middle (a separation violation)."""
    spec = load_problem(ROOT / "problems" / "formation.yaml")
    sc = spec.scenario
    start = np.asarray(sc.start, float) + [0, 0, 1]
    goal = np.asarray(sc.references[1].positions, float)
    s = np.linspace(0, 1, K + 1)[:, None, None]
    pos = start + (goal - start) * s
    squeeze = np.exp(-(((np.arange(K + 1) - 20) / 3.0) ** 2))  # 1 at step 20
    pos[:, 1, 1] *= 1 - 0.7 * squeeze
    pos[:, 2, 1] *= 1 - 0.7 * squeeze
    na = spec.agents
    x = np.zeros((K + 1, na, 8))
    x[:, :, :3] = pos
    x_ref = np.zeros((K, na, 8))
    x_ref[:, :, :3] = goal
    log = SimLog(
        t=np.arange(K + 1) * spec.horizon.ts,
        x=x,
        u=np.tile([9.82, 0, 0], (K, na, 1)),
        x_ref=x_ref,
        u_prev0=np.tile([9.82, 0, 0], (na, 1)),
        obstacles=np.array([c.as_param() for c in sc.obstacles], float),
        solve_time_ms=1.0 + 0.01 * np.arange(K),
        roundtrip_ms=np.ones(K),
        outer_iterations=np.ones(K, int),
        inner_iterations=np.ones(K, int),
        f_inf=np.zeros(K),
        exit_status=["Converged"] * K,
        problem=spec.to_dict(),
        scenario=sc.to_dict(),
        seed=0,
        transport="synthetic",
    )
    if predictions:
        n = spec.horizon.N
        log.predictions = pos[:K, None] + np.linspace(0, 0.5, n)[None, :, None, None] * [1, 0, 0]
    return log


def min_separation(pos: np.ndarray, half_height: float) -> list[tuple[float, tuple] | None]:
    """Per step: the smallest horizontal distance of a pair within half_height, plain loops."""
    out = []
    for p in pos:
        best = None
        for i in range(len(p)):
            for k in range(i + 1, len(p)):
                if abs(p[i, 2] - p[k, 2]) < half_height:
                    d = float(np.hypot(*(p[i, :2] - p[k, :2])))
                    if best is None or d < best[0]:
                        best = (d, (i, k))
        out.append(best)
    return out


# ----------------------------------------------------------------------------- the data


def test_readout_numbers():
    log = synthetic_log()
    data = replay_data(log)
    expected = min_separation(log.x[:, :, :3], 1.0)
    assert len(data["min_sep"]) == K + 1
    for k, e in enumerate(expected):
        assert data["min_sep"][k] == pytest.approx(e[0], abs=1e-4)
        assert tuple(data["pair"][k]) == e[1]
    inside = [k for k, e in enumerate(expected) if e[0] < 0.4]
    assert set(inside) <= set(CLOSE) and 20 in inside and 0 not in inside
    assert data["solve_ms"][:2] == [1.0, 1.01] and data["solve_ms"][-1] is None
    assert np.allclose(data["pos"], log.x[:, :, :3], atol=1e-4)
    assert data["ref"][-1] == data["ref"][-2]  # the last state keeps the last set-point
    assert (data["r_safety"], data["half_height"]) == (0.4, 1.0)
    assert data["predictions"] is None
    z = np.array(data["obstacles"][0]["z"])  # the 10 m cylinder clipped to the flight
    assert z.min() >= 0.0 - 1e-9 and z.max() <= 2.0 + 1e-9


def test_predictions_drawn_and_checked():
    log = synthetic_log(predictions=True)
    p = np.asarray(replay_data(log)["predictions"])
    assert p.shape == (K + 1, 4, 30, 3)  # per step: per agent, a line of N points
    assert np.allclose(p[3, 1], log.predictions[3, :, 1], atol=1e-4)
    log.predictions = log.predictions[:, :, :2]
    with pytest.raises(ValueError, match="predictions must have shape"):
        replay_data(log)


def test_page_is_self_contained(tmp_path):
    path = write_replay(synthetic_log(), tmp_path)
    assert path == tmp_path / REPLAY_NAME
    text = path.read_text()
    import plotly

    assert plotly.offline.get_plotlyjs()[:2000] in text  # plotly.js inlined
    assert not re.search(r"<(script|link)[^>]+(src|href)=", text)  # nothing fetched
    m = re.search(r"const D = (\{.*?\});\n", text)
    assert json.loads(m[1])["agents"] == 4


def test_page_is_the_template_with_its_markers_filled_once():
    """The page comes from templates/replay/replay.html (package data); the title, data and
    plotly.js go in in one pass, so a marker inside a value stays text."""
    template = page_template()
    assert template == (ROOT / "templates" / "replay" / "replay.html").read_text("utf-8")
    assert set(re.findall(r"@([A-Z]+)@", template)) == {"TITLE", "DATA", "PLOTLY"}
    text = replay_html(synthetic_log(), title="run @DATA@ <1>")
    assert text.count("<title>run @DATA@ &lt;1&gt;</title>") == 1
    assert text.count("const D = {") == 1
    assert "@PLOTLY@" not in text and "@TITLE@" not in text


def test_replay_run_and_view_write_the_page_of_a_run_folder(tmp_path):
    from click.testing import CliRunner

    from cli import main

    run = tmp_path / "run"
    synthetic_log().save(run)
    assert replay_run(run) == run / REPLAY_NAME
    assert "const D = {" in (run / REPLAY_NAME).read_text()
    (run / REPLAY_NAME).unlink()
    res = CliRunner().invoke(main, ["view", str(run), "--no-open"])
    assert res.exit_code == 0, res.output
    assert res.output == f"replay: {run / REPLAY_NAME}\n" and (run / REPLAY_NAME).is_file()
    with pytest.raises(FileNotFoundError, match="no log.json"):
        replay_run(tmp_path)
    res = CliRunner().invoke(main, ["view", str(tmp_path), "--no-open"])
    assert res.exit_code == 2
    assert res.output == (
        f"error: {tmp_path}: no log.json (a folder written by cnmpc-gen simulate)\n"
    )


def test_missing_plotly_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "plotly.offline", None)
    with pytest.raises(ImportError, match=r"pip install 'cnmpc-gen\[view\]'"):
        replay_html(synthetic_log())


# ----------------------------------------------------------------------------- a real browser


def _browser() -> str:
    exe = os.environ.get("CHROMIUM") or next(
        filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None
    )
    if exe is None:
        why = "no chromium on PATH (apt-get install -y chromium)"
        if os.environ.get("CI") == "true" or os.environ.get("CNMPC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"{why}: required under CI")
        pytest.skip(why)
    return exe


class DevTools:
    """A minimal DevTools-protocol session on one page (websocket-client)."""

    def __init__(self, ws_url: str):
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True)
        self.next_id, self.events = 0, []

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]
            self.events.append(msg)

    def eval(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"])[:500])
            elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(json.dumps(p.get("args"))[:500])
            elif m == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"].get("text", "")[:500])
        return out


def _start(exe: str, profile: Path) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [
            exe,
            "--headless=new",
            "--no-sandbox",
            "--use-gl=swiftshader",
            "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            "--window-size=1280,800",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + 20
    while not port_file.exists() or not port_file.read_text().strip():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"{exe} did not start its DevTools endpoint")
        time.sleep(0.1)
    return proc, int(port_file.read_text().split()[0])


def _wait(dt: DevTools, expr: str, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while not dt.eval(expr):
        assert time.monotonic() < deadline, f"timed out waiting for {expr}"
        time.sleep(0.1)


def _screenshot(dt: DevTools) -> bytes:
    return base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])


def test_replay_in_headless_chromium(tmp_path):
    exe = _browser()
    page = write_replay(synthetic_log(predictions=True), tmp_path / "run")
    proc, port = _start(exe, tmp_path / "profile")
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            target = next(t for t in json.load(r) if t["type"] == "page")
        dt = DevTools(target["webSocketDebuggerUrl"])
        for domain in ("Runtime", "Log", "Page"):
            dt.call(f"{domain}.enable")
        dt.call(
            "Emulation.setDeviceMetricsOverride",
            width=1280,
            height=800,
            deviceScaleFactor=1,
            mobile=False,
        )
        dt.call("Page.navigate", url=page.as_uri())
        _wait(dt, "document.body && document.body.dataset.ready === '1'")
        assert dt.eval("document.querySelector('#plot canvas') !== null")  # WebGL scene drawn
        before = dt.eval("cnmpcReplay.agents()")
        assert np.allclose(np.array(before).T, replay_data(synthetic_log())["pos"][0], atol=1e-4)
        shot0 = _screenshot(dt)
        assert "t = 0.00 s" in dt.eval("document.getElementById('readout').textContent")

        # move the slider as a person would: click its track at the middle
        box = dt.eval(
            "(() => { const r = document.getElementById('slider')"
            ".getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; })()"
        )
        x, y = box[0] + box[2] * 0.5, box[1] + box[3] / 2
        for kind in ("mousePressed", "mouseReleased"):
            dt.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
        k = int(dt.eval("Number(document.getElementById('slider').value)"))
        assert k in CLOSE, k  # the middle of the flight
        time.sleep(0.5)
        after = np.array(dt.eval("cnmpcReplay.agents()")).T
        assert np.allclose(after, log_pos(k), atol=1e-4)
        assert not np.allclose(after, np.array(before).T)
        readout = dt.eval("document.getElementById('readout').textContent")
        assert f"t = {k * 0.05:.2f} s" in readout and "(1-2)" in readout
        warning = dt.eval(
            "[document.getElementById('warning').className,"
            " document.getElementById('warning').textContent]"
        )
        assert warning[0] == "on" and "agents 1 and 2 are inside" in warning[1]
        shot1 = _screenshot(dt)
        assert shot1 != shot0

        dt.eval("cnmpcReplay.show(0)")  # play runs the clock forward
        dt.eval(
            "document.getElementById('speed').value = '0.5'; "
            "document.getElementById('play').click()"
        )  # 2 s of flight in 4 s
        _wait(dt, "Number(document.getElementById('slider').value) > 5", timeout=10)
        assert dt.eval("document.getElementById('play').textContent") == "Pause"
        _wait(dt, f"Number(document.getElementById('slider').value) === {K}", timeout=10)
        _wait(dt, "document.getElementById('play').textContent === 'Play'", timeout=2)
        assert dt.errors() == []
        (tmp_path / "replay.png").write_bytes(shot1)
        if os.environ.get("CNMPC_WRITE_SCREENSHOT"):
            Path(os.environ["CNMPC_WRITE_SCREENSHOT"]).write_bytes(shot1)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_replay_moves_obstacles_in_headless_chromium(tmp_path):
    """A changing world: the obstacle's mesh follows its true position, an agent out of the
    swarm is not drawn, the readout counts the agents in the swarm."""
    exe = _browser()
    log = synthetic_log()
    rows = np.zeros((K + 1, 1, 7))
    rows[:, 0, :5] = log.obstacles[0]
    rows[:, 0, 5] = -0.5
    rows[:, 0, 0] += -0.5 * log.t  # moving along -x at 0.5 m/s
    log.obstacles_true = rows
    log.active = np.ones((K + 1, log.agents), bool)
    log.active[10:, 3] = False
    log.events = [{"step": 10, "message": "agent 3 left", "refused": False}]
    page = write_replay(log, tmp_path / "run")
    proc, port = _start(exe, tmp_path / "profile")
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            target = next(t for t in json.load(r) if t["type"] == "page")
        dt = DevTools(target["webSocketDebuggerUrl"])
        for domain in ("Runtime", "Log", "Page"):
            dt.call(f"{domain}.enable")
        dt.call("Page.navigate", url=page.as_uri())
        _wait(dt, "document.body && document.body.dataset.ready === '1'")
        centre = rows[0, 0, :2]
        mesh0 = np.array(dt.eval("cnmpcReplay.obstacles()"))[0]
        dt.eval(f"cnmpcReplay.show({K})")
        time.sleep(0.3)
        mesh1 = np.array(dt.eval("cnmpcReplay.obstacles()"))[0]
        np.testing.assert_allclose(mesh1 - mesh0, rows[K, 0, :2] - centre, atol=1e-3)
        agents = dt.eval("cnmpcReplay.agents()")
        assert agents[0][3] is None  # agent 3 out: not drawn
        readout = dt.eval("document.getElementById('readout').textContent")
        assert "in the swarm 3/4" in readout and "agent 3 left" in readout
        assert dt.errors() == []
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def log_pos(k: int) -> np.ndarray:
    return synthetic_log().x[k, :, :3]
