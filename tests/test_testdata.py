"""The benchmark datasets: repeat_frames lays out frame i as source frame i mod n, every file."""

from __future__ import annotations

from pathlib import Path

from pipeline.io.kitti import discover_frames
from pipeline.testdata import make_stereo_dataset, repeat_frames


def test_repeat_frames_takes_the_source_frames_in_turn(kitti_object: Path, tmp_path: Path) -> None:
    source = make_stereo_dataset(kitti_object, tmp_path / "source", frames=3)
    (source / "training" / "velodyne" / "000001.bin").unlink()  # a file a frame lacks stays lacking
    root = repeat_frames(source, tmp_path / "long", frames=7)

    assert [ref.frame_id for ref in discover_frames(root)] == [f"{i:06d}" for i in range(7)]
    folders = sorted(p.name for p in (source / "training").iterdir())
    assert sorted(p.name for p in (root / "training").iterdir()) == folders
    for folder in folders:
        names = sorted(p.name for p in (root / "training" / folder).iterdir())
        suffix = next((source / "training" / folder).iterdir()).suffix
        lacking = {"000001", "000004"} if folder == "velodyne" else set()
        assert names == [f"{i:06d}{suffix}" for i in range(7) if f"{i:06d}" not in lacking]
        for name in names:
            original = source / "training" / folder / f"{int(name[:6]) % 3:06d}{suffix}"
            assert (root / "training" / folder / name).read_bytes() == original.read_bytes()
    # the frames differ (make_stereo_dataset trims each scan), so the mapping is checked above
    velodyne = root / "training" / "velodyne"
    assert (velodyne / "000003.bin").read_bytes() != (velodyne / "000005.bin").read_bytes()
