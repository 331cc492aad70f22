"""Sharded training data: MCAP + safetensors shards, the manifest, and data loaders."""
from __future__ import annotations

from .codec import decode_sample, encode_sample
from .dataset import ShardDataset, ShardStream, collate
from .manifest import FORMAT_VERSION, MANIFEST_NAME, FrameEntry, Manifest, ShardEntry, SkippedFrame
from .reader import ShardReader
from .writer import TOPIC, ShardWriter, sha256_file

__all__ = [
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "FrameEntry",
    "Manifest",
    "ShardDataset",
    "ShardEntry",
    "ShardReader",
    "ShardStream",
    "ShardWriter",
    "SkippedFrame",
    "TOPIC",
    "collate",
    "decode_sample",
    "encode_sample",
    "sha256_file",
]
