"""KITTI stereo frames to Parquet training shards for a stereo object matching network."""

__version__ = "0.1.0"
