"""`karnet inspect BAG_OR_FOLDER...`: what the bags hold, and whether a topic map fits them."""

from __future__ import annotations

import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.table import Table

from .common import fails_cleanly
from .options import BagPaths, JoinGap

if TYPE_CHECKING:  # imported lazily so `karnet --help` stays instant
    from karnet_data.sources.rosbag.inspect import BagReport, InspectReport


@fails_cleanly
def inspect(
    paths: BagPaths,
    topic_map: Annotated[
        bool,
        typer.Option("--topic-map", help="Print only a starter topic map (TOML) guessed from the topics."),
    ] = False,
    topics: Annotated[
        Path | None,
        typer.Option("--topics", help="Check this topic map (TOML) instead of the Udacity preset."),
    ] = None,
    join_gap_s: JoinGap = 5.0,
) -> None:
    """Topics, types, counts, rates and time span of each bag; how the files group into drives;
    which topics of the Udacity preset (or of --topics MAP.toml) were found.

    Drives are grouped as `karnet ingest` groups them: bags of one folder form one drive while each
    starts no later than --join-gap-s after the previous ones end; a longer pause, or another
    folder, starts a new drive.

    `karnet inspect BAGS --topic-map > car.toml` writes a starter map for `karnet ingest rosbag`.
    """
    from karnet_data.sources.rosbag.inspect import inspect_bags, starter_topic_map
    from karnet_data.sources.rosbag.topic_map import load_topic_map
    from karnet_data.sources.rosbag.udacity import udacity_topic_map

    chosen = load_topic_map(topics) if topics else udacity_topic_map()
    report = inspect_bags(paths, chosen, join_gap_s=join_gap_s)
    if topic_map:
        typer.echo(starter_topic_map(report.topic_types()), nl=False)
        return
    out = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 200)  # piped: do not fold topics
    for bag in report.bags + report.not_ros:
        out.print(_bag_table(bag))
    for bag in report.not_ros:  # karnet's own MCAP exports: listed, but not ROS bags to ingest
        out.print(f"{bag.path}: not a ROS bag ({bag.kind}), e.g. a karnet export: open it in Foxglove")
    if report.bags:
        out.print(_drives_table(report.drives))
        out.print(_matches_table(report))


def _utc(t_ns: int | None) -> str:
    if not t_ns:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _bag_table(bag: BagReport) -> Table:
    title = (
        f"{bag.path}  ({bag.kind}, chunks: {bag.compression}, {bag.message_count} messages, "
        f"{bag.duration_s:.1f} s from {_utc(bag.start_ns)} UTC)"
    )
    table = Table(title=title, title_justify="left")
    for column in ("topic", "type", "count", "rate Hz", "first +s", "definition"):
        numeric = column in ("count", "rate Hz", "first +s")
        table.add_column(column, justify="right" if numeric else "left", overflow="fold")
    for t in bag.topics:
        rate = f"{t.rate_hz:.2f}" if t.rate_hz is not None else "-"
        first = f"{(t.first_ns - bag.start_ns) / 1e9:.3f}" if t.first_ns is not None else "-"
        table.add_row(t.topic, t.msgtype, str(t.count), rate, first, t.definition)
    if not bag.topics:
        table.add_row("(no messages)", "", "0", "-", "-", "")
    return table


def _drives_table(drives: list[tuple[str, list[str]]]) -> Table:
    table = Table(title="drives (one episode each)", title_justify="left")
    table.add_column("drive id", overflow="fold")
    table.add_column("bags", overflow="fold")
    for drive_id, files in drives:
        table.add_row(drive_id, "\n".join(files))
    return table


def _matches_table(report: InspectReport) -> Table:
    table = Table(title=f"topic map {report.topic_map!r}", title_justify="left")
    for column in ("stream", "found", "candidates (preference order)", "required"):
        table.add_column(column, overflow="fold")
    for m in report.matches:
        found = m.found or ("[red]MISSING[/]" if m.required else "-")
        table.add_row(m.stream, found, ", ".join(m.candidates), "yes" if m.required else "no")
    return table
