"""The report's gallery pages (thumbnails, frames worth a look first) and a page per frame.

Order: frames beside a quarantined one in their shard first (what made the neighbour fail may
touch them), then by the number of matched objects no anchor labels positive, then by the lowest
best-anchor IoU of their matched objects, then by split and id.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.io.manifest import ShardEntry
from pipeline.report.frames import FrameSummary
from pipeline.report.html import (
    esc,
    figure,
    image,
    link,
    number,
    paragraph,
    relative,
    table,
    write_page,
)
from pipeline.stats import DIFFICULTY_NAMES

FRAMES_FOLDER = "frames"
GALLERY_FOLDER = "gallery"
#: An IoU above any real one: frames without a matched object sort after every other.
NO_MATCH_IOU = 2.0


@dataclass(frozen=True)
class ModelFigure:
    """A prediction figure of a frame (predicted and true boxes), copied into the site, and the
    model's page it comes from (None when that page is not there)."""

    picture: Path
    model_page: Path | None


def quarantine_neighbours(entries: dict[str, ShardEntry]) -> set[tuple[str, str]]:
    """(split, source) of the frames next to a quarantined one in its shard's frame list."""
    found = set()
    for entry in entries.values():
        refused = {r.source for r in entry.quarantined}
        for n, source in enumerate(entry.frames):
            if source in refused:
                continue
            around = entry.frames[max(n - 1, 0) : n + 2]
            if refused.intersection(around):
                found.add((entry.split, source))
    return found


def gallery_order(
    frames: Sequence[FrameSummary], neighbours: set[tuple[str, str]]
) -> list[FrameSummary]:
    """The frames in the module docstring's order."""

    def key(frame: FrameSummary) -> tuple:
        worst = frame.worst_anchor_iou
        return (
            (frame.split, frame.source) not in neighbours,
            -frame.without_positive,
            NO_MATCH_IOU if worst is None else worst,
            frame.split,
            frame.frame_id,
        )

    return sorted(frames, key=key)


def frame_page_path(root: Path, frame: FrameSummary) -> Path:
    return root / FRAMES_FOLDER / f"{frame.key}.html"


def gallery_page_path(root: Path, number_: int) -> Path:
    """Page 1 is the front page; the others sit in gallery/."""
    return (
        root / "index.html" if number_ == 1 else root / GALLERY_FOLDER / f"page-{number_:04d}.html"
    )


def _caption(frame: FrameSummary, neighbours: set[tuple[str, str]]) -> str:
    notes = [f"{len(frame.objects)} objects", f"worst anchor IoU {number(frame.worst_anchor_iou)}"]
    if frame.without_positive:
        notes.append(f"{frame.without_positive} without a positive anchor")
    if (frame.split, frame.source) in neighbours:
        notes.append("next to a quarantined frame")
    return f"<b>{esc(frame.split)}/{esc(frame.frame_id)}</b> " + esc(", ".join(notes))


def thumbnails(
    frames: Sequence[FrameSummary], page: Path, root: Path, neighbours: set[tuple[str, str]]
) -> str:
    """A grid of thumbnails, each linking to its frame's page."""
    cells = []
    for frame in frames:
        thumb = frame.pictures["thumbnail"]
        picture = image(
            relative(thumb.path, page), f"{frame.split}/{frame.frame_id}", thumb.width, thumb.height
        )
        target = relative(frame_page_path(root, frame), page)
        cells.append(figure(f'<a href="{esc(target)}">{picture}</a>', _caption(frame, neighbours)))
    return '<div class="grid">' + "".join(cells) + "</div>"


def pager(pages: int, current: int, page: Path, root: Path) -> str:
    """Links to every gallery page (the current one as text)."""
    if pages <= 1:
        return ""
    parts = [
        esc(n) if n == current else link(relative(gallery_page_path(root, n), page), n)
        for n in range(1, pages + 1)
    ]
    return "<p>Gallery pages: " + " ".join(parts) + "</p>"


def _object_table(frame: FrameSummary) -> str:
    rows = [
        (
            o.type,
            DIFFICULTY_NAMES.get(o.difficulty, o.difficulty),
            number(o.truncated),
            o.occluded,
            number(o.depth_m, "{:.1f}"),
            "yes" if o.in_volume else "no",
            number(o.best_anchor_iou, "{:.3f}"),
            o.positive_anchors,
            o.lidar_points,
        )
        for o in frame.objects
    ]
    headers = (
        "type",
        "difficulty",
        "truncated",
        "occluded",
        "depth z m",
        "in volume",
        "best anchor IoU",
        "positive anchors",
        "LiDAR points",
    )
    return table(headers, rows, caption="Labels (DontCare regions left out)", text_columns=2)


def _picture(frame: FrameSummary, kind: str, page: Path, caption: str) -> str:
    picture = frame.pictures[kind]
    return figure(
        image(relative(picture.path, page), f"{frame.key} {kind}", picture.width, picture.height),
        esc(caption),
    )


def write_frame_page(
    frame: FrameSummary,
    root: Path,
    nav: Sequence[tuple[Path, str]],
    neighbours: set[tuple[str, str]],
    around: tuple[FrameSummary | None, ...],
    model: ModelFigure | None,
    shards: Path,
) -> Path:
    """One frame's page: facts, pictures, label table, the model's figure where there is one."""
    page = frame_page_path(root, frame)
    facts = [
        ("split", frame.split),
        ("frame", frame.frame_id),
        ("source", frame.source),
        ("dataset", frame.dataset),
        ("image", f"{frame.width} x {frame.height} px"),
    ]
    if (frame.split, frame.source) in neighbours:
        facts.append(("note", "next to a quarantined frame in its shard"))
    steps = [
        link(relative(frame_page_path(root, f), page), text)
        for f, text in zip(around, ("previous", "next"), strict=True)
        if f is not None
    ]
    parts = [f"<p>{' | '.join(steps)}</p>", table((), facts, text_columns=2)]
    parts.append('<div class="grid">')
    parts.append(
        _picture(
            frame,
            "boxes",
            page,
            "3D boxes with class and depth (green: in the "
            "cost volume, orange: outside it; grey: DontCare)",
        )
    )
    parts.append(
        _picture(
            frame, "disparity", page, "LiDAR disparity over the left image (near red, far blue)"
        )
    )
    for kind, caption in (
        ("bev", "bird's-eye view: LiDAR pixels and box footprints"),
        ("occupancy", "occupancy RoI of the object with most LiDAR pixels"),
    ):
        if kind in frame.pictures:
            parts.append(_picture(frame, kind, page, caption))
    parts.append("</div>")
    if "bev" not in frame.pictures:
        command = f"make inspect SHARDS={shards} FRAME={frame.frame_id}"
        parts.append(
            paragraph(
                f"The bird's-eye and occupancy pictures are drawn for the first "
                f"frames of the gallery only; for this one: {command}",
                note=True,
            )
        )
    parts.append(_object_table(frame))
    if model is not None:
        parts.append("<h2>The model on this frame</h2>")
        model_link = ""
        if model.model_page is not None:
            model_link = " " + link(relative(model.model_page, page), "(the model's page)")
        parts.append(
            figure(
                image(relative(model.picture, page), f"{frame.key} prediction"),
                "predicted (red) and true (green) boxes, disparity error" + model_link,
            )
        )
    return write_page(page, f"Frame {frame.split}/{frame.frame_id}", "\n".join(parts), root, nav)


def write_gallery(
    ordered: Sequence[FrameSummary],
    root: Path,
    per_page: int,
    nav: Sequence[tuple[Path, str]],
    neighbours: set[tuple[str, str]],
    front: str,
) -> list[Path]:
    """The gallery pages (page 1 the front page, after the front HTML); returns their paths."""
    pages = max(1, -(-len(ordered) // per_page))
    written = []
    for n in range(1, pages + 1):
        page = gallery_page_path(root, n)
        chunk = ordered[(n - 1) * per_page : n * per_page]
        heading = (
            f"<h2 id=gallery>Frames worth a look first ({len(ordered)} frames, "
            f"page {n} of {pages})</h2>"
        )
        body = [
            front if n == 1 else "",
            heading,
            pager(pages, n, page, root),
            thumbnails(chunk, page, root, neighbours),
            pager(pages, n, page, root),
        ]
        title = "The shard set" if n == 1 else f"Frames, page {n} of {pages}"
        written.append(write_page(page, title, "\n".join(body), root, nav))
    return written
