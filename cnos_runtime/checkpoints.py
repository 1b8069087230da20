"""Per-image checkpoints of an infer-bop run, so that a stopped or killed run resumes where it was.

Each finished image is one JSON file (written atomically) in a hidden folder next to the results file; the
folder also holds the run's settings, and `--resume` refuses checkpoints made with other settings. Before any
work `--resume` reads every checkpoint: a corrupt one is refused naming it (with `redo_corrupt`, it is deleted
and its image segmented again). At the end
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
        self.settings = settings
        if resume and settings_path.is_file():
            try:
                previous = load_json(settings_path)
            except CnosError as error:
                raise CnosError(f"{error}; run without --resume to start again") from None
            if not isinstance(previous, dict):
                raise CnosError(f"{settings_path}: not a settings object; run without --resume to start again")
            changed = sorted(key for key in set(previous) | set(settings) if previous.get(key) != settings.get(key))
            if changed:  # a setting absent from older checkpoints counts as None (off)
                raise CnosError(f"{self.folder}: checkpoints were made with other settings ({', '.join(changed)}); "
                                f"run without --resume to start again")
        else:
            shutil.rmtree(self.folder, ignore_errors=True)
            save_json_atomic(settings_path, settings)

    def path(self, scene_id: int, im_id: int) -> Path:
        return self.folder / f"{scene_id:06d}_{im_id:06d}.json"

    def done(self, images: list[tuple[int, int]], redo_corrupt: bool = False
             ) -> tuple[set[tuple[int, int]], list[Path]]:
        """(the images of `images` that have a checkpoint, the corrupt checkpoints deleted). Every checkpoint
        is read and checked first: one that is not this image's entries and timing, or lacks its overlay when
        the run draws them, raises CnosError naming it and saying what to do, or, with `redo_corrupt`, is
        deleted so that its image is segmented again."""
        done, corrupt = set(), []
        for scene_id, im_id in images:
            path = self.path(scene_id, im_id)
            if path.is_file():
                reason = self._problem(scene_id, im_id)
                if reason is None:
                    done.add((scene_id, im_id))
                else:
                    corrupt.append((path, reason))
        if corrupt and not redo_corrupt:
            (path, reason), more = corrupt[0], len(corrupt) - 1
            others = f" ({more} more checkpoints are corrupt too)" if more else ""
            raise CnosError(f"{path}: corrupt checkpoint ({reason}){others}; delete it to segment that image "
                            "again, or rerun with --resume --redo-corrupt to do so for every corrupt checkpoint")
        for path, _ in corrupt:
            path.unlink()
        return done, [path for path, _ in corrupt]

    def _problem(self, scene_id: int, im_id: int) -> str | None:
        """What is wrong with the image's checkpoint, or None."""
        try:
            data = load_json(self.path(scene_id, im_id))
        except CnosError as error:
            return str(error).split(": ", 1)[-1]
        if not (isinstance(data, dict) and isinstance(data.get("entries"), list)
                and isinstance(data.get("timing"), dict)):
            return "not an object of entries and timing"
        if not all(isinstance(entry, dict) and (entry.get("scene_id"), entry.get("image_id")) == (scene_id, im_id)
                   for entry in data["entries"]):
            return f"its entries are not all of scene {scene_id} image {im_id}"
        overlay = self.overlays.folder / f"{self.path(scene_id, im_id).stem}.png"
        if self.settings.get("overlays") is not None and not overlay.is_file():
            return f"its overlay {overlay} is missing"
        return None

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
