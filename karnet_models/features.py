"""Frozen features: what a head (the action classifier, the waypoint network, later an RL policy) learns
from, computed from a frozen network once per split and cached in the run folder.

`FeatureInput` says what they are: `karnet`, the paper's `[l̂_{t+1}, l_t]` of a frozen KARNet (the
prediction after the window's last frame, and that frame's latent), followed where the KARNet fuses the
state by the window's normalised states it fused (T x [s^c, s^p], the `ekf` features: a head then holds
every input of its state-alone baseline, the rate of change included); `latent`, its autoencoder's l_t
alone; `ekf`, the window's normalised EKF states (T x [s^c, s^p]). `FrozenFeatures` pairs the input with
the frozen KARNet a head holds (None for `ekf`); it knows nothing of the head's class.

A head trains only its own layers, so the frozen network would give the same features at every step;
computing them once turns a stage from minutes into seconds. Each frame of the split is encoded once (a
window of T frames shares T-1 of them with its neighbour), then the GRU runs over all windows: the same
numbers as `FrozenFeatures.extract` on each window (a test pins that).

`cached` keeps OUT/features-<split>.pt with the key it was computed for: a digest of the frozen weights,
the dataset version id, the state form and the normalised states, the window, the image size, the input,
and `targets` where only windows with driving targets were kept. A file whose key differs is recomputed,
so a changed checkpoint or dataset never feeds stale features.
Under torchrun only rank 0 writes the file; another rank reads it when it already holds the key, else
computes the features in memory (no rank waits on another, and no two write one file).
"""

from __future__ import annotations

import enum
import hashlib
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from karnet_data.config import canonical_json
from karnet_data.format.dataset import Dataset
from karnet_data.format.schema import NUM_CLASSES
from karnet_models.errors import WindowError
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.windows import (
    STATE_DIM,
    Batch,
    FrameIndex,
    Normaliser,
    WindowBatches,
    WindowDataset,
    collate_windows,
)

log = logging.getLogger(__name__)

FEATURES_PATTERN = "features-{split}.pt"
FEATURES_FORMAT = 3  # 2: fused modes' features hold the last state beside the latents; 3: the window's


class FeatureInput(enum.StrEnum):
    KARNET = "karnet"
    LATENT = "latent"
    EKF = "ekf"


def feature_width(
    kind: FeatureInput, karnet: KARNetConfig | None, window: int, state_dim: int = STATE_DIM
) -> int:
    """Features per window: T x [s^c, s^p] for `ekf`, one latent for `latent`, and for `karnet` two
    latents, plus the window's T x [s^c, s^p] where the KARNet fuses the state (`sees_state`)."""
    states = window * 2 * state_dim
    if kind is FeatureInput.EKF:
        return states
    config = karnet or KARNetConfig()
    latent = config.autoencoder.latent_dim
    if kind is FeatureInput.LATENT:
        return latent
    return 2 * latent + (states if sees_state(config) else 0)


def sees_state(karnet: KARNetConfig) -> bool:
    """Whether a head on this KARNet reads the state it fused beside its latents: every fused mode."""
    return karnet.fusion is not Fusion.NONE


def mlp(widths: tuple[int, ...]) -> nn.Sequential:
    """A head's MLP: Linear layers of `widths` with a ReLU between each two (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def robust_scaling(features: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and std of (N, F) train features for a head's z-score, the std floored at a tenth of the
    median one: a feature nearly constant in train (a barely trained encoder has many) would otherwise
    scale its noise on other data by up to 1e6 (measured on the waypoint head: val L1 27 m, train 0.3 m)."""
    std = features.std(dim=0).nan_to_num(1.0) if len(features) > 1 else torch.ones(features.shape[1])
    floor = max(1e-6, 0.1 * float(std.median())) if std.numel() else 1e-6
    return features.mean(dim=0), std.clamp_min(floor)


@dataclass(frozen=True)
class FrozenFeatures:
    """A head's features: `input` from its frozen `network` (None: `ekf`, which reads no frames)."""

    input: FeatureInput
    network: KARNet | None

    @property
    def image_size(self) -> int | None:
        """The side the network reads frames at (None without a network)."""
        return self.network.config.autoencoder.image_size if self.network is not None else None

    @torch.no_grad()
    def extract(self, frames: Tensor, state_c: Tensor, state_p: Tensor) -> Tensor:
        """(B, T, 1, H, W) frames in [0, 1] and (B, T, S) normalised states -> (B, F) features."""
        if self.input is FeatureInput.EKF:
            return torch.cat([state_c, state_p], dim=-1).flatten(1)  # (B, T * 2S)
        if self.network is None:
            raise ValueError(f"{self.input} features need a frozen KARNet")
        latents = self.network.encode(frames)  # (B, T, L)
        if self.input is FeatureInput.LATENT:
            return latents[:, -1]
        predicted = self.network.predict_latents(latents, state_c, state_p)
        return with_state(
            torch.cat([predicted[:, -1], latents[:, -1]], dim=-1), state_c, state_p, self.network.config
        )  # (B, 2L [+ T 2S]): [l̂_{t+1}, l_t (, T x [s^c, s^p])]


@dataclass(frozen=True)
class SplitFeatures:
    split: str
    features: Tensor  # (N, F) float32
    labels: Tensor  # (N,) int64: the action class of each window's last frame


def _window_states(windows: WindowDataset) -> tuple[Tensor, Tensor]:
    """(W, T, S) normalised s^c and s^p of every window."""
    rows = windows.starts[:, None] + np.arange(windows.window)  # (W, T)
    states = torch.from_numpy(windows.states[rows])  # (W, T, 2S)
    half = states.shape[-1] // 2
    return states[..., :half], states[..., half:]


@torch.no_grad()
def _frame_latents(net: KARNet, frames: WindowDataset, batch_size: int, device: torch.device) -> Tensor:
    """(N, L) latent of every frame of `frames` (a window-1 dataset), in its order."""
    batches = WindowBatches(frames.groups(), batch_size, seed=0, shuffle=False)
    loader: DataLoader[Batch] = DataLoader(frames, batch_sampler=batches, collate_fn=collate_windows)
    out = []
    for batch in loader:
        images = batch["frames"].to(device).float().div_(255.0)  # (B, 1, 1, H, W): windows of one frame
        out.append(net.encode(images)[:, 0].cpu())  # (B, L)
    return torch.cat(out)


@torch.no_grad()
def compute(
    frozen: FrozenFeatures,
    windows: WindowDataset,
    frames: WindowDataset | None,
    *,
    batch_size: int = 256,
) -> SplitFeatures:
    """Features of every window of `windows`; `frames` (window 1, same split, images) feeds the network."""
    labels = torch.from_numpy(windows.labels())
    state_c, state_p = _window_states(windows)
    kind = frozen.input
    if len(windows) == 0:
        width = feature_width(kind, frozen.network.config if frozen.network else None, windows.window)
        return SplitFeatures(windows.split, torch.zeros(0, width), labels)
    if kind is FeatureInput.EKF:
        features = torch.cat([state_c, state_p], dim=-1).flatten(1)  # (W, T * 2S)
        return SplitFeatures(windows.split, features.float(), labels)
    if frozen.network is None or frames is None:
        raise WindowError(f"{kind} features need a frozen KARNet and the split's frames")
    net = frozen.network.eval()
    device = next(net.parameters()).device
    latents = _frame_latents(net, frames, batch_size, device)  # (N, L)
    position = np.searchsorted(frames.starts, windows.starts[:, None] + np.arange(windows.window))
    windowed = latents[torch.from_numpy(position)]  # (W, T, L)
    if kind is FeatureInput.LATENT:
        return SplitFeatures(windows.split, windowed[:, -1].contiguous(), labels)
    predicted = [
        net.predict_latents(
            windowed[i : i + batch_size].to(device),
            state_c[i : i + batch_size].to(device),
            state_p[i : i + batch_size].to(device),
        )[:, -1].cpu()
        for i in range(0, len(windowed), batch_size)
    ]
    features = torch.cat([torch.cat(predicted), windowed[:, -1]], dim=-1)  # (W, 2L): [l̂_{t+1}, l_t]
    return SplitFeatures(windows.split, with_state(features, state_c, state_p, net.config), labels)


def with_state(features: Tensor, state_c: Tensor, state_p: Tensor, karnet: KARNetConfig) -> Tensor:
    """`features` with the window's normalised states beside them (T x [s^c, s^p], laid out as the `ekf`
    features) where the KARNet fuses the state: the head then sees what the model fused, not only what
    survives in a 64-px frame ahead. The whole window, not its last state: the action is a change of
    speed and heading, which one state cannot show (on results/standard's features a head on the last
    state scored 0.58 balanced, on the window 0.67, the states alone 0.72)."""
    if not sees_state(karnet):
        return features
    return torch.cat([features, torch.cat([state_c, state_p], dim=-1).flatten(1).float()], dim=-1)


def weights_digest(module: nn.Module | None) -> str:
    """sha256 over a module's state dict (names and bytes); '' for none."""
    if module is None:
        return ""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def feature_key(frozen: FrozenFeatures, windows: WindowDataset, dataset_version: str) -> dict[str, object]:
    """What the features of `windows` depend on."""
    key: dict[str, object] = {
        "format": FEATURES_FORMAT,
        "input": str(frozen.input),
        "weights_sha256": weights_digest(frozen.network),
        "dataset_version_id": dataset_version,
        "split": windows.split,
        "window": windows.window,
        "state": str(windows.index.state),
        "states_sha256": hashlib.sha256(windows.states.tobytes()).hexdigest(),  # covers the normaliser
        "image_size": frozen.image_size,
    }
    if windows.targets is not None:  # only the windows whose last frame has driving targets
        key["targets"] = True
    if windows.label_ahead_s:  # other labels, and the windows whose label lies past the end dropped
        key["label_ahead_s"] = windows.label_ahead_s
    return key


def cached(path: Path, key: Mapping[str, object], make: Callable[[], SplitFeatures]) -> SplitFeatures:
    """The features stored at `path` when they were computed for `key`; else `make()` them and store them."""
    text = canonical_json(dict(key))
    if path.is_file():
        stored = torch.load(path, map_location="cpu", weights_only=True)
        if stored.get("key") == text:
            return SplitFeatures(str(key["split"]), stored["features"], stored["labels"])
        log.info("%s was computed for other weights or data: recomputing it", path)
    started = time.perf_counter()
    result = make()
    if not _writes_files():
        return result
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".pt.tmp")
    with tmp.open("wb") as handle:  # a file object: a full disk surfaces as OSError with its errno
        torch.save({"key": text, "features": result.features, "labels": result.labels}, handle)
    tmp.replace(path)
    log.info("%s: %d windows in %.1f s", path, len(result.labels), time.perf_counter() - started)
    return result


def _writes_files() -> bool:
    """False on the ranks other than 0 of a torchrun launch (RANK is set before any process group)."""
    return int(os.environ.get("RANK", "0")) == 0


class FeatureSet(TorchDataset[Batch]):
    """Precomputed features as the training loop's dataset: item i is {"features", "label"}."""

    def __init__(self, split: SplitFeatures, *, where: str) -> None:
        self.features = split.features
        self.labels = split.labels
        self.where = where

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> Batch:
        return {"features": self.features[i], "label": self.labels[i]}

    def groups(self) -> npt.NDArray[np.int64]:
        # every window its own group: the loop's batches become a plain shuffle (no images to cache)
        return np.arange(len(self.labels), dtype=np.int64)

    def label_counts(self) -> tuple[str, npt.NDArray[np.int64]]:
        """The windows of each of the nine action classes (the loop's `Labelled`)."""
        return "classes", np.bincount(self.labels.numpy(), minlength=NUM_CLASSES).astype(np.int64)

    def require(self, count: int, what: str) -> None:
        if len(self) < count:
            raise WindowError(
                f"{self.where}: {len(self)} window(s), {what} needs {count}; build a larger dataset or pass "
                "a smaller --batch-size"
            )


def split_features(
    frozen: FrozenFeatures,
    dataset: Dataset,
    split: str,
    *,
    window: int,
    normaliser: Normaliser,
    cache_dir: Path,
    index: FrameIndex | None = None,
    label_ahead_s: float = 0.0,
) -> SplitFeatures:
    """The features of every window of `split`, from OUT/features-<split>.pt when its key still holds."""
    windows = WindowDataset(
        dataset, split, window=window, normaliser=normaliser, images=False, index=index,
        label_ahead_s=label_ahead_s,
    )  # fmt: skip
    return window_features(frozen, dataset, windows, normaliser=normaliser, cache_dir=cache_dir)


def window_features(
    frozen: FrozenFeatures, dataset: Dataset, windows: WindowDataset, *, normaliser: Normaliser,
    cache_dir: Path,
) -> SplitFeatures:  # fmt: skip
    """The features of `windows` (a split's, images=False), cached as OUT/features-<split>.pt."""
    frames = None
    if frozen.input is not FeatureInput.EKF:
        frames = WindowDataset(
            dataset, windows.split, window=1, normaliser=normaliser, index=windows.index,
            image_size=frozen.image_size,
        )  # fmt: skip
    key = feature_key(frozen, windows, dataset.version_id)
    path = cache_dir / FEATURES_PATTERN.format(split=windows.split)
    return cached(path, key, lambda: compute(frozen, windows, frames))
