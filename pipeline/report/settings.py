"""The report's settings: how many frames a gallery page holds, how big its pictures are."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ReportConfig:
    """What shapes `python -m pipeline report`'s site (nothing of it shapes the shards)."""

    #: Thumbnails a gallery page holds: the first page is index.html's, so it bounds what a
    #: person's browser loads on opening the report (under 1 MB at the defaults).
    frames_per_page: int = 48
    #: Thumbnail width, px (height in the image's proportion); never wider than the image.
    thumbnail_width_px: int = 320
    #: JPEG quality (OpenCV, 0-100) of thumbnails and of the full-size pictures.
    thumbnail_quality: int = 80
    picture_quality: int = 90
    #: Frames, first in the gallery's order, whose pages also show the bird's-eye view and the
    #: occupancy picture (matplotlib: the occupancy picture's R + 1 panels cost seconds a frame;
    #: the other pages give the `make inspect` command).
    detail_frames: int = 4
    #: Shard rows decoded at a time.
    batch_rows: int = 64
