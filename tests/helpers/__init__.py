"""Helpers shared by the tests (importable as `helpers.*`: pyproject's pytest `pythonpath` holds tests/):
synthetic packs, scenes and BOP datasets written with numpy, OpenCV and PIL, an independent rasteriser, and
checks of rendered packs against their models."""
