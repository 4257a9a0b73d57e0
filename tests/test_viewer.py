"""ns-viewer on a trained SYNTHETIC run: a query set through the viewer's controls over the websocket
(the messages viser's browser client sends), and the rendered selection checked.

No browser: the test speaks viser's protocol (msgpack messages) with the ``websockets`` client.
"""

import asyncio
import io
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _camera_message(pipeline, index: int = 0) -> dict:
    """viser's ViewerCameraMessage for a training camera (OpenCV axes, nerfstudio's x10 viewer scale)."""
    from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

    cam = pipeline.datamanager.train_dataset.cameras[index]
    c2w = cam.camera_to_worlds.numpy().astype(np.float64)
    R = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL -> OpenCV camera axes
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = (R[2, 1] - R[1, 2]) / (4 * w)
    y = (R[0, 2] - R[2, 0]) / (4 * w)
    z = (R[1, 0] - R[0, 1]) / (4 * w)
    pos = c2w[:3, 3] * VISER_NERFSTUDIO_SCALE_RATIO
    H, W = float(cam.height), float(cam.width)
    fov = 2 * math.atan(H / 2 / float(cam.fy))
    look = pos + R[:, 2] * VISER_NERFSTUDIO_SCALE_RATIO
    return {"type": "ViewerCameraMessage", "wxyz": [float(v) for v in (w, x, y, z)], "position": pos.tolist(),
            "fov": float(fov), "aspect": float(W / H), "look_at": look.tolist(), "up_direction": (-R[:, 1]).tolist()}


async def _drive(port: int, camera: dict, text: str, timeout: float = 600.0):
    import msgspec
    import websockets

    ids, values, images = {}, {}, []
    deadline = time.time() + timeout
    while time.time() < deadline:  # ns-viewer takes a while to import and load the checkpoint
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                break
        except OSError:
            await asyncio.sleep(1.0)
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=60) as ws:

        async def pump(until, within=None):  # until the condition holds, the deadline, or `within` s from now
            end = deadline if within is None else min(deadline, time.time() + within)
            while time.time() < end and not until():
                try:
                    raw = await asyncio.wait_for(ws.recv(), timeout=2.0)
                except asyncio.TimeoutError:
                    continue
                for m in msgspec.msgpack.decode(raw):
                    t = m.get("type", "")
                    if t.startswith("GuiAdd") and "label" in m:
                        ids[m["label"]] = m["id"]
                        values[m["id"]] = m.get("value")
                    elif t == "GuiUpdateMessage" and "value" in m.get("updates", {}):
                        values[m["id"]] = m["updates"]["value"]
                    elif t == "BackgroundImageMessage":
                        images.append(m["rgb_bytes"])

        def send(msg):
            return ws.send(msgspec.msgpack.encode(msg))

        await pump(lambda: "Query" in ids and "Output type" in ids and "Query status" in ids)
        await send(camera)  # viser counts a client as connected (and renders for it) after its first camera
        await pump(lambda: len(images) > 0)
        await send({"type": "GuiUpdateMessage", "id": ids["Query"], "updates": {"value": text}})
        await pump(lambda: "best leaf" in str(values.get(ids["Query status"], "")))
        n0 = len(images)
        await send({"type": "GuiUpdateMessage", "id": ids["Output type"], "updates": {"value": "selection"}})
        await pump(lambda: len(images) > n0)  # the first render made after the switch
        await pump(lambda: len(images) > n0 + 1, within=30.0)  # and its progressive refinement, if it comes soon
        return values.get(ids["Query status"]), images[n0:]


@pytest.mark.slow
def test_viewer_answers_a_query(trained_run, trained_pipeline, tiny_scene, tmp_path):
    from PIL import Image

    from oig_nerfstudio.synthetic.ground_truth import instance_names

    port = _free_port()
    exe = Path(sys.executable).parent / "ns-viewer"
    log = open(tmp_path / "viewer.log", "w")
    proc = subprocess.Popen([str(exe), "--load-config", str(trained_run), "--viewer.websocket-host", "127.0.0.1",
                             "--viewer.websocket-port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        text = instance_names(tiny_scene)[2]
        camera = _camera_message(trained_pipeline, 0)
        status, images = asyncio.run(_drive(port, camera, text))
        assert status is not None and "best leaf" in status, (status, (tmp_path / "viewer.log").read_text()[-3000:])
        assert images, ("the viewer sent no render after the switch to the selection",
                        (tmp_path / "viewer.log").read_text()[-3000:])
        img = np.asarray(Image.open(io.BytesIO(images[-1])).convert("RGB")).astype(np.float32) / 255
        # the selection is rendered alone on white: some object pixels, most of the frame background
        object_share = float((img.min(-1) < 0.8).mean())
        assert 0.002 < object_share < 0.5, object_share
        log.flush()
        said = (tmp_path / "viewer.log").read_text()
        assert f"Open the viewer (text queries under Custom Elements) at http://127.0.0.1:{port}" in said, said[-3000:]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_the_viewer_address_is_one_a_browser_opens():
    from oig_nerfstudio.query.viewer import viewer_address

    line = viewer_address("0.0.0.0", 7007)
    assert "http://127.0.0.1:7007" in line and "0.0.0.0" not in line and "ssh -L 7007:127.0.0.1:7007" in line
    assert viewer_address("10.1.2.3", 8080).endswith("at http://10.1.2.3:8080")
