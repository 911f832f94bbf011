"""A contact sheet of one episode (`karnet dataset show`): a PNG for people who would rather look than read.

Three panels: frames evenly spaced over the episode, each labelled with its time, action class and
steering/acceleration; the EKF track (`ekf_corrected` east/north) against the GNSS fixes, converted to
the same ENU frame at the episode's EKF origin (meta/episodes.parquet); and the class timeline over the
steering and acceleration traces, the split blocks shaded. Left out of --out, the sheet is the dataset's
own derived file `sheets/<episode>.png`, listed in the manifest and linked from the card.

matplotlib's object API (Figure + Agg canvas), imported when a sheet is drawn: no global backend.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from karnet_data.errors import DatasetError, writing
from karnet_data.export.overwrite import PNG_TEXT, karnet_sheet, refuse_existing
from karnet_data.files import discard
from karnet_data.format.dataset import Dataset
from karnet_data.format.images import decode_image, image_bytes
from karnet_data.format.metadata import EpisodeRow
from karnet_data.format.schema import GNSS_FIELDS, NUM_CLASSES, SHEETS_DIR
from karnet_data.records import FloatArray
from karnet_data.stages.actions import class_table
from karnet_data.stages.geo import geodetic_to_enu

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure, SubFigure

IntArray = npt.NDArray[np.int64]
SHEET_FRAMES = 12  # frames on a sheet: 3 rows of 4
_COLUMNS = ("episode_id", "t_ns", "frame_index", "steering_rad", "accel_mps2", "action_class",
            "ekf_corrected", "split", *GNSS_FIELDS)  # fmt: skip
_SPLIT_COLOURS = {"train": "tab:blue", "validation": "tab:orange", "val": "tab:orange", "test": "tab:green"}


@dataclass(frozen=True)
class EpisodeView:
    """What a sheet draws of one episode, as arrays in time order."""

    episode_id: str
    t_s: FloatArray  # (N,) since the episode's first frame
    frame_index: IntArray
    steering_rad: FloatArray
    accel_mps2: FloatArray
    action_class: IntArray
    track_m: FloatArray  # (N, 2) EKF corrected east, north
    fixes_m: FloatArray  # (F, 2) GNSS fixes in the EKF frame (frames whose fix was fresh)
    split: tuple[str, ...]
    images: list[bytes]  # encoded frames, decoded only for those drawn


def sheet_path(ds: Dataset, episode_id: str) -> Path:
    """Where `karnet dataset show DIR --episode ID` writes without --out: DIR/sheets/ID.png."""
    return ds.root / SHEETS_DIR / f"{episode_id}.png"


def first_episode(ds: Dataset) -> str:
    ids = ds.episodes().column("episode_id").to_pylist()
    if not ids:
        raise DatasetError(f"{ds.root}: holds no episodes; build it again with `karnet ingest`")
    return str(ids[0])


def write_sheet(
    ds: Dataset, episode_id: str, out: Path, *, overwrite: bool = False, frames: int = SHEET_FRAMES
) -> Path:
    """Draw the sheet of `episode_id` into `out`, replaced only once whole and only with `overwrite`:
    then only a sheet karnet drew (its PNG text says so) or the dataset's own listed sheet, never
    another file. A full or read-only disk is one WriteError naming `out`."""
    if out.is_dir():
        raise DatasetError(f"{out}: is a folder; pass a file name such as {out / (episode_id + '.png')}")
    refuse_existing([out], overwrite, lambda path: karnet_sheet(path) or _listed(ds, path), "a contact sheet")
    view = read_episode(ds, episode_id)
    fig = draw_sheet(view, title=f"{ds.root.name}: episode {episode_id}", frames=frames)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        with writing(out):
            out.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(tmp, dpi=80, format="png", metadata=PNG_TEXT)
            os.replace(tmp, out)  # a stop mid-write leaves no half picture at `out`
    finally:
        discard(tmp)
    return out


def _listed(ds: Dataset, path: Path) -> bool:
    """`path` is one of the dataset's own sheets, listed in its manifest (older ones carry no PNG text)."""
    try:
        relpath = path.resolve().relative_to(ds.root.resolve()).as_posix()
    except ValueError:
        return False
    return relpath.startswith(f"{SHEETS_DIR}/") and any(e.path == relpath for e in ds.manifest.files)


# --- reading --------------------------------------------------------------------------------------


def _frames(ds: Dataset, row: EpisodeRow) -> pa.Table:
    """The episode's frames from its shards (one per split it has frames in), in time order."""
    parts = []
    for relpath in row.shards:
        table = ds.read_shard(relpath, [*_COLUMNS, "image"]).table  # sha256 checked on the first read
        mask = np.asarray(table.column("episode_id").to_numpy(zero_copy_only=False) == row.episode_id)
        parts.append(table.filter(pa.array(mask)))
    frames = pa.concat_tables(parts)
    if frames.num_rows == 0:
        raise DatasetError(f"{ds.root}: episode {row.episode_id!r} has no frames in its shards")
    return frames.sort_by("t_ns")


def read_episode(ds: Dataset, episode_id: str) -> EpisodeView:
    row = ds.episode(episode_id)
    table = _frames(ds, row)
    t_ns = table.column("t_ns").to_numpy()
    corrected = np.asarray(table.column("ekf_corrected").to_pylist(), dtype=np.float64)  # (N, 4)
    lat, lon, alt = (table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in GNSS_FIELDS)
    fresh = ~(np.isnan(lat) | np.isnan(lon) | np.isnan(alt))  # null (stale) fixes read as NaN
    origin = (row.ekf_origin_lat_deg, row.ekf_origin_lon_deg, row.ekf_origin_alt_m)
    if fresh.any():
        fixes = geodetic_to_enu(lat[fresh], lon[fresh], alt[fresh], origin)[:, :2]
    else:  # a drive without fresh GNSS fixes: the track alone
        fixes = np.empty((0, 2))
    return EpisodeView(
        episode_id=episode_id,
        t_s=(t_ns - t_ns[0]) / 1e9,
        frame_index=table.column("frame_index").to_numpy().astype(np.int64),
        steering_rad=table.column("steering_rad").to_numpy(),
        accel_mps2=table.column("accel_mps2").to_numpy(),
        action_class=table.column("action_class").to_numpy().astype(np.int64),
        track_m=corrected[:, :2],
        fixes_m=fixes,
        split=tuple(str(s) for s in table.column("split").to_pylist()),
        images=image_bytes(table.column("image")),
    )


# --- drawing --------------------------------------------------------------------------------------


def picked_frames(count: int, wanted: int = SHEET_FRAMES) -> list[int]:
    """`wanted` row numbers spread evenly from the first frame to the last (all, if fewer)."""
    n = min(wanted, count)
    return sorted({round(i * (count - 1) / max(n - 1, 1)) for i in range(n)})


def _labels() -> list[str]:
    return [str(r["label"]) for r in class_table()]


def draw_sheet(view: EpisodeView, *, title: str, frames: int = SHEET_FRAMES) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    picked = picked_frames(len(view.t_s), frames)
    fig = Figure(figsize=(15, 16), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = np.asarray(fig.subfigures(2, 1, height_ratios=[3.4, 2.0])).ravel()  # (2,) SubFigure
    _frame_grid(top, view, picked)
    left, right = np.asarray(bottom.subfigures(1, 2, width_ratios=[1.0, 1.5])).ravel()
    _track(left.add_subplot(), view, picked)
    _timeline(right, view, picked)
    splits = ", ".join(dict.fromkeys(view.split))
    fig.suptitle(
        f"{title}: {len(view.t_s)} frames over {view.t_s[-1]:.2f} s ({splits})", fontsize=16, weight="bold"
    )
    return fig


def _frame_grid(sub: SubFigure, view: EpisodeView, picked: Sequence[int]) -> None:
    labels = _labels()
    columns = 4
    rows = max(1, -(-len(picked) // columns))
    axes = sub.subplots(rows, columns, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, i in zip(axes.flat, picked, strict=False):
        image = decode_image(view.images[i], view.episode_id)
        ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        c = int(view.action_class[i])
        ax.set_title(
            f"t {view.t_s[i]:.2f} s  (frame {view.frame_index[i]})\n{c}: {labels[c]}\n"
            f"steer {view.steering_rad[i]:+.3f} rad   acc {view.accel_mps2[i]:+.2f} m/s²",
            fontsize=11,
        )


def _track(ax: Axes, view: EpisodeView, picked: Sequence[int]) -> None:
    east, north = view.track_m[:, 0], view.track_m[:, 1]
    if len(view.fixes_m):
        ax.plot(*view.fixes_m.T, "o", ms=4, color="tab:red", alpha=0.5, label="GNSS fixes")
    ax.plot(east, north, "-", color="black", lw=1.5, label="EKF corrected")
    ax.plot(east[0], north[0], "^", ms=10, color="tab:green", label="start")
    ax.plot(east[-1], north[-1], "s", ms=9, color="tab:purple", label="end")
    for n, i in enumerate(picked, start=1):  # the frames of the grid, numbered in reading order
        ax.annotate(str(n), (east[i], north[i]), fontsize=9, xytext=(4, 4), textcoords="offset points")
    ax.plot(east[list(picked)], north[list(picked)], ".", color="tab:blue", ms=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.set_title("track in the EKF's ENU frame (numbers: the frames above)", fontsize=12)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="best")


def _timeline(sub: SubFigure, view: EpisodeView, picked: Sequence[int]) -> None:
    classes, signals = sub.subplots(2, 1, sharex=True, height_ratios=[1.2, 1.0])
    t = view.t_s
    _shade_splits(classes, view)
    classes.step(t, view.action_class, where="post", color="black", lw=1.2)
    classes.set_yticks(range(NUM_CLASSES), [f"{c} {name}" for c, name in enumerate(_labels())], fontsize=8)
    classes.set_ylim(-0.5, NUM_CLASSES - 0.5)
    classes.set_title("action class over time (shading: split)", fontsize=12)
    classes.legend(fontsize=8, loc="upper right")
    signals.plot(t, view.steering_rad, color="tab:blue", label="steering, rad")
    signals.set_ylabel("steering, rad", color="tab:blue")
    accel = signals.twinx()
    accel.plot(t, view.accel_mps2, color="tab:orange", label="acceleration, m/s²")
    accel.set_ylabel("acceleration, m/s²", color="tab:orange")
    signals.set_xlabel("time since the first frame, s")
    for ax in (classes, signals):
        for i in picked:
            ax.axvline(t[i], color="grey", lw=0.6, ls=":")
        ax.grid(alpha=0.3)


def _shade_splits(ax: Axes, view: EpisodeView) -> None:
    """One shaded span per contiguous block of a split, labelled once per split."""
    t, seen = view.t_s, set()
    start = 0
    for k in range(1, len(t) + 1):
        if k == len(t) or view.split[k] != view.split[start]:
            name = view.split[start]
            end = t[k] if k < len(t) else t[-1]
            colour = _SPLIT_COLOURS.get(name, "tab:grey")
            ax.axvspan(t[start], end, color=colour, alpha=0.12, label=None if name in seen else name)
            seen.add(name)
            start = k
