"""Renders the example frames shown in the README: the camera and the LiDAR BEV of a real SUMO route and of a
highway-env route, taken from logs written by pd-collect.

    python docs/render_examples.py            # writes docs/img/*.png
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.reader import RouteLog
from promptdrive.collector.sensors.codecs import bev_picture
from promptdrive.collector.sensors.lidar import LidarSpec

OUT = Path(__file__).resolve().parent / "img"


def frame_of(sim: str, town: str, seed: int):
    """The frame of a fresh one-route run with the most road users in front of the ego (within 40 m)."""
    out = Path(tempfile.mkdtemp(prefix="pd-examples-")) / "run"
    collect(CollectConfig(routes=1, simulator=sim, towns=[town], seed=seed, route_length=300.0), out, 1, quiet=True)
    log = RouteLog(next((out / "routes").glob("*.mcap")))
    frames = list(log.frames())
    f = max(frames, key=lambda f: sum(o.cls != "static" and 0 < o.x < 40 and abs(o.y) < 15 for o in f.objects))
    camera = cv2.imdecode(np.frombuffer(f.camera_jpeg, np.uint8), cv2.IMREAD_COLOR)
    return f, camera, bev_picture(f.range_cm, LidarSpec())


def main() -> int:
    OUT.mkdir(exist_ok=True)
    for name, sim, town, seed in (("sumo", "sumo", "grid-v1", 1), ("highway", "highway", "highway-v1", 6)):
        f, camera, bev_img = frame_of(sim, town, seed)
        cv2.imwrite(str(OUT / f"{name}-camera.png"), camera)
        cv2.imwrite(str(OUT / f"{name}-bev.png"), bev_img)
        print(f"{name}: {f.town} route {f.route} frame {f.index} ({f.weather}), {len(f.objects)} objects, "
              f"reason: {f.reason} -> docs/img/{name}-camera.png, {name}-bev.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
