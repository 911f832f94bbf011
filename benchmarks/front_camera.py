"""ms/frame of the forward camera (`front_camera.render_front`) against today's heading-up render.

Both are timed on the same simulator states of one autopilot rollout per environment (seed 0), a frame
every sim_hz / camera_hz steps from reset, each render called once untimed first (pygame's display and
the lane cache are built there). Prints the median over --frames frames of each and their ratio. No
warm-up: on highway-v0 the traffic outruns the slower autopilot within about 8 s, and frames with cars
in view are the ones that cost most (and show most).

    python benchmarks/front_camera.py [--frames 200] [--sheet /tmp/front_camera_examples.png]

--sheet also writes a contact image: per environment a row of forward frames, and below it the
heading-up frames of the same states.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np
from bench_env import load_average

from karnet_data.sources.highway import rollout as highway
from karnet_data.sources.highway.front_camera import FrontCameraConfig, render_front
from karnet_data.sources.highway.rollout import HighwayConfig

ENVS = ("racetrack-v0", "highway-v0")
SHEET_EVERY = 40  # frames between two columns of the contact image


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def measure(
    env_id: str, frames: int, camera: FrontCameraConfig
) -> tuple[list[float], list[float], list[np.ndarray]]:
    """Per-frame seconds of (heading-up, front) and the frames the contact image shows."""
    config = HighwayConfig(env_id=env_id)
    every = config.sim_hz // config.camera_hz
    top_s, front_s, shown = [], [], []
    with highway.restored_vehicle_classes():
        env = highway.make_env(config)
        try:
            sim = env.unwrapped
            sim.reset(seed=0)
            ego = highway.autopilot(sim, np.random.default_rng(0), config)
            highway.render_camera(sim, ego, config)
            render_front(sim.road, ego, camera)
            for k in range(frames):
                start = time.perf_counter()
                top = highway.render_camera(sim, ego, config)
                middle = time.perf_counter()
                front = render_front(sim.road, ego, camera)
                top_s.append(middle - start)
                front_s.append(time.perf_counter() - middle)
                if k % SHEET_EVERY == 0:
                    shown.append(np.vstack([front, cv2.resize(top, front.shape[::-1])]))
                for _ in range(every):
                    sim.road.act()
                    sim.road.step(1 / config.sim_hz)
                if ego.crashed or not ego.on_road:
                    break
        finally:
            env.close()
    return top_s, front_s, shown


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--sheet", type=Path, default=None)
    args = parser.parse_args()
    camera = FrontCameraConfig()
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"{now}; {os.cpu_count()} CPUs ({cpu_model()}); load {load_average()}; {camera.image_px} px")
    rows = []
    for env_id in ENVS:
        top_s, front_s, shown = measure(env_id, args.frames, camera)
        top_ms, front_ms = 1e3 * float(np.median(top_s)), 1e3 * float(np.median(front_s))
        print(
            f"{env_id:13s} {len(front_s)} frames  heading-up {top_ms:6.2f} ms/frame  "
            f"front {front_ms:6.2f} ms/frame  front/heading-up {front_ms / top_ms:.2f}"
        )
        rows.append(np.hstack(shown))
    print(f"load after: {load_average()}")
    if args.sheet is not None:
        width = max(row.shape[1] for row in rows)
        padded = [np.pad(row, ((0, 4), (0, width - row.shape[1])), constant_values=255) for row in rows]
        cv2.imwrite(str(args.sheet), np.vstack(padded))
        print(f"contact image: {args.sheet}")


if __name__ == "__main__":
    main()
