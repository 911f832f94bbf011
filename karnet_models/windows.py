"""Windows of T consecutive frames of one episode, read from a dataset's shards on demand.

The index is built once from the small columns (episode, time, split, label, EKF states); images are
read a row group at a time when a window first needs them, decoded, and kept in a small LRU. A window
never crosses an episode, a split change (long real drives are split into contiguous time blocks) or a
gap in `t_ns` larger than `gap_factor` times the episode's median frame interval. Its label is the
action class of its last frame (or, with `label_ahead_s`, of the frame that many seconds later in the same
segment: what the driver does next); its EKF states, in the chosen `StateForm`, are normalised with the
training statistics; its frames can be resized at load (`image_size`, cv2.INTER_AREA). `offsets` picks
some of a window's frames (frames before its last one), `WindowDataset.at_seconds` the same in seconds at
the camera rate, like LeRobot's `delta_timestamps`.

`WindowBatches` orders the windows for one epoch from (seed, epoch) alone and groups them by row group
(shuffled groups, shuffled windows within a bucket of groups), so the LRU holds what the next batches
read; it can start part-way into an epoch, which is how a resumed run sees the batches it missed.
"""

from __future__ import annotations

import enum
import itertools
import logging
import math
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pyarrow.parquet as pq
import torch
from torch import Tensor
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import Sampler

from karnet_data.errors import DatasetError
from karnet_data.format.dataset import Dataset
from karnet_data.format.images import decode_image, image_bytes
from karnet_data.format.schema import SPLITS, STATE_FORMS, STATS_PATH, TARGET_COLUMNS, split_name
from karnet_models.errors import WindowError
from karnet_models.frame_targets import WindowTargets

log = logging.getLogger(__name__)

INDEX_COLUMNS = ("episode_id", "t_ns", "split", "action_class")
STATE_DIM = 4
Batch = dict[str, Tensor]
# An offset in seconds within 1 % of a frame of a whole number of frames is that frame; others refused.
OFFSET_TOLERANCE_FRAMES = 0.01


class StateForm(enum.StrEnum):
    """Which EKF state a model reads (columns in karnet_data.format.schema.STATE_FORMS).

    paper: the paper's world-frame [east, north, v_east, v_north] (fidelity); ego: the vehicle-frame
    [speed, a_long, a_lat, yaw rate], which does not depend on where the car is or which way it heads.
    """

    PAPER = "paper"
    EGO = "ego"

    @property
    def columns(self) -> tuple[str, str]:
        corrected, predicted = STATE_FORMS[self.value]
        return corrected, predicted


@dataclass(frozen=True, kw_only=True)
class Normaliser:
    """Per-component mean and std of `[s^c (4), s^p (4)]` of one state form, from the train split's
    stats.json. The form travels with the statistics, so a run's recorded normaliser says both."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    state: StateForm = StateForm.PAPER

    @staticmethod
    def from_dataset(dataset: Dataset, state: StateForm = StateForm.PAPER) -> Normaliser:
        mean: list[float] = []
        std: list[float] = []
        for column in state.columns:
            for i in range(STATE_DIM):
                stats = dataset.column_stats(f"{column}[{i}]")
                if stats.mean is None or stats.std is None:
                    raise DatasetError(
                        f"{dataset.show(STATS_PATH)}: no train statistics for {column}[{i}] "
                        "(the train split is empty, or the dataset predates this state form); "
                        "rebuild the dataset with train episodes and the current `karnet ingest`"
                    )
                mean.append(stats.mean)
                spread = stats.std
                std.append(spread if spread > 1e-9 else 1.0)  # a constant component is only centred
        return Normaliser(mean=tuple(mean), std=tuple(std), state=state)

    def apply(self, states: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        """(N, 8) raw states -> (N, 8) normalised float32."""
        return np.asarray((states - np.asarray(self.mean)) / np.asarray(self.std), dtype=np.float32)


class FrameIndex:
    """Per-frame small columns of every shard, in shard order, and where each frame's image lives."""

    def __init__(
        self, dataset: Dataset, state: StateForm = StateForm.PAPER, *, targets: bool = False
    ) -> None:
        self.paths = [dataset.show(name) for name in dataset.info.shards]  # as messages name them
        self.store, self.names = dataset.store, tuple(dataset.info.shards)  # to open them (also remotely)
        self.state = state
        self.targets: WindowTargets | None = None  # the driving targets, read where `targets`
        columns = [*INDEX_COLUMNS, *state.columns, *(TARGET_COLUMNS if targets else ())]
        read: list[WindowTargets] = []
        episodes, t_ns, splits, labels, states = [], [], [], [], []
        shard_of, group_of, offset_of = [], [], []
        for shard, path in enumerate(self.paths):
            # the whole file read, its sha256 checked on this first read, the small columns parsed
            loaded = dataset.read_shard(dataset.info.shards[shard], columns)
            _require_columns(list(loaded.names), columns, path)
            table = loaded.table
            episodes.append(np.asarray(table["episode_id"].to_numpy(zero_copy_only=False)))
            t_ns.append(table["t_ns"].to_numpy())
            splits.append(np.asarray(table["split"].to_numpy(zero_copy_only=False)))
            labels.append(table["action_class"].to_numpy().astype(np.int64))
            states.append(np.hstack([_list_column(table[c].combine_chunks()) for c in state.columns]))
            if targets:
                read.append(WindowTargets.from_table(table))
            for group, rows in enumerate(loaded.group_rows):
                shard_of.append(np.full(rows, shard, np.int32))
                group_of.append(np.full(rows, group, np.int32))
                offset_of.append(np.arange(rows, dtype=np.int32))
        if not episodes:
            raise DatasetError(f"{dataset.where}: meta/info.json lists no shards; rebuild the dataset")
        self.episode_id = np.concatenate(episodes)
        self.t_ns = np.concatenate(t_ns).astype(np.int64)
        self.split = np.concatenate(splits)
        self.label = np.concatenate(labels)
        self.states = np.vstack(states)  # (N, 8): s^c then s^p, raw
        self.shard = np.concatenate(shard_of)
        self.row_group = np.concatenate(group_of)
        self.offset = np.concatenate(offset_of)
        # a row group's global id: consecutive (shard, row group) pairs numbered in order
        change = np.r_[True, (np.diff(self.shard) != 0) | (np.diff(self.row_group) != 0)]
        self.group_id = np.cumsum(change) - 1
        if targets:
            self.targets = WindowTargets.concatenate(read)

    def __len__(self) -> int:
        return len(self.t_ns)


def _require_columns(names: list[str], columns: list[str], path: object) -> None:
    missing = [c for c in columns if c not in names]
    if missing:
        raise DatasetError(
            f"{path}: no column(s) {', '.join(missing)}; rebuild the dataset with the current "
            "`karnet ingest` (or use --state paper)"
        )


def resize_frames(frames: npt.NDArray[np.uint8], size: int) -> npt.NDArray[np.uint8]:
    """(N, H, W) uint8 -> (N, size, size) by area averaging (what a lower-resolution camera would see)."""
    if frames.shape[1:] == (size, size):
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def segments(
    episode_id: npt.NDArray[np.object_],
    t_ns: npt.NDArray[np.int64],
    split: npt.NDArray[np.object_],
    gap_factor: float,
) -> npt.NDArray[np.int64]:
    """Segment id per frame: a new segment at each episode, split change, or gap in t_ns larger than
    `gap_factor` times the episode's median frame interval. Rows of an episode are contiguous."""
    new_episode = np.r_[True, episode_id[1:] != episode_id[:-1]]
    breaks = new_episode | np.r_[True, split[1:] != split[:-1]]
    dt = np.r_[0, np.diff(t_ns)]
    starts = np.flatnonzero(new_episode)
    for start, end in zip(starts, np.r_[starts[1:], len(t_ns)], strict=True):
        steps = dt[start + 1 : end]
        if (steps <= 0).any():
            raise DatasetError(
                f"episode {episode_id[start]}: t_ns is not strictly increasing "
                f"(frame {int(np.argmax(steps <= 0)) + 1}); rebuild the dataset"
            )
        if len(steps):
            breaks[start + 1 : end] |= steps > gap_factor * np.median(steps)
    return np.asarray(np.cumsum(breaks) - 1, dtype=np.int64)


def window_starts(segment: npt.NDArray[np.int64], window: int) -> npt.NDArray[np.int64]:
    """Rows r whose window r .. r+window-1 lies inside one segment."""
    first = np.arange(max(len(segment) - window + 1, 0), dtype=np.int64)
    return np.asarray(first[segment[first] == segment[first + window - 1]], dtype=np.int64)


def rows_ahead(
    t_ns: npt.NDArray[np.int64], segment: npt.NDArray[np.int64], ahead_s: float
) -> npt.NDArray[np.int64]:
    """Per row r, the row `ahead_s` seconds later in its segment (r itself for 0), or -1 where the
    segment ends first: the seconds become frames at the segment's own median frame interval, so a
    horizon means the same time at any camera rate."""
    rows = np.arange(len(t_ns), dtype=np.int64)
    if ahead_s == 0:
        return rows
    out = np.full(len(t_ns), -1, dtype=np.int64)
    bounds = np.flatnonzero(np.r_[True, segment[1:] != segment[:-1], True])
    for start, end in itertools.pairwise(bounds):
        if end - start < 2:
            continue
        step = max(1, round(ahead_s * 1e9 / float(np.median(np.diff(t_ns[start:end])))))
        later = rows[start:end] + step
        out[start:end] = np.where(later < end, later, -1)
    return out


def span_frames(seconds: float, fps: float, least: int = 1) -> int:
    """A span of `seconds` (a window, a horizon) as whole frames at the camera rate `fps`, rounded, at least
    `least`: unlike an offset (`frame_offsets`) a span need not land on a frame."""
    return max(least, round(seconds * fps))


def frame_offsets(offsets_s: Sequence[float], fps: float, where: str) -> tuple[int, ...]:
    """Seconds from a window's last frame as whole frames at the camera rate `fps`; a WindowError for an
    offset between two frames, naming the nearest ones that are not."""
    if not fps > 0:
        raise WindowError(f"{where}: meta/info.json gives no camera rate (fps {fps}); give window= in frames")
    out = []
    for offset_s in offsets_s:
        frames = offset_s * fps
        if abs(frames - round(frames)) > OFFSET_TOLERANCE_FRAMES:
            low, high = math.floor(frames), math.ceil(frames)
            raise WindowError(
                f"{where}: offset {offset_s:g} s is {frames:.3g} frames at {fps:g} fps, not a whole number; "
                f"the nearest are {low / fps:g} s ({low} frames) and {high / fps:g} s ({high} frames)"
            )
        out.append(round(frames))
    return tuple(out)


def _picks(offsets: Sequence[int] | None, window: int) -> npt.NDArray[np.int64]:
    """The rows of a window an item carries: `offsets` from its last frame (None: every row)."""
    if offsets is None:
        return np.arange(window, dtype=np.int64)
    picks = np.asarray(offsets, dtype=np.int64) + window - 1
    if not len(picks) or (picks < 0).any() or (picks >= window).any() or (np.diff(picks) <= 0).any():
        raise WindowError(
            f"offsets {list(offsets)}: frames from the window's last (labelled) one must increase, each in "
            f"{1 - window}..0 for a window of {window} frames"
        )
    return picks


def _list_column(column: object) -> npt.NDArray[np.float64]:
    """A fixed-size list<float64>[4] column as an (N, 4) array."""
    values = column.flatten().to_numpy()  # type: ignore[attr-defined]
    return np.asarray(values, dtype=np.float64).reshape(-1, STATE_DIM)


class WindowDataset(TorchDataset[Batch]):
    """Item i: `frames` (T, 1, H, W) uint8, `state_c` / `state_p` (T, 4) float32, `label` () int64.

    The states are those of `normaliser.state`. `image_size` resizes the frames to that side at load
    (None: as stored). `index` shares one FrameIndex between the splits of a dataset (it is built from
    the whole dataset, for one state form). `targets=True` adds the driving targets of the window's last
    frame, `waypoints` (4,) float32, `speed_ahead` () and `command` () int64, and skips windows without.
    `offsets` (frames from the last one, e.g. (-10, -5, 0)) makes T the frames picked, not `window`.
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str,
        *,
        window: int,
        normaliser: Normaliser,
        gap_factor: float = 1.5,
        cache_row_groups: int = 16,
        images: bool = True,
        index: FrameIndex | None = None,
        image_size: int | None = None,
        targets: bool = False,
        label_ahead_s: float = 0.0,
        offsets: Sequence[int] | None = None,
    ) -> None:
        split = split_name(split)  # `val`, format 1's name, still accepted
        if split not in SPLITS:
            raise WindowError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
        if window < 1:
            raise WindowError(f"window must be at least 1 frame, got {window}")
        self.root = dataset.where  # as messages name it: the folder, or the URL
        self.split = split
        self.window = window
        self.picks = _picks(offsets, window)  # rows of a window that an item carries
        if index is not None and index.state is not normaliser.state:
            raise WindowError(
                f"the shared frame index holds {index.state} states, the normaliser {normaliser.state}"
            )
        self.index = index if index is not None else FrameIndex(dataset, normaliser.state, targets=targets)
        if targets and self.index.targets is None:
            raise WindowError("the shared frame index was built without targets; build it with targets=True")
        self.states = normaliser.apply(self.index.states)
        self.image_size = (dataset.info.image.height, dataset.info.image.width)
        stored = min(self.image_size)
        if image_size is not None and (image_size < 1 or (stored and image_size > stored)):
            raise WindowError(
                f"{self.root}: --image-size {image_size} needs frames of at least that side, the dataset's are "
                f"{self.image_size[0]}x{self.image_size[1]}; pass a smaller --image-size"
            )
        self.resize_to = image_size
        index = self.index
        segment = segments(index.episode_id, index.t_ns, index.split, gap_factor)
        starts = window_starts(segment, window)
        self.starts = starts[index.split[starts] == split]  # first frame of each window
        self.targets = index.targets if targets else None  # items carry their last frame's targets
        if self.targets is not None:  # windows whose last frame has no target (the episode's end) go
            self.starts = self.starts[self.targets.valid()[self.starts + window - 1]]
        if label_ahead_s < 0:
            raise WindowError(f"label_ahead_s must be >= 0, got {label_ahead_s}")
        self.label_ahead_s = label_ahead_s
        label_rows = rows_ahead(index.t_ns, segment, label_ahead_s)[self.starts + window - 1]
        self.starts = self.starts[label_rows >= 0]  # a label past its segment's end: no window
        self.label_rows = label_rows[label_rows >= 0]  # the frame whose action each window is labelled with
        self.cache_row_groups = cache_row_groups
        self.images = images  # False: items carry an empty `frames` (inputs that need no pictures)
        self._cache: OrderedDict[tuple[int, int], npt.NDArray[np.uint8]] = OrderedDict()
        self._files: dict[int, pq.ParquetFile] = {}

    @classmethod
    def at_seconds(
        cls,
        dataset: Dataset,
        split: str,
        offsets_s: Sequence[float],
        *,
        normaliser: Normaliser,
        **options: Any,
    ) -> WindowDataset:
        """Windows whose items carry the frames `offsets_s` seconds from their last (labelled) frame, e.g.
        (-1.0, -0.5, 0.0), each a whole number of frames at the dataset's camera rate (meta/info.json's
        fps); `options` as the constructor's."""
        if not offsets_s or max(offsets_s) > 0:
            raise WindowError(
                f"offsets_s {list(offsets_s)}: seconds before (or at, 0) each window's last frame, so each <= 0"
            )
        offsets = frame_offsets(offsets_s, dataset.info.fps, dataset.where)
        window = 1 - min(offsets)
        return cls(dataset, split, window=window, normaliser=normaliser, offsets=offsets, **options)

    def __len__(self) -> int:
        return len(self.starts)

    def require(self, count: int, what: str) -> None:
        """Raise a WindowError unless the split has at least `count` windows."""
        if len(self) < count:
            raise WindowError(
                f"{self.root}: the {self.split} split has {len(self)} window(s) of {self.window} consecutive "
                f"frames, {what} needs {count}; build a larger dataset "
                f"(`karnet ingest highway --out DIR --episodes N --steps M`) or pass a smaller --batch-size"
            )

    def labels(self) -> npt.NDArray[np.int64]:
        """The label of every window: the action class `label_ahead_s` after its last frame."""
        return np.asarray(self.index.label[self.label_rows], dtype=np.int64)

    def previous_labels(self) -> npt.NDArray[np.int64]:
        """The action of the frame before each window's last one: the newest action a model could have
        seen done (the "repeat the previous action" baseline); a window of one frame has none."""
        if self.window < 2:
            raise WindowError("the previous action needs windows of at least 2 frames")
        return np.asarray(self.index.label[self.starts + self.window - 2], dtype=np.int64)

    def groups(self) -> npt.NDArray[np.int64]:
        """Row-group id of each window's first frame (what `WindowBatches` groups by)."""
        return np.asarray(self.index.group_id[self.starts], dtype=np.int64)

    def __getitem__(self, i: int) -> Batch:
        rows = self.starts[i] + self.picks  # every row of the window, or those `offsets` picked
        if self.images:
            frames = torch.from_numpy(np.stack([self._image(int(r)) for r in rows])[:, None])  # (T, 1, H, W)
        else:
            frames = torch.zeros(0, dtype=torch.uint8)
        states = self.states[rows]  # (T, 8), a copy
        item = {
            "frames": frames,
            "state_c": torch.from_numpy(states[:, :STATE_DIM].copy()),
            "state_p": torch.from_numpy(states[:, STATE_DIM:].copy()),
            "label": torch.tensor(int(self.index.label[self.label_rows[i]])),
        }
        if self.targets is not None:
            last = int(self.starts[i]) + self.window - 1
            item["waypoints"] = torch.tensor(self.targets.waypoints[last], dtype=torch.float32)  # (4,)
            item["speed_ahead"] = torch.tensor(float(self.targets.speed_ahead_mps[last]))
            item["command"] = torch.tensor(int(self.targets.command[last]))
        return item

    def _image(self, row: int) -> npt.NDArray[np.uint8]:
        key = (int(self.index.shard[row]), int(self.index.row_group[row]))
        group = self._cache.get(key)
        if group is None:
            group = self._read_group(*key)
            self._cache[key] = group
            while len(self._cache) > self.cache_row_groups:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        image: npt.NDArray[np.uint8] = group[int(self.index.offset[row])]
        return image

    def _read_group(self, shard: int, group: int) -> npt.NDArray[np.uint8]:
        path = self.index.paths[shard]
        parquet = self._files.get(shard)
        if parquet is None:
            source = self.index.store.open_input(self.index.names[shard])  # a path, or a remote file
            parquet = self._files[shard] = pq.ParquetFile(source)
        column = parquet.read_row_group(group, columns=["image"])["image"]
        frames = np.stack([decode_image(b, path) for b in image_bytes(column)])  # (rows, H, W)
        if frames.ndim != 3 or (self.image_size[0] and frames.shape[1:] != self.image_size):
            raise DatasetError(
                f"{path}: frames are {frames.shape[1:]}, meta/info.json says "
                f"{self.image_size} single-channel; rebuild the dataset"
            )
        return frames if self.resize_to is None else resize_frames(frames, self.resize_to)

    def __getstate__(self) -> dict[str, object]:
        # workers start with an empty cache and open their own files
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        state["_files"] = {}
        return state


def collate_windows(items: list[Batch]) -> Batch:
    """Stack items into a batch. numpy stacks the uint8 frames: torch.stack of many uint8 tensors
    takes ~40x longer than of float32 ones on CPU (0.4 s for 64 frames, longer than a training step)."""
    return {key: torch.from_numpy(np.stack([item[key].numpy() for item in items])) for key in items[0]}


class WindowBatches(Sampler[list[int]]):
    """Batches of window indices for one epoch, a pure function of (seed, epoch, start).

    shuffle: row groups in random order, taken `bucket` at a time, windows shuffled within a bucket;
    otherwise the windows in order. Incomplete last batches are dropped when shuffling (BatchNorm needs
    full batches), kept otherwise (evaluation sees every window).
    """

    def __init__(
        self,
        groups: npt.NDArray[np.int64],
        batch_size: int,
        *,
        seed: int,
        shuffle: bool,
        bucket: int = 8,
    ) -> None:
        self.groups = groups
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.bucket = bucket
        self.epoch = 0
        self.start = 0  # batches to skip at the start of the epoch

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = epoch
        self.start = start

    def order(self) -> npt.NDArray[np.int64]:
        if not self.shuffle:
            return np.arange(len(self.groups))
        rng = np.random.default_rng([self.seed, self.epoch])
        _, group = np.unique(self.groups, return_inverse=True)
        bucket = rng.permutation(int(group.max(initial=-1)) + 1)[group] // self.bucket
        return np.lexsort((rng.random(len(self.groups)), bucket))  # by bucket, random within

    def __len__(self) -> int:
        n = len(self.groups)
        full = n // self.batch_size if self.shuffle else -(-n // self.batch_size)
        return max(0, full - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        order = self.order()
        for b in range(self.start, self.start + len(self)):
            yield order[b * self.batch_size : (b + 1) * self.batch_size].tolist()
