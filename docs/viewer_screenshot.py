"""Screenshot of ns-viewer answering a text query, taken in headless Chromium (Debian's ``chromium``).

    python docs/viewer_screenshot.py --load-config outputs/.../config.yml --text "purple egg" \
        --out docs/viewer_query.png

Starts ``ns-viewer`` on 127.0.0.1, sets the query and the output ("selection_overlay") through the
viewer's own websocket protocol (as tests/test_viewer.py does), then lets Chromium open the viewer
page and saves what it shows.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def set_query(port: int, camera: dict, text: str, output: str) -> str:
    import msgspec
    import websockets

    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                break
        except OSError:
            await asyncio.sleep(1.0)
    ids, values = {}, {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=60) as ws:

        async def pump(until, seconds):
            end = time.time() + seconds
            while time.time() < end and not until():
                try:
                    raw = await asyncio.wait_for(ws.recv(), timeout=1.0)
                except asyncio.TimeoutError:
                    continue
                for m in msgspec.msgpack.decode(raw):
                    if m.get("type", "").startswith("GuiAdd") and "label" in m:
                        ids[m["label"]] = m["id"]
                    elif m.get("type") == "GuiUpdateMessage" and "value" in m.get("updates", {}):
                        values[m["id"]] = m["updates"]["value"]

        await pump(lambda: "Query" in ids and "Output type" in ids, 120)
        await ws.send(msgspec.msgpack.encode(camera))
        await asyncio.sleep(2.0)
        await ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "id": ids["Query"], "updates": {"value": text}}))
        await pump(lambda: "best leaf" in str(values.get(ids.get("Query status"), "")), 60)
        await asyncio.sleep(2.0)
        await ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "id": ids["Output type"],
                                              "updates": {"value": output}}))
        await asyncio.sleep(2.0)
        return str(values.get(ids.get("Query status")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load-config", type=Path, required=True)
    ap.add_argument("--text", required=True)
    ap.add_argument("--output-type", default="selection_overlay")
    ap.add_argument("--out", type=Path, default=Path("docs/viewer_query.png"))
    ap.add_argument("--size", default="1400,900")
    a = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from nerfstudio.utils.eval_utils import eval_setup
    from test_viewer import _camera_message  # the viewer camera of a training view

    _, pipeline, _, _ = eval_setup(a.load_config, test_mode="test")
    camera = _camera_message(pipeline, 0)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("needs Chromium: apt-get install chromium")
    port = free_port()
    exe = Path(sys.executable).parent / "ns-viewer"
    log = open("/tmp/oig_viewer_screenshot.log", "w")
    viewer = subprocess.Popen([str(exe), "--load-config", str(a.load_config), "--viewer.websocket-host", "127.0.0.1",
                               "--viewer.websocket-port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        status = asyncio.run(set_query(port, camera, a.text, a.output_type))
        print("viewer status:", status)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                        "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
                        "--disable-sync", "--no-first-run", "--disable-quic", f"--user-data-dir=/tmp/oig_chromium_{port}",
                        f"--window-size={a.size}", "--virtual-time-budget=30000", f"--screenshot={a.out.resolve()}",
                        f"http://127.0.0.1:{port}"], check=True, timeout=180)
        print("wrote", a.out)
    finally:
        viewer.terminate()
        viewer.wait(timeout=30)


if __name__ == "__main__":
    main()
