"""The dashboard: HTTP page, viser websocket (scene + a GUI message), busy port, and a headless browser."""

from __future__ import annotations

import shutil
import socket
import threading
import time
import urllib.request
from pathlib import Path

import msgspec
import numpy as np
import pytest
from browser import WEBGL_PROBE

from cmrl_ti.config import Config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _messages(frame: bytes) -> list[dict]:
    """Decode one server -> client viser frame (sizes, zstd msgpack, binary buffers)."""
    import zstandard

    raw_size = int.from_bytes(frame[:8], "little")
    comp_size = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + comp_size], max_output_size=raw_size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _run_with_client(dash, client, timeout_s: float = 60.0):
    """Run the dashboard loop on this (Taichi's) thread while ``client(dash)`` runs on another."""
    result: dict = {}

    def target():
        try:
            result["value"] = client(dash)
        except BaseException as exc:
            result["error"] = exc
        finally:
            dash.stop()

    t = threading.Thread(target=target)
    t.start()
    dash.run(duration_s=timeout_s)
    t.join(10)
    if "error" in result:
        raise result["error"]
    return result.get("value")


@pytest.fixture
def dash(rt):
    from cmrl_ti.dashboard.app import Dashboard, make_settings

    d = Dashboard(Config(), make_settings("nominal", 1, "baseline/reactive", 4), port=_free_port())
    yield d
    d.server.stop()


def test_page_is_served_and_websocket_gets_the_scene_and_a_gui_message_regenerates_it(dash):
    import viser
    from websockets.sync.client import connect

    def client(d):
        html = urllib.request.urlopen(f"http://127.0.0.1:{d.port}/", timeout=10)
        assert html.status == 200 and b"<html" in html.read().lower()
        seen: list[dict] = []
        with connect(f"ws://127.0.0.1:{d.port}", subprotocols=[f"viser-v{viser.__version__}"],
                     max_size=None, open_timeout=10) as ws:
            deadline = time.time() + 20
            while time.time() < deadline and not any(m.get("name") == "/cylinders" for m in seen):
                seen += _messages(ws.recv(timeout=10))
            cyl = next(m for m in seen if m.get("name") == "/cylinders")
            assert cyl["type"] == "BatchedMeshesMessage"
            assert any(m.get("name") == "/drones" for m in seen)
            preset = next(m for m in seen if m.get("type") == "GuiDropdownMessage" and m["props"]["label"] == "preset")
            # viser counts a client as connected once it reports its camera, as the browser does first.
            ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
                                            "position": (0.0, -10.0, 10.0), "fov": 1.0, "near": 0.01, "far": 1000.0,
                                            "image_height": 600, "image_width": 800, "look_at": (0.0, 15.0, 0.0),
                                            "up_direction": (0.0, 0.0, 1.0)}))
            version = d.scene_version
            ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": preset["uuid"],
                                            "updates": {"value": "ultra-small"}}))
            deadline = time.time() + 20
            while time.time() < deadline and d.scene_version == version:
                time.sleep(0.05)
            assert d.sim.scene.preset == "ultra-small" and d.scene_version > version
            later: list[dict] = []
            deadline = time.time() + 10
            while time.time() < deadline and not any(m.get("name") == "/cylinders" for m in later):
                later += _messages(ws.recv(timeout=10))
            return next(m for m in later if m.get("name") == "/cylinders")

    new_cyl = _run_with_client(dash, client)
    assert new_cyl is not None
    assert dash.sim.scene.num_cylinders > 50  # ultra-small garages hold many thin poles (nominal: ~30)


def test_busy_port_is_an_error_naming_it(rt):
    from cmrl_ti.dashboard.app import Dashboard, make_settings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match=f"port {port}"):
            Dashboard(Config(), make_settings("nominal", 0, "baseline/reactive", 2), port=port)


def test_panels_show_encoder_reconstructions_for_a_memory_policy(rt):
    from cmrl_ti.dashboard.live import LiveSim, Settings

    shipped = Path(__file__).resolve().parents[1] / "policies" / "cmrl"
    if not shipped.is_dir():
        pytest.skip("no shipped policy")
    sim = LiveSim(Config(), Settings(preset="nominal", policy=str(shipped), drones=3))
    for _ in range(12):
        sim.step()
    p = sim.panels()
    for img in (p.raw_m, p.ca_m, p.vae_m, p.past_m, p.now_m):
        assert img.shape == (64, 64) and np.isfinite(img).all()
    assert not np.allclose(p.past_m, p.now_m)
    assert len(sim.actions) == 12 and sim.counters.flights >= 0


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _drawn_fraction(img: np.ndarray) -> float:
    """Share of the 3-D view (below the notices, left of the GUI panel) that is not the white background."""
    canvas = img[160:780, 0:900].astype(np.int16)
    return float((np.abs(canvas - 255).max(-1) > 30).mean())


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make test installs it)")
def test_headless_chromium_screenshot_shows_a_non_blank_3d_canvas(dash, tmp_path):
    from browser import Browser
    from PIL import Image

    def client(d):
        with Browser(CHROMIUM) as b:
            b.open(f"http://127.0.0.1:{d.port}/")
            deadline, img, renderer = time.time() + 90, None, None
            while time.time() < deadline:  # real time: a slow machine only waits longer
                time.sleep(1.0)
                renderer = renderer or b.evaluate(WEBGL_PROBE)
                img = b.screenshot()
                if _drawn_fraction(img) > 0.02:
                    break
            Image.fromarray(img).save(tmp_path / "page.png")
            return img, renderer, b.stderr_tail()

    img, renderer, log = _run_with_client(dash, client, timeout_s=150)
    drawn = _drawn_fraction(img)
    if renderer == "none" and drawn <= 0.02:  # the browser cannot draw at all here: nothing of ours to judge
        pytest.skip(f"this chromium has no WebGL on this machine; it said:\n{log}")
    assert drawn > 0.02, (f"the 3-D canvas is blank ({drawn:.1%} drawn; WebGL renderer: {renderer}; "
                          f"screenshot {tmp_path / 'page.png'}); chromium said:\n{log}")
    assert len(np.unique(img[160:780, 0:900].reshape(-1, 3), axis=0)) > 50


def test_attach_mode_shows_a_vehicle_from_zenoh(rt):
    from conftest import make_scene

    from cmrl_ti.dashboard.attach import AttachView
    from cmrl_ti.deploy import messages as m
    from cmrl_ti.deploy.transport import Node

    ep = f"tcp/127.0.0.1:{_free_port()}"
    view = AttachView(Config(), "uav7", port=_free_port(), listen=[ep])
    scene = make_scene([[1.0, 10.0, 0.5]])

    def vehicle():
        pub = Node("hil", "uav7", connect=[ep])
        try:
            time.sleep(1.0)
            for k in range(20):
                pub.publish("odom", m.Odometry(pub.header("odom"), (0.0, 1.0 + 0.2 * k, 3.0), (0.0, 2.0, 0.0),
                                               (0.0, 0.0, 1.57), (0.0, 0.0, 0.0)))
                pub.publish("depth", m.depth_frame(np.full((64, 64), 4.0), k, 1))
                pub.publish("goal", m.Goal(pub.header("goal"), 0, (0.0, 29.0, 3.0)))
                pub.publish_bytes("scene", scene.to_json_text().encode())
                pub.publish("status/hil", m.Status(pub.header("status"), "hil", "flight 0", 100.0, 0.0, {}, ""))
                pub.publish_bytes("odom", b"garbage")  # rejected by the decoder, never shown
                time.sleep(0.1)
            time.sleep(0.5)
        finally:
            pub.close()
            view._stop.set()

    t = threading.Thread(target=vehicle)
    t.start()
    view.run(duration_s=30)
    t.join(10)
    assert view.latest["odom"] is not None and view.latest["odom"].pos_m[1] > 4.0
    assert view._scene_drawn is not None and len(view.trail) > 5
    assert "**hil** flight 0" in view.g_status.content
    assert view.node.rejected["decode"] > 0
