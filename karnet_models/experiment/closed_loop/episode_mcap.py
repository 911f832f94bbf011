"""One closed-loop episode (`karnet eval-drive --mcap DIR`) as MCAP for Foxglove.

Topics, one message per control decision, stamped with the episode's simulated time:
    /camera/front      foxglove.CompressedImage, the frame the policy saw (PNG)
    /ekf/corrected     the online EKF's [east_m, north_m, v_east_mps, v_north_mps] (null before it starts)
    /plan/waypoints    the policy's waypoints in the car's frame (x1_m, y1_m, x2_m, y2_m) and target speed
    /control           steering_rad (positive left), accel_mps2, speed_mps, command
JSON messages with sorted keys and the export's fixed header, so the bytes follow from the episode alone.
"""

from __future__ import annotations

import base64
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import cv2
import numpy as np
import numpy.typing as npt
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from karnet_data.export.mcap import (
    CAMERA_FRAME_ID,
    CAMERA_TOPIC,
    CHUNK_BYTES,
    COMPRESSED_IMAGE_SCHEMA,
    COMPRESSION,
    LIBRARY,
    PROFILE,
)
from karnet_models.experiment.closed_loop.environment import Step

EKF_FIELDS = ("east_m", "north_m", "v_east_mps", "v_north_mps")
PLAN_FIELDS = ("x1_m", "y1_m", "x2_m", "y2_m", "target_speed_mps")
CONTROL_FIELDS = ("steering_rad", "accel_mps2", "speed_mps", "command")


def _schema(title: str, fields: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": {f: {"type": ["number", "null"]} for f in fields}}


TOPICS: dict[str, tuple[str, dict[str, Any]]] = {
    CAMERA_TOPIC: ("foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
    "/ekf/corrected": ("karnet.EkfState", _schema("karnet.EkfState", EKF_FIELDS)),
    "/plan/waypoints": ("karnet.Waypoints", _schema("karnet.Waypoints", PLAN_FIELDS)),
    "/control": ("karnet.Control", _schema("karnet.Control", CONTROL_FIELDS)),
}


def _json(data: Any) -> bytes:
    import json

    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _numbers(fields: tuple[str, ...], values: Any) -> dict[str, float | None]:
    return {f: (float(v) if np.isfinite(v) else None) for f, v in zip(fields, values, strict=True)}


class DriveMcap:
    """`with DriveMcap(path) as out: out.write(step, waypoints, target_speed)` for each decision."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.stream: IO[bytes] = path.open("wb")
        self.writer = Writer(self.stream, chunk_size=CHUNK_BYTES, compression=COMPRESSION)
        self.writer.start(profile=PROFILE, library=LIBRARY)
        self.ids: dict[str, int] = {}
        for topic, (name, schema) in TOPICS.items():
            schema_id = self.writer.register_schema(
                name=name, encoding=SchemaEncoding.JSONSchema, data=_json(schema)
            )
            self.ids[topic] = self.writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
            )
        self.sequence = 0

    def write(self, step: Step, waypoints: npt.NDArray[np.float64] | None, target_speed_mps: float) -> None:
        ok, png = cv2.imencode(".png", step.frame)
        plan = np.full(len(PLAN_FIELDS), np.nan)
        if waypoints is not None:
            plan[: waypoints.size] = waypoints.reshape(-1)[: len(PLAN_FIELDS) - 1]
        plan[-1] = target_speed_mps
        control = (step.control.steering_rad, step.control.accel_mps2, step.speed_mps, step.command)
        messages = {
            CAMERA_TOPIC: {
                "timestamp": {"sec": step.t_ns // 1_000_000_000, "nsec": step.t_ns % 1_000_000_000},
                "frame_id": CAMERA_FRAME_ID,
                "data": base64.b64encode(png.tobytes() if ok else b"").decode("ascii"),
                "format": "png",
            },
            "/ekf/corrected": _numbers(EKF_FIELDS, step.corrected),
            "/plan/waypoints": _numbers(PLAN_FIELDS, plan),
            "/control": _numbers(CONTROL_FIELDS, control),
        }
        for topic, message in messages.items():
            self.writer.add_message(
                self.ids[topic], log_time=step.t_ns, data=_json(message), publish_time=step.t_ns,
                sequence=self.sequence,
            )  # fmt: skip
        self.sequence += 1

    def __enter__(self) -> DriveMcap:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves finish() unannotated
        self.stream.close()
