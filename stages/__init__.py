"""Stages: pure functions of a frame and the configuration to new shard columns.

See `pipeline.frame` for the contract. `STAGES` lists them in the order they run.
"""
