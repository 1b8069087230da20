"""Per-image checkpoints of an infer-bop run, so that a stopped or killed run resumes where it was.

Each finished image is one JSON file (written atomically) in a hidden folder next to the results file; the
folder also holds the run's settings, and `--resume` refuses checkpoints made with other settings. At the end
the checkpoints are merged, in (scene_id, im_id) order, into the results file and the folder is removed.
An image written twice (a retried worker) overwrites its own file, so no image is ever counted twice.
With overlays, each image's overlay is staged in the folder's `overlays/` (an OverlayStage) before its
checkpoint is written, so every checkpointed image has its overlay, and a resumed run publishes the overlays
of every image, those of the stopped run included.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .batch import BatchRun, ImageResult, OverlayStage
from .bop_io import load_json, save_json_atomic
from .errors import CnosError

SETTINGS_FILE = "settings.json"


class Checkpoints:
    """The checkpoint folder of the results file `results_path`, for a run with `settings` (JSON values)."""

    def __init__(self, results_path: Path, settings: dict, resume: bool = False):
        results_path = Path(results_path)
        self.folder = results_path.parent / f".{results_path.name}.parts"
        self.overlays = OverlayStage(self.folder / "overlays")
        settings_path = self.folder / SETTINGS_FILE
        if resume and settings_path.is_file():
            previous = load_json(settings_path)
            changed = sorted(key for key in set(previous) | set(settings) if previous.get(key) != settings.get(key))
            if changed:  # a setting absent from older checkpoints counts as None (off)
                raise CnosError(f"{self.folder}: checkpoints were made with other settings ({', '.join(changed)}); "
                                f"run without --resume to start again")
        else:
            shutil.rmtree(self.folder, ignore_errors=True)
            save_json_atomic(settings_path, settings)

    def path(self, scene_id: int, im_id: int) -> Path:
        return self.folder / f"{scene_id:06d}_{im_id:06d}.json"

    def is_done(self, scene_id: int, im_id: int) -> bool:
        return self.path(scene_id, im_id).is_file()

    def save(self, result: ImageResult) -> None:
        """Stage the image's overlay (if any), then write its checkpoint."""
        self.overlays.add(result)
        save_json_atomic(self.path(result.scene_id, result.image_id),
                         {"entries": result.entries, "timing": result.timing}, indent=None)

    def collect(self, images: list[tuple[int, int]]) -> BatchRun:
        """The checkpointed results of the (scene_id, im_id) images, in that order."""
        run = BatchRun()
        for scene_id, im_id in images:
            data = load_json(self.path(scene_id, im_id))
            run.add(ImageResult(scene_id, im_id, data["entries"], data["timing"]))
        return run

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
