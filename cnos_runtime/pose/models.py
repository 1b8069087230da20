"""What the pose stage knows of each object: its mesh (renderer), surface points with normals, its templates'
poses, intrinsics and image sizes, and the transform from the pack model's frame to the frame of the model
file the user onboarded, read once from the template pack. The stage works in the pack model's frame and
reports poses of the source model (`source_pose`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..depth_render import MeshRenderer
from ..errors import CnosError
from ..pack import TemplatePack, load_pack

SURFACE_POINTS = 2048
POINT_SEED = 0


@dataclass
class ObjectModel:
    """One object: renderer, points/normals [M, 3] (model frame, mm), template R [V, 3, 3], t [V, 3] (mm),
    K [V, 3, 3], the diagonal in pixels [V] and centre (u, v) [V, 2] of each template's mask box, and
    `to_source` (4x4: X_source = R X_model + t, the pack's `model_to_source`)."""

    obj_id: int
    model_path: Path
    renderer: MeshRenderer
    points: np.ndarray
    normals: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    intrinsics: np.ndarray
    template_sizes: np.ndarray
    template_centres: np.ndarray
    to_source: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def diameter(self) -> float:
        return self.renderer.diameter

    def source_pose(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A model-to-camera pose of the pack's model as one of the source model: with X_model =
        A^T (X_source - a), R_source = R A^T and t_source = t - R_source a."""
        A, a = self.to_source[:3, :3], self.to_source[:3, 3]
        R_source = np.asarray(R, dtype=np.float64) @ A.T
        return R_source, np.asarray(t, dtype=np.float64) - R_source @ a


def load_mesh(path: str | Path):
    """The triangle mesh at `path` (PLY, OBJ, ...) as Open3D's legacy TriangleMesh; CnosError naming the file
    when it is missing, unreadable or has no triangles."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CnosError(f"{path}: model file not found (the pose stage renders the object's model)")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0 or not np.isfinite(np.asarray(mesh.vertices)).all():
        raise CnosError(f"{path}: the model has no triangles (or non-finite vertices); it cannot be rendered")
    return mesh


def mesh_renderer(mesh) -> MeshRenderer:
    """The renderer of an Open3D legacy TriangleMesh."""
    return MeshRenderer(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


def surface_points(mesh, count: int = SURFACE_POINTS, seed: int = POINT_SEED) -> tuple[np.ndarray, np.ndarray]:
    """`count` points and their unit normals sampled uniformly (seeded) on the mesh's surface."""
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    corners = vertices[triangles]  # [F, 3, 3]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    areas = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(seed)
    faces = rng.choice(len(triangles), size=count, p=areas / areas.sum())
    a, b = rng.random(count), rng.random(count)
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    chosen = corners[faces]
    points = chosen[:, 0] + a[:, None] * (chosen[:, 1] - chosen[:, 0]) + b[:, None] * (chosen[:, 2] - chosen[:, 0])
    normals = cross[faces] / np.maximum(areas[faces], 1e-12)[:, None]
    return points, normals


def box_size_and_centre(box) -> tuple[float, np.ndarray]:
    """The diagonal (px) and centre (u, v) of an xyxy box with exclusive max, in pixel-centre coordinates."""
    x0, y0, x1, y1 = (float(value) for value in box)
    return float(np.hypot(x1 - x0, y1 - y0)), np.array([(x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2])


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The xyxy box (exclusive max) of a mask's pixels; zeros for an empty mask."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return 0, 0, 0, 0
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def object_model(pack: TemplatePack, obj_id: int) -> ObjectModel:
    obj = pack.object(obj_id)
    mesh = load_mesh(obj.model_path)
    points, normals = surface_points(mesh)
    poses = obj.poses
    boxes = [box_size_and_centre(mask_box(mask)) for mask in obj.load_masks()]
    return ObjectModel(obj_id, obj.model_path, mesh_renderer(mesh), points, normals, poses[:, :3, :3],
                       poses[:, :3, 3], obj.K, np.array([size for size, _ in boxes]),
                       np.stack([centre for _, centre in boxes]), obj.model_to_source)


def load_models(pack: TemplatePack | str | Path, obj_ids) -> dict[int, ObjectModel]:
    """The ObjectModel of each obj id from the pack (CnosError naming the pack or model file when one is
    missing or cannot be rendered)."""
    if not isinstance(pack, TemplatePack):
        pack = load_pack(pack)
    missing = sorted(set(obj_ids) - set(pack.obj_ids))
    if missing:
        raise CnosError(f"{pack.root}: the pack has no model for object(s) {missing}, which the pose stage needs")
    return {int(obj_id): object_model(pack, int(obj_id)) for obj_id in obj_ids}
