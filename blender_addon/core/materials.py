"""Materials: keep a model's own PBR materials, give bare meshes a neutral one, wire PLY colours and textures."""

from pathlib import Path

import bpy
import numpy as np

from . import compat
from .errors import InputError

NEUTRAL_GREY = (0.6, 0.6, 0.6, 1.0)
ROUGHNESS = 0.6


def _principled_material(name: str):
    material = bpy.data.materials.new(name)
    compat.use_shader_nodes(material)
    bsdf = next(node for node in material.node_tree.nodes if node.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Roughness"].default_value = ROUGHNESS
    return material, bsdf


def neutral_material(name: str = "CNOS neutral"):
    """A grey Principled BSDF for models that come without a material."""
    material, bsdf = _principled_material(name)
    bsdf.inputs["Base Color"].default_value = NEUTRAL_GREY
    return material


def vertex_color_material(attribute_name: str, name: str = "CNOS vertex colours"):
    """A Principled BSDF whose base colour is the mesh's colour attribute."""
    material, bsdf = _principled_material(name)
    colour = material.node_tree.nodes.new("ShaderNodeVertexColor")
    colour.layer_name = attribute_name
    material.node_tree.links.new(colour.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def texture_material(image, uv_name: str, name: str = "CNOS texture"):
    """A Principled BSDF whose base colour is `image` through the UV map `uv_name`."""
    material, bsdf = _principled_material(name)
    nodes = material.node_tree.nodes
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_name
    texture = nodes.new("ShaderNodeTexImage")
    texture.image = image
    material.node_tree.links.new(uv.outputs["UV"], texture.inputs["Vector"])
    material.node_tree.links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
    return material


def load_texture(path: Path, model_path: Path):
    """Load a texture image, or raise InputError naming the model and the missing/unreadable file."""
    if not path.is_file():
        raise InputError(f"{model_path}: texture file {path} is missing")
    try:
        image = bpy.data.images.load(str(path), check_existing=True)
    except RuntimeError as error:
        raise InputError(f"{model_path}: cannot read texture {path} ({error})") from error
    if image.size[0] == 0 or image.size[1] == 0:
        raise InputError(f"{model_path}: texture {path} has no pixels")
    return image


def uv_map_from_point_attributes(mesh, u_name: str = "texture_u", v_name: str = "texture_v",
                                 uv_name: str = "UVMap") -> str:
    """Turn per-vertex float attributes (BOP PLY texture_u/texture_v) into a UV map; returns its name."""
    count = len(mesh.vertices)
    u, v = np.empty(count, np.float32), np.empty(count, np.float32)
    mesh.attributes[u_name].data.foreach_get("value", u)
    mesh.attributes[v_name].data.foreach_get("value", v)
    corner_verts = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corner_verts)
    uv_layer = mesh.uv_layers.new(name=uv_name)
    uv_layer.data.foreach_set("uv", np.stack([u, v], axis=1)[corner_verts].ravel())
    for name in (u_name, v_name):
        mesh.attributes.remove(mesh.attributes[name])
    return uv_layer.name


def check_material_images(obj, model_path: Path) -> None:
    """Raise InputError if an image texture used by the object's materials has no file and no packed data."""
    for slot in obj.material_slots:
        if slot.material is None or slot.material.node_tree is None:
            continue
        for node in slot.material.node_tree.nodes:
            image = getattr(node, "image", None) if node.type == "TEX_IMAGE" else None
            if image is None or image.packed_file is not None or image.source != "FILE":
                continue
            file = Path(bpy.path.abspath(image.filepath))
            if not file.is_file():
                raise InputError(f"{model_path}: texture file {file} is missing")


def has_material(obj) -> bool:
    return any(slot.material is not None for slot in obj.material_slots)


def assign_material(obj, material) -> None:
    obj.data.materials.clear()
    obj.data.materials.append(material)


def vertex_colors_uint8(obj) -> np.ndarray | None:
    """sRGB uint8 [N, 3] per-vertex colours of the mesh's first point colour attribute, None without one (a
    textured mesh is written with its texture instead, see uv_texture)."""
    point_colours = [a for a in obj.data.color_attributes if a.domain == "POINT"]
    if not point_colours:
        return None
    values = np.empty(len(obj.data.vertices) * 4, np.float32)
    point_colours[0].data.foreach_get("color_srgb", values)
    return np.round(values.reshape(-1, 4)[:, :3] * 255).astype(np.uint8)


def uv_texture(obj):
    """A mesh's texture as BOP models store it, or None without a single base-colour image texture and a UV
    map: (source vertex of each output vertex [K], its UV [K, 2], triangles over the output vertices [M, 3],
    the image as uint8 HxWx3, top row first). BOP's texture_u/v are per vertex, so a vertex with several UVs
    (on a seam) becomes one output vertex per UV."""
    image, mesh = _single_base_texture(obj), obj.data
    if image is None or not mesh.uv_layers:
        return None
    loop_uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers.active.data.foreach_get("uv", loop_uv)
    corner_verts = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", corner_verts)
    mesh.calc_loop_triangles()
    triangle_loops = np.empty(len(mesh.loop_triangles) * 3, np.int32)
    mesh.loop_triangles.foreach_get("loops", triangle_loops)
    keys = np.concatenate([corner_verts[:, None].astype(np.float64), loop_uv.reshape(-1, 2)], axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    width, height = image.size
    pixels = np.empty(width * height * image.channels, np.float32)
    image.pixels.foreach_get(pixels)
    rgb = np.round(np.clip(pixels.reshape(height, width, image.channels)[::-1, :, :3], 0, 1) * 255)
    return (unique[:, 0].astype(np.int64), unique[:, 1:], inverse.reshape(-1)[triangle_loops].reshape(-1, 3),
            rgb.astype(np.uint8))


def _single_base_texture(obj):
    materials = [slot.material for slot in obj.material_slots if slot.material is not None]
    if len(materials) != 1 or materials[0].node_tree is None:
        return None
    for link in materials[0].node_tree.links:
        if link.to_socket.name == "Base Color" and link.from_node.type == "TEX_IMAGE" and link.from_node.image:
            return link.from_node.image
    return None
