"""Headless CNOS runtime: template packs in, BOP-format segmentations out. Never imports bpy."""

__version__ = "0.1.0"
