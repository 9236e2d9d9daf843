"""Sensor speed and size: ms per recorded frame for the camera, the LiDAR, the BEV and the encoding, and KB per
frame on disk, on real SUMO scenes (a route driven by the expert, sampled every 0.5 s).

    python benchmarks/sensors.py                  # grid-v1, 60 frames, every weather
    python benchmarks/sensors.py --town spider-v1 --frames 120
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from promptdrive.collector.backends.sumo import SumoBackend
from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.expert import Expert
from promptdrive.collector.sensors.lidar import bev, cast, decode_ranges, encode_ranges, points_from_ranges
from promptdrive.collector.sensors.rig import JPEG_QUALITY, SensorRig, lidar_boxes, scene_boxes
from promptdrive.collector.sensors.scene import town_raster
from promptdrive.collector.sensors.weather import PRESETS
from promptdrive.collector.towns import TOWNS
from promptdrive.collector.vehicle_model import BicycleModel


def scenes(town_id: str, frames: int, seed: int = 1):
    """(ego, actors, light states) every 10 ticks along expert-driven routes of the town."""
    backend, town = SumoBackend(), TOWNS[town_id]
    roadmap = backend.roadmap(town)
    out = []
    while len(out) < frames:
        route = backend.sample_route(town, seed, seed, 400.0)
        ego = backend.start_route(town, route, seed, "high")
        expert, model = Expert(route), BicycleModel()
        for tick in range(20 * 200):
            actors = backend.actors(ego)
            if tick % 10 == 0:
                out.append((ego, actors, backend.light_states(roadmap, ego)))
            if expert.tracker.index >= len(route.dense) - 5 or len(out) >= frames:
                break
            ego = model.step(ego, expert.act(ego, actors, backend.signal_states(route, expert.tracker.s)).control)
            backend.step(ego)
        seed += 1
    backend.close()
    return roadmap, out


def timed(fn, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--town", default="grid-v1")
    p.add_argument("--frames", type=int, default=60)
    args = p.parse_args()
    cv2.setNumThreads(1)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; one core, OpenCV {cv2.__version__}")
    roadmap, frames = scenes(args.town, args.frames)
    rig = SensorRig("all")
    print(f"{len(frames)} frames of {args.town}, {np.mean([len(a) for _, a, _ in frames]):.0f} actors each (mean)\n")
    print(f"{'weather':<11}{'camera':>8}{'jpeg':>7}{'lidar':>7}{'points':>8}{'bev':>6}{'all':>7} ms   {'KB jpeg':>8}")
    for name, weather in PRESETS.items():
        raster = town_raster(roadmap, weather.road_darkening)
        t = dict.fromkeys(("camera", "jpeg", "lidar", "points", "bev", "all"), 0.0)
        kb = []
        for k, (ego, actors, lights) in enumerate(frames):
            boxes = scene_boxes(actors, ego, lights)
            img = rig.camera.render(raster, ego.x, ego.y, ego.yaw, boxes, weather, k)
            t["camera"] += timed(lambda: rig.camera.render(raster, ego.x, ego.y, ego.yaw, boxes, weather, k), 3)
            t["jpeg"] += timed(lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]), 3)
            kb.append(len(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]) / 1024)
            lb = lidar_boxes(actors, ego)
            rng = np.random.default_rng(k)
            t["lidar"] += timed(lambda: encode_ranges(cast(rig.lidar, lb, weather.lidar_dropout,
                                                           weather.lidar_noise_m, rng)), 3)
            range_cm = encode_ranges(cast(rig.lidar, lb))
            t["points"] += timed(lambda: points_from_ranges(rig.lidar, decode_ranges(range_cm)), 3)
            pts = points_from_ranges(rig.lidar, decode_ranges(range_cm))
            t["bev"] += timed(lambda: bev(pts), 3)
            t["all"] += timed(lambda: rig.capture(roadmap, ego, actors, lights, weather, 0, k), 3)
        n = len(frames)
        print(f"{name:<11}{t['camera'] / n:8.2f}{t['jpeg'] / n:7.2f}{t['lidar'] / n:7.2f}{t['points'] / n:8.2f}"
              f"{t['bev'] / n:6.2f}{t['all'] / n:7.2f}      {np.mean(kb):8.1f}")

    # Size on disk: a real collection with all sensors.
    out = Path(tempfile.mkdtemp(prefix="pd-sensors-")) / "run"
    rows = collect(CollectConfig(routes=8, towns=[args.town], seed=0, sensors="all"), out, workers=1, quiet=True)
    size = sum(f.stat().st_size for f in (out / "routes").glob("*.mcap"))
    frames_on_disk = sum(r["frames"] for r in rows)
    print(f"\nlogs with all sensors: {size / frames_on_disk / 1024:.1f} KB per frame "
          f"({frames_on_disk} frames of 8 routes, weather drawn per route)")


if __name__ == "__main__":
    main()
