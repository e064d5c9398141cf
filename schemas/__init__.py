"""Arrow schemas of every table the pipeline writes, versioned and described column by column."""

from schemas.frames import FRAME_COLUMNS, OBJECT_FIELDS, SCHEMA_VERSION, Column, frame_schema

__all__ = ["FRAME_COLUMNS", "OBJECT_FIELDS", "SCHEMA_VERSION", "Column", "frame_schema"]
