"""The report's front page (index.html): the shard set at a glance.

Frames per split and per dataset, shards and bytes (the manifest), the configuration and its hash
(the shards' footer metadata), when the set was finished (_SUCCESS's time) and from what (the
frame selection, when the command line recorded one), and every refused frame and stage error
with its reason (the manifest's records, as quarantine.jsonl and errors.jsonl hold them).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.io.manifest import SUCCESS_NAME, ShardEntry
from pipeline.io.shards import format_size
from pipeline.report.frames import FrameSummary
from pipeline.report.html import esc, paragraph, table


def built_when(shards: Path) -> str:
    """When the set was finished: _SUCCESS's modification time, UTC (the manifest itself holds
    no time, so that the same inputs give the same manifest)."""
    success = shards / SUCCESS_NAME
    if not success.is_file():
        return "not finished (no _SUCCESS): a run is under way, was stopped, or a stage failed"
    stamp = datetime.fromtimestamp(success.stat().st_mtime, tz=UTC)
    return stamp.strftime("%Y-%m-%d %H:%M UTC")


def _counts_table(frames: Sequence[FrameSummary], entries: dict[str, ShardEntry]) -> str:
    """Frames and objects per split (rows of the shards), shards and bytes (the manifest)."""
    rows = []
    for split in sorted({f.split for f in frames} | {e.split for e in entries.values()}):
        own = [e for e in entries.values() if e.split == split]
        split_frames = [f for f in frames if f.split == split]
        refused = sum(len(e.quarantined) for e in own)
        rows.append(
            (
                split,
                len(split_frames),
                sum(len(f.objects) for f in split_frames),
                len(own),
                format_size(sum(e.bytes for e in own)),
                refused,
            )
        )
    total = (
        "all",
        len(frames),
        sum(len(f.objects) for f in frames),
        len(entries),
        format_size(sum(e.bytes for e in entries.values())),
        sum(len(e.quarantined) for e in entries.values()),
    )
    headers = ("split", "frames", "objects", "shards", "bytes", "quarantined")
    return table(headers, [*rows, total], caption="Frames per split")


def _datasets_table(frames: Sequence[FrameSummary]) -> str:
    counts = Counter((f.dataset, f.split) for f in frames)
    rows = [(dataset, split, n) for (dataset, split), n in sorted(counts.items())]
    return table(("dataset", "split", "frames"), rows, caption="Frames per dataset", text_columns=2)


def _problems(entries: dict[str, ShardEntry]) -> str:
    quarantined = sorted(
        (r for e in entries.values() for r in e.quarantined), key=lambda r: (r.split, r.source)
    )
    errors = sorted(
        (r for e in entries.values() for r in e.errors), key=lambda r: (r.split, r.source)
    )
    parts = ["<h2 id=quarantine>Quarantined frames</h2>"]
    if quarantined:
        parts.append(
            table(
                ("split", "frame", "source", "file at fault", "reason"),
                [(r.split, r.frame_id, r.source, r.file, r.reason) for r in quarantined],
                text_columns=5,
            )
        )
    else:
        parts.append(paragraph("No frame was refused."))
    parts.append("<h2 id=errors>Stage errors</h2>")
    if errors:
        parts.append(
            table(
                ("split", "frame", "stage", "error"),
                [(r.split, r.frame_id, r.stage, r.error) for r in errors],
                text_columns=4,
            )
        )
        parts += [
            f"<details><summary>{esc(r.source)}: traceback</summary><pre>"
            f"{esc(r.traceback)}</pre></details>"
            for r in errors
        ]
    else:
        parts.append(paragraph("No stage failed."))
    return "\n".join(parts)


def overview_body(
    shards: Path,
    metadata: dict[str, Any],
    entries: dict[str, ShardEntry],
    frames: Sequence[FrameSummary],
    selection: dict[str, Any] | None,
) -> str:
    """The front page's HTML above the gallery's first page."""
    facts = [
        ("shard folder", str(shards)),
        ("finished", built_when(shards)),
        ("configuration hash", metadata["config_hash"]),
        ("schema", f"{metadata['schema']} v{metadata['schema_version']}"),
        ("pipeline version", metadata["pipeline_version"]),
    ]
    parts = [
        table((), facts, caption="The set", text_columns=2),
        _counts_table(frames, entries),
        _datasets_table(frames),
        _problems(entries),
        "<h2>Built from</h2>",
    ]
    if selection:
        parts.append(f"<pre>{esc(json.dumps(selection, indent=1, sort_keys=True))}</pre>")
    else:
        parts.append(paragraph("Every frame of the dataset (no split list chose them)."))
    config = json.dumps(metadata["config"], indent=1, sort_keys=True)
    parts.append(f"<details><summary>Configuration</summary><pre>{esc(config)}</pre></details>")
    return "\n".join(parts)
