"""A Blender mesh written as a BOP model: mm, vertex normals, and a single image texture as per-vertex
texture_u/v with its PNG beside (`comment TextureFile`), else vertex colours; what bop_toolkit reads and renders."""

from pathlib import Path

import numpy as np

from . import blend, bop_format, materials
from .png import write_png


def write_bop_model(path, obj, vertices_mm: np.ndarray, normals: np.ndarray) -> Path:
    """obj_XXXXXX.ply of the mesh object `obj` (its data as rendered: an evaluated object after modifiers),
    with `vertices_mm` and unit `normals` [N, 3] per vertex of obj.data in the frame the file is in; a textured
    mesh also writes obj_XXXXXX.png (vertices on UV seams are split, one per UV)."""
    path = Path(path)
    texture = materials.uv_texture(obj)
    if texture is None:
        return bop_format.write_ply_mm(path, vertices_mm, blend.triangles(obj.data),
                                       materials.vertex_colors_uint8(obj), normals)
    source, uv, triangles, image = texture
    write_png(path.with_suffix(".png"), image)
    return bop_format.write_ply_mm(path, vertices_mm[source], triangles, normals=normals[source], texture_uv=uv,
                                   texture_file=path.with_suffix(".png").name)
