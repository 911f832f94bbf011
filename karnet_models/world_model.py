"""The world model at horizons: KARNet rolled open loop, scored against what needs no learning.

For every window of `context + max(horizons)` frames of a split: the model reads the first `context`
frames, then feeds its own predictions back (`KARNet.rollout`, conditioned on the EKF states of the
frames it stands for: the car's own motion, what a planner asking "what will I see if I drive so" knows),
and its decoded prediction of frame context + h is scored with MS-SSIM against the true frame, for each
horizon h. Beside it, on the same targets:

- copy_last: the last context frame itself ("nothing changes");
- latent_copy: the autoencoder's reconstruction of the last context frame (the latent copied: where a
  predicted change of zero starts);
- ae_ceiling: the autoencoder's reconstruction of the target frame itself (no prediction through the
  decoder can beat it by much);
- ego_warp: the last context frame moved by the EKF's motion between the two frames, a rigid shift and
  turn of the heading-up picture about the car (the "physics only" answer; static road right, other
  cars wrong); only for heading-up highway datasets, whose picture geometry the recipe records.

The model's frame is also read out with the last frame's detail carried (`DETAIL_WEIGHTS`): the decoded
prediction plus w x (the last context frame - its own reconstruction), the texture the autoencoder's
bottleneck drops, which stays in place for a few frames. w = 0 is the decoded prediction; w = 1 adds
the whole error (at 1 frame close to the last frame plus the predicted change). The weight per horizon
is fitted on one split (`WindowScores.detail_weights`, the validation split) and scored on another.

Horizons are frames; `frame_interval_s` gives them in seconds at the dataset's own camera rate.
Per-window scores are kept (`WindowScores`) so an experiment can draw intervals over seeds and windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from karnet_data.format.dataset import Dataset
from karnet_models.autoencoder import Autoencoder
from karnet_models.errors import WindowError
from karnet_models.karnet import KARNet
from karnet_models.losses import ms_ssim_each
from karnet_models.windows import (
    FrameIndex,
    Normaliser,
    StateForm,
    WindowDataset,
    collate_windows,
    span_frames,
)

HORIZONS = (1, 2, 5, 10, 20)  # frames: 50 ms to 1 s at 20 Hz
CONTEXT = 4  # frames read before the rollout: KARNet's T
BASELINES = ("copy_last", "latent_copy", "ae_ceiling", "ego_warp")
DETAIL_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)  # shares of the last frame's reconstruction error carried
DETAIL_FIT_SPLIT = "validation"  # where the detail weights are fitted
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class WindowScores:
    """(W, len(horizons)) MS-SSIM of each scored window at each horizon, per series."""

    horizons: tuple[int, ...]
    frame_interval_s: float
    model: FloatArray
    baselines: dict[str, FloatArray]  # ego_warp absent where the geometry is unknown
    detail: FloatArray  # (W, len(horizons), len(DETAIL_WEIGHTS)): the model with the last frame's detail

    def detail_weights(self) -> tuple[float, ...]:
        """Per horizon, the DETAIL_WEIGHTS entry with the best mean score on these windows."""
        return tuple(DETAIL_WEIGHTS[int(i)] for i in self.detail.mean(axis=0).argmax(axis=1))

    def with_detail(self, weights: tuple[float, ...]) -> FloatArray:
        """(W, len(horizons)) the model read out with the last frame's detail at `weights` (one a horizon,
        each in DETAIL_WEIGHTS: fitted on another split's windows)."""
        if len(weights) != len(self.horizons):
            raise ValueError(f"{len(weights)} detail weights for {len(self.horizons)} horizons")
        columns = [DETAIL_WEIGHTS.index(w) for w in weights]
        return self.detail[:, np.arange(len(self.horizons)), columns]

    def summary(self, detail_weights: tuple[float, ...] | None = None) -> dict[str, Any]:
        """{"horizon_<n>": {"msssim_mean", "seconds"}} of the model, and per baseline; with
        `detail_weights` also the model with the last frame's detail ("detail": weights and means)."""

        def means(values: FloatArray) -> dict[str, Any]:
            return {
                f"horizon_{h}": {
                    "msssim_mean": float(values[:, i].mean()),
                    "seconds": h * self.frame_interval_s,
                }
                for i, h in enumerate(self.horizons)
            }

        return {
            "horizons": list(self.horizons),
            "horizons_s": [h * self.frame_interval_s for h in self.horizons],
            "windows": len(self.model),
            "model": means(self.model),
            "baselines": {name: means(values) for name, values in self.baselines.items()},
            **(
                {"detail": {"weights": list(detail_weights), **means(self.with_detail(detail_weights))}}
                if detail_weights is not None
                else {}
            ),
        }


@dataclass(frozen=True)
class HeadingUpCamera:
    """Where the car sits in a heading-up picture and its scale: what the ego warp needs."""

    px_per_m: float  # at the model's frame size
    ego_px: tuple[float, float]  # (column, row) of the car, facing up

    @staticmethod
    def of(dataset: Dataset, size: int) -> HeadingUpCamera | None:
        """The camera of a heading-up highway dataset at frames of side `size` (None for any other)."""
        source = dataset.recipe.source or {}
        if source.get("name") != "highway" or source.get("view", "heading_up") != "heading_up":
            return None
        side = float(source.get("image_px", dataset.info.image.width))
        scale = float(source.get("scaling_px_per_m", 5.5)) * size / side  # the render keeps its px/m
        return HeadingUpCamera(scale, (size / 2.0, size * 7.0 / 8.0))  # rollout.render_camera's placement

    def warp(
        self, frame: npt.NDArray[np.uint8], start: FloatArray, end: FloatArray, fill: int
    ) -> npt.NDArray[np.uint8]:
        """`frame` seen from pose `end` instead of `start` ([east, north, heading] each)."""
        matrix = self.matrix(start, end)
        return np.asarray(
            cv2.warpAffine(frame, matrix, frame.shape[::-1], flags=cv2.INTER_LINEAR, borderValue=fill),
            np.uint8,
        )

    def matrix(self, start: FloatArray, end: FloatArray) -> FloatArray:
        """2x3 affine map of pixels seen from `start` to pixels seen from `end`."""
        cx, cy = self.ego_px
        s = self.px_per_m
        to_car = np.array(
            [[0.0, -1.0 / s, cy / s], [-1.0 / s, 0.0, cx / s], [0.0, 0.0, 1.0]]
        )  # px -> (fwd, left)
        from_car = np.linalg.inv(to_car)
        relative = np.linalg.inv(_pose(end)) @ _pose(start)  # the car's frame at start -> at end
        matrix: FloatArray = (from_car @ relative @ to_car)[:2]
        return matrix


def _pose(pose: FloatArray) -> FloatArray:
    """3x3 map from the car's frame (x forward, y left) at `pose` = [east, north, heading] to ENU."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0.0, 0.0, 1.0]])


def poses(states: FloatArray) -> FloatArray:
    """(N, 3) [east, north, heading] from EKF rows [east, north, v_east, v_north] (heading of v)."""
    return np.column_stack([states[:, 0], states[:, 1], np.arctan2(states[:, 3], states[:, 2])])


@torch.no_grad()
def horizon_scores(
    model: KARNet,
    dataset: Dataset,
    split: str = "test",
    *,
    normaliser: Normaliser,
    autoencoder: Autoencoder | None = None,
    horizons: tuple[int, ...] = HORIZONS,
    context: int = CONTEXT,
    max_windows: int | None = None,
    batch_size: int = 16,
    fill: float = 0.5,
    baselines: bool = True,
) -> WindowScores:
    """Every series' MS-SSIM per window and horizon (module docstring). `autoencoder`: the one the
    baselines decode with (default the model's own); `fill`: the grey of what the warp uncovers (the
    mean train frame's mean, say); `baselines` False: the model's series alone (what fitting the detail
    weights reads), the baselines left empty."""
    size = model.config.autoencoder.image_size
    windows = WindowDataset(
        dataset, split, window=context + max(horizons), normaliser=normaliser, image_size=size
    )
    if len(windows) == 0:
        raise WindowError(
            f"{dataset.where}: the {split} split has no window of {context} + {max(horizons)} frames; "
            "pass smaller --horizons or build longer episodes"
        )
    picked = _spread(len(windows), max_windows)
    ae = autoencoder or model.autoencoder
    camera = HeadingUpCamera.of(dataset, size)
    raw = FrameIndex(dataset, StateForm.PAPER).states[:, :4] if camera is not None else None
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    ae.eval()
    series: dict[str, list[FloatArray]] = {name: [] for name in ("model", "detail", *BASELINES)}
    for start in range(0, len(picked), batch_size):
        idx = picked[start : start + batch_size]
        batch = collate_windows([windows[int(i)] for i in idx])
        frames = batch["frames"].to(device).float().div_(255.0)  # (B, C + Hmax, 1, S, S)
        scores = _batch_scores(
            model, ae, frames, batch["state_c"].to(device), batch["state_p"].to(device), horizons, context,
            baselines=baselines,
        )  # fmt: skip
        for name, values in scores.items():
            series[name].append(values)
        if camera is not None and raw is not None and baselines:
            series["ego_warp"].append(
                _warp_scores(
                    camera, batch["frames"], windows.starts[idx], raw, horizons, context, fill, device
                )
            )
    model.train(was_training)
    interval = _frame_interval_s(dataset)
    scored = {name: np.vstack(series[name]) for name in BASELINES if series[name]}
    return WindowScores(
        tuple(horizons), interval, np.vstack(series["model"]), scored, np.concatenate(series["detail"])
    )


def open_loop(model: KARNet, frames: Tensor, state_c: Tensor, state_p: Tensor, context: int) -> Tensor:
    """(B, T-1, L) latents of frames 2..T of (B, T, ...) windows: the first `context` frames encoded,
    every later step from the model's own prediction (only the context frames are read)."""
    b, total = frames.shape[:2]
    latents = model.encode(frames[:, :context])  # (B, C, L)
    steps = total - 1
    padded = torch.cat([latents, latents.new_zeros(b, steps - context, latents.shape[-1])], dim=1)
    return model.rollout(padded, state_c[:, :steps], state_p[:, :steps], context=context)


def _batch_scores(
    model: KARNet, ae: Autoencoder, frames: Tensor, state_c: Tensor, state_p: Tensor, horizons: tuple[int, ...],
    context: int, *, baselines: bool = True,
) -> dict[str, FloatArray]:  # fmt: skip
    """(B, len(horizons)) MS-SSIM of the model and the learnt-free baselines but the warp; "detail":
    (B, len(horizons), len(DETAIL_WEIGHTS)) of the model with the last frame's detail."""
    predicted = open_loop(model, frames, state_c, state_p, context)  # frames 2..
    last = frames[:, context - 1]  # (B, 1, S, S)
    dropped = last - model.autoencoder.decode(model.autoencoder.encode(last))  # what the model's AE loses
    out: dict[str, list[Tensor]] = {"model": []}
    if baselines:
        own_last = ae.decode(ae.encode(last))
        out |= {"copy_last": [], "latent_copy": [], "ae_ceiling": []}
    detail = []
    for h in horizons:
        target = frames[:, context - 1 + h]
        decoded = model.autoencoder.decode(predicted[:, context - 2 + h])
        out["model"].append(ms_ssim_each(decoded, target))
        detail.append(
            torch.stack(
                [ms_ssim_each((decoded + w * dropped).clamp(0.0, 1.0), target) for w in DETAIL_WEIGHTS], 1
            )
        )
        if baselines:
            out["copy_last"].append(ms_ssim_each(last, target))
            out["latent_copy"].append(ms_ssim_each(own_last, target))
            out["ae_ceiling"].append(ms_ssim_each(ae.decode(ae.encode(target)), target))
    scores = {name: torch.stack(values, dim=1).double().cpu().numpy() for name, values in out.items()}
    return scores | {"detail": torch.stack(detail, dim=1).double().cpu().numpy()}


def _warp_scores(
    camera: HeadingUpCamera, frames: Tensor, starts: npt.NDArray[np.int64], raw: FloatArray,
    horizons: tuple[int, ...], context: int, fill: float, device: torch.device,
) -> FloatArray:  # fmt: skip
    """(B, len(horizons)) MS-SSIM of the last context frame warped by the EKF's motion to each target."""
    images = frames[:, :, 0].numpy()  # (B, C + Hmax, S, S) uint8
    grey = round(fill * 255)
    out = np.zeros((len(starts), len(horizons)))
    for k, first in enumerate(starts):
        at = poses(raw[first : first + images.shape[1]])
        warped = [
            camera.warp(images[k, context - 1], at[context - 1], at[context - 1 + h], grey) for h in horizons
        ]
        guess = torch.from_numpy(np.stack(warped)).float().div_(255.0)[:, None].to(device)
        target = (
            torch.from_numpy(images[k, [context - 1 + h for h in horizons]])
            .float()
            .div_(255.0)[:, None]
            .to(device)
        )
        out[k] = ms_ssim_each(guess, target).double().cpu().numpy()
    return out


def _spread(n: int, limit: int | None) -> npt.NDArray[np.int64]:
    """All of n windows, or `limit` of them spread evenly (consecutive windows share most frames)."""
    if limit is None or limit >= n:
        return np.arange(n, dtype=np.int64)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(np.int64))


def _frame_interval_s(dataset: Dataset) -> float:
    fps = dataset.info.fps
    return 1.0 / fps if fps > 0 else math.nan


def to_frames(horizons_s: tuple[float, ...], fps: float) -> tuple[int, ...]:
    """Horizons in seconds as frames at `fps` (at least 1 each), in order, without repeats."""
    frames = sorted({span_frames(h, fps) for h in horizons_s})
    return tuple(frames)


@torch.no_grad()
def horizon_strip(
    model: KARNet,
    dataset: Dataset,
    path: Any,
    *,
    split: str = "test",
    normaliser: Normaliser,
    horizons: tuple[int, ...] = HORIZONS,
    context: int = CONTEXT,
    examples: int = 2,
) -> None:
    """A picture of true against predicted frames at each horizon for `examples` windows of `split`."""
    from karnet_models.plots import frame_strip

    size = model.config.autoencoder.image_size
    windows = WindowDataset(
        dataset, split, window=context + max(horizons), normaliser=normaliser, image_size=size
    )
    if len(windows) == 0:
        return
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    rows: list[tuple[str, Any]] = []
    for i in _spread(len(windows), examples):
        batch = collate_windows([windows[int(i)]])
        frames = batch["frames"].to(device).float().div_(255.0)
        state_c, state_p = batch["state_c"].to(device), batch["state_p"].to(device)
        predicted = open_loop(model, frames, state_c, state_p, context)
        picks = [context - 2 + h for h in horizons]
        decoded = model.autoencoder.decode(predicted[0, picks])  # (H, 1, S, S)
        rows += [
            (f"window {int(i)}: true", frames[0, [context - 1 + h for h in horizons], 0].cpu().numpy()),
            ("predicted", decoded[:, 0].cpu().numpy()),
        ]
    model.train(was_training)
    seconds = ", ".join(f"{h}" for h in horizons)
    frame_strip(rows, path, title=f"KARNet ({model.config.fusion}): {seconds} frames ahead of {context} read")
