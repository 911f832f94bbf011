"""The data card: Hugging Face YAML header plus datasheet sections, generated from the meta files.

Every number comes from info.json, episodes.parquet, stats.json and provenance.json (their records,
`format.metadata.ContentMeta`), so a card can be regenerated at any time (`karnet dataset card DIR`) and
always matches the data.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

from karnet_data.errors import DatasetError
from karnet_data.format.metadata import ContentMeta, DatasetInfo, EpisodeRow, Provenance, Stats
from karnet_data.format.schema import DATA_DIR, INFO_PATH, PROVENANCE_PATH, SHEETS_DIR, SPLITS

T = TypeVar("T")

_SOURCE_TEXT = {
    "highway": (
        "Synthetic rollouts of highway-env, driven by its own IDM/MOBIL autopilot in place of the ego "
        "vehicle, which decides at the camera rate (its action held until the next frame) from a random "
        "start on the track; virtual sensors (heading-up camera, IMU, GNSS, speed) are sampled from the "
        "simulated motion with seeded noise, each sample stamped at the end of the interval it measures. "
        "The labels are the expert's: `steering_rad` and `accel_mps2` are its decision at each frame and "
        "the driving targets its plan from that frame's state, so steering pulses (where the recipe has "
        "them) are executed but never labelled."
    ),
    "udacity": "Real driving of the Udacity self-driving car (2016 Lincoln MKZ) from its public ROS1 bags.",
    "rosbag": "Real driving read from ROS bags through a user-supplied topic map.",
}


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def rebuild_command(provenance: Provenance) -> str:
    """What rebuilds the dataset: its `karnet ingest` command where flags say the whole recipe (highway),
    else `karnet dataset rebuild` of the dataset, which reads the recipe from provenance.json."""
    described = _recorded(provenance.source, f"{PROVENANCE_PATH}: source")
    if described.get("name") == "highway":
        from karnet_data.sources.highway.command import ingest_command  # lazy: the simulator's imports

        command = ingest_command(described, _recorded(provenance.config, f"{PROVENANCE_PATH}: config"))
        if command is not None:
            return command
    return "karnet dataset rebuild DIR --out NEW" + (" --sources FOLDER" if described.get("files") else "")


def _recorded(value: T | None, where: str) -> T:
    """A part of the meta files the card needs: every build writes it, a hand-made dataset may not."""
    if value is None:
        raise DatasetError(f"{where}: not recorded, so no card can be made; rebuild the dataset")
    return value


# SPDX id of each source's data: karnet's own rollouts, and the Udacity release (MIT); a user's own bags
# (`rosbag`) carry terms karnet cannot know.
LICENSES = {"highway": "mit", "udacity": "mit"}
OTHER_LICENSE = "other"


def _yaml_header(info: DatasetInfo, provenance: Provenance, version_id: str) -> str:
    source = str(info.source)
    license_id = LICENSES.get(source, OTHER_LICENSE)
    return "\n".join(
        [
            "---",
            f"license: {license_id}",
            "pretty_name: karnet " + source + " dataset",
            "task_categories:",
            "- robotics",
            "- image-classification",
            "tags:",
            "- driving",
            "- world-model",
            "- karnet",
            f"- {source}",
            "configs:",
            "- config_name: default",
            "  data_files:",
            *(f"  - split: {s}\n    path: {DATA_DIR}/{s}/*.parquet" for s in SPLITS),
            # `datasets.load_dataset(DIR)` fills `info.license` from here (it reads the Hub's top-level
            # `license` for the Hub's pages only)
            "dataset_info:",
            "  config_name: default",
            f"  license: {license_id}",
            f"karnet_format_version: '{info.format_version}'",
            f"karnet_recipe_id: {provenance.recipe_id}",
            f"karnet_version_id: {version_id}",
            f"karnet_recipe: '{rebuild_command(provenance)}'",
            "---",
            "",
        ]
    )


def _split_table(info: DatasetInfo) -> list[str]:
    lines = ["| split | episodes | frames |", "|---|---:|---:|"]
    for s in SPLITS:
        lines.append(f"| {s} | {info.splits[s].episodes} | {info.splits[s].frames} |")
    return lines


def _class_table(info: DatasetInfo) -> list[str]:
    lines = [
        "| class | steering | acceleration | label | " + " | ".join(SPLITS) + " |",
        "|---:|---|---|---|" + "---:|" * len(SPLITS),
    ]
    for row in info.class_table or []:
        c = int(row["class"])
        counts = " | ".join(str(info.class_histogram[s][c]) for s in SPLITS)
        lines.append(f"| {c} | {row['steering_bin']} | {row['accel_bin']} | {row['label']} | {counts} |")
    filled = sum(1 for c in range(9) if sum(info.class_histogram[s][c] for s in SPLITS) > 0)
    lines.append("")
    lines.append(f"{filled} of the 9 classes are present.")
    return lines


def _counts_table(title: str, counts: dict[str, int] | None) -> list[str]:
    if not counts:
        return [f"{title}: none."]
    lines = [f"| {title} | frames or samples |", "|---|---:|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(counts.items())]
    return lines


def _ekf_lines(info: DatasetInfo, provenance: Provenance) -> list[str]:
    ekf, cfg = (
        _recorded(info.ekf, f"{INFO_PATH}: ekf"),
        _recorded(provenance.config, f"{PROVENANCE_PATH}: config")["ekf"],
    )
    lines = [
        "An error-state EKF (nominal position, velocity, orientation; 9-D error state) runs once per",
        "episode, offline and in time order: the IMU predicts with each sample's real dt, GNSS position",
        "fixes correct it. Geodetic fixes are converted to east-north-up metres at each episode's first fix.",
        "",
        "| figure | value |",
        "|---|---:|",
        f"| position RMSE of `ekf_corrected` against the simulator's truth (m) | {_fmt(ekf['position_rmse_m'])} |",
        f"| speed RMSE against the simulator's truth (m/s) | {_fmt(ekf['speed_rmse_mps'])} |",
        f"| worst per-episode RMS distance to the GNSS fixes after update (m) | {_fmt(ekf['fix_residual_rms_m'])} |",
        f"| GNSS fixes used | {ekf['fixes_used']} |",
        f"| GNSS gaps longer than {cfg.get('gnss_gap_s', 'n/a')} s | {ekf['gnss_gaps']} |",
        f"| longest GNSS gap (s) | {_fmt(ekf['longest_gnss_gap_s'], 2)} |",
        "",
        "Noise parameters: " + ", ".join(f"`{k}` = {v}" for k, v in sorted(cfg.items())) + ".",
    ]
    return lines


def _episode_table(episodes: Sequence[EpisodeRow]) -> list[str]:
    lines = [
        "| episode | frames | train | validation | test | EKF pos RMSE (m) | GNSS gaps |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for e in episodes:
        frames = " | ".join(str(e.split_frames[s]) for s in SPLITS)
        lines.append(
            f"| {e.episode_id} | {e.frames} | {frames} | {_fmt(e.ekf_position_rmse_m)} | {e.gnss_gaps} |"
        )
    return lines


_EGO_TEXT = (
    "Vehicle-frame state (`karnet_data.stages.ego`), `ego_corrected` and `ego_predicted`: [speed m/s,",
    "longitudinal and lateral acceleration m/s², yaw rate rad/s] (x forward, y left), not normalised.",
    "Every state column of a frame uses only samples stamped at or before the frame (`karnet_data.stages.",
    "observe`, the same code the closed loop runs online). `ego_corrected`: |EKF velocity|, the newest",
    "IMU specific force x and y (body frame; the EKF output has no attitude), and the IMU z rate, or where",
    "the gyro is unused or reads 0 the rate of the EKF velocity's heading (backward difference; the first",
    "frame after the EKF starts takes the predicted step's rate). `ego_predicted`: the EKF's predicted",
    "step over one camera period P (the median frame interval): |predicted velocity|, (predicted -",
    "corrected velocity) / P along and across the step's mean heading, and the heading change / P. Below",
    "0.5 m/s the heading of a velocity is held from the last defined one (before any: the filter's yaw).",
)
_SPLIT_TEXT = {
    "time_blocks": "each episode cut by time into contiguous train / validation / test blocks.",
    "episodes_stratified": "whole episodes, assigned greedily from the rarest action class up so that "
    "validation and test hold the classes the data has, then filled to the frame fractions in a seeded order.",
    "episodes_random": "whole episodes in a seeded shuffle.",
}


def _stats_names(stats: Stats) -> str:
    """`name`, or `name[0..k]` for a list column, per column of stats.json in its order."""
    widths: dict[str, int] = {}
    for key in stats.columns:
        base = key.split("[")[0]
        widths[base] = widths.get(base, 0) + int("[" in key)
    return ", ".join(f"`{b}[0..{n - 1}]`" if n else f"`{b}`" for b, n in widths.items())


def sheet_files(root: Path) -> list[str]:
    """The contact sheets in a dataset (`sheets/<episode>.png`, by `karnet dataset show`), sorted."""
    return sorted(f"{SHEETS_DIR}/{p.name}" for p in (root / SHEETS_DIR).glob("*.png"))


def _sheet_lines(sheets: Sequence[str]) -> list[str]:
    if not sheets:
        return []
    links = ", ".join(f"[{Path(s).stem}]({s})" for s in sheets)
    return [
        "",
        f"Contact sheets (frames, track and class timeline; `karnet dataset show DIR -e ID`): {links}.",
    ]


def render_card(meta: ContentMeta, version_id: str, sheets: Sequence[str] = ()) -> str:
    """`sheets`: the contact sheets present (`sheet_files`), linked below the episode table."""
    info, stats, provenance, image = meta.info, meta.stats, meta.provenance, meta.info.image
    source = str(info.source)
    described = _recorded(provenance.source, f"{PROVENANCE_PATH}: source")
    config = _recorded(provenance.config, f"{PROVENANCE_PATH}: config")
    versions = _recorded(provenance.versions, f"{PROVENANCE_PATH}: versions")
    sections = [
        _yaml_header(info, provenance, version_id),
        f"# karnet dataset: {source}",
        "",
        f"- version id: `{version_id}`",
        f"- recipe id: `{provenance.recipe_id}`",
        f"- format version: {info.format_version}; built by karnet {versions.get('karnet')}",
        f"- {info.episodes} episodes, {info.frames} frames at {info.fps} Hz, "
        f"{image.width}x{image.height} grayscale {image.codec}",
        "",
        "## Motivation",
        "Training and evaluating the KARNet world model (Manjunatha et al.): an autoencoder, a GRU that",
        "predicts the next latent frame, and the vehicle state from an offline EKF, with a classifier of the",
        "driver's action as one of nine classes.",
        "",
        "## Composition",
        "One row per front-camera frame: `episode_id`, `frame_index`, `t_ns`, `image`, `steering_rad`,",
        "`accel_mps2`, `speed_mps`, `action_class`, the aligned IMU and GNSS values, `ekf_corrected` and",
        "`ekf_predicted` ([east m, north m, v_east m/s, v_north m/s], not normalised), `truth_state`",
        "(simulator only), the staleness of each aligned signal in ns, and `split`.",
        "",
        *_EGO_TEXT,
        "",
        "Driving targets (`karnet_data.stages.targets`): `waypoints` [x1, y1, x2, y2] 0.5 s and 1.0 s ahead",
        "in the car's frame (x forward, y left, m) and `speed_ahead_mps` 0.5 s ahead: from a simulator, its",
        "expert's plan from the frame's own state (the centre of its target lane at the distance its decided",
        "acceleration covers); from a real drive, the car's EKF positions ahead in the frame of the frame's",
        "own EKF pose (heading = direction of the EKF velocity) and the EKF speed;",
        "`command` (0 follow, 1 left, 2 right, 3 straight) over the next 1.0 s: where the source records",
        "lane changes (highway-env), left / right while the ego's target lane lies to that side of it",
        "(the autopilot has decided a lane change) at some step of that second, else follow (a curve is",
        "follow); for real drives, from the heading change (left / right beyond ±0.2 rad, else follow).",
        "Straight (through a junction) means nothing on a highway and needs a map: never derived. Null,",
        "never zero, where the horizon runs past the episode's last frame.",
        "",
        f"Splits ({info.split_method}): {_SPLIT_TEXT.get(str(info.split_method), '')}",
        "",
        *_split_table(info),
        "",
        "Action classes (`class = 3 * steering_bin + accel_bin`) per split:",
        "",
        *_class_table(info),
        "",
        "## Collection process",
        _SOURCE_TEXT.get(source, source),
        "",
        "Source settings: "
        + ", ".join(f"`{k}` = {v}" for k, v in sorted(described.items()) if k != "name")
        + ".",
        "",
        "## Preprocessing",
        "Every signal is aligned to the front-camera stamps (per-signal method and tolerance below); a frame",
        "whose required signal is missing or stale is dropped and counted, optional signals become null.",
        "Nothing is filled with zero. The car's measurements (IMU, GNSS, speed) take the newest sample at or",
        "before the frame (`previous`): never one from after it. The action (steering, acceleration) is the",
        "label, never an input: interpolated at the frame, or, from a simulator, the expert's decision there.",
        "",
        "Alignment: "
        + ", ".join(
            f"{name} {spec['method']} within {spec['tolerance_ms']} ms ({'required' if spec['required'] else 'optional'})"
            for name, spec in sorted(config["align"].items())
        )
        + ".",
        "",
        *_counts_table("frames dropped because of", info.dropped),
        "",
        *_counts_table("frames with a null optional signal", info.null),
        "",
        *_counts_table("stamp repairs and skips", info.repairs),
        "",
        "### EKF",
        *_ekf_lines(info, provenance),
        "",
        f"### Images\nGrayscale, {image.resize} to {image.width}x{image.height}, "
        f"{image.codec} ({'lossless' if image.codec == 'png' else 'lossy'}).",
        "",
        "### Episodes",
        *_episode_table(meta.episodes.rows),
        *_sheet_lines(sheets),
        "",
        "## Uses",
        "Pre-training the autoencoder, training KARNet with fusion none / early / late, and the nine-class",
        "action classifier (`karnet train`, `karnet eval-classifier`, `karnet reproduce`). Normalisation",
        f"constants are in `meta/stats.json` (train split only, {len(stats.columns)} columns: "
        f"{_stats_names(stats)}).",
        "Synthetic data is not a substitute for real driving in any safety argument.",
        "",
        "## Distribution",
        "Parquet shards (`data/{train,validation,test}/`, one episode per shard and split, row groups of at",
        "most 256 frames) with `meta/` (info, episodes, stats, provenance, manifest); the `configs` above let",
        "`datasets.load_dataset(DIR)` open it with decoded images. `karnet dataset verify` re-hashes every",
        "file.",
        "",
        "## Maintenance",
        f"Build it again with `{rebuild_command(provenance)}` (the header's `karnet_recipe`), or check a copy",
        "with `karnet dataset rebuild DIR --check`, which finds source files by name and sha256 next to DIR",
        "or under `--sources FOLDER`; the same sources, config and library versions give the same version",
        "id, wherever the sources lie. Library versions: "
        + ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))
        + ".",
        "",
    ]
    return "\n".join(sections)
