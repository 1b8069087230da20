"""Write the project's own small object models (mm, BOP-style PLY) into this folder, deterministically.

Run with the project's venv: ``python scenes/assets/make_assets.py``. The outputs are committed; this
script is how they were made (CC0, like the rest of scenes/assets/).

Appearances cover the three kinds of BOP models:
- textured PLY (per-vertex ``texture_u``/``texture_v`` + ``comment TextureFile``, like HOPE/YCB-V):
  ``soup_can``, ``cereal_box``, ``book``;
- vertex-coloured PLY (``red green blue``, like LINEMOD): ``mug``, ``ring``, ``bottle``, ``tape_roll``,
  ``toy_block``, ``beach_ball``;
- uniform grey, no colour at all (like T-LESS): ``bracket``, ``plug``, ``hex_nut``.
scenes/tabletop.toml targets soup_can, cereal_box, mug, ring, bracket and bottle; scenes/heldout.toml targets
book, tape_roll, plug and hex_nut, so benchmarks can measure objects the tests never used.

Symmetries (`SYMMETRIES`, considering shape and colour as BOP does: a rotation is a symmetry when the model
looks the same after it) are written beside a model as ``NAME.symmetries.json`` with BOP's models_info keys,
``symmetries_discrete`` (4x4 row-major, mm, excluding the identity) and ``symmetries_continuous`` ({axis,
offset}), in the model file's frame; the scene renderer moves them into its centred dataset models' frame.
Models without a symmetry (the textured ones, whose prints differ face to face; the mug's handle; the ring's
hue wheel; the bracket) have no sidecar.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw

HERE = Path(__file__).resolve().parent
TEXTURE_SIZE = 256


def write_ply(path: Path, vertices, faces, colors=None, uv=None, texture: str | None = None) -> None:
    """Binary little-endian PLY in BOP's layout (optional vertex colours or texture_u/texture_v)."""
    vertices = np.asarray(vertices, np.float32)
    faces = np.asarray(faces, np.int32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        props += ["property float texture_u", "property float texture_v"]
    vertex_data = np.zeros(len(vertices), dtype=fields)
    vertex_data["x"], vertex_data["y"], vertex_data["z"] = vertices.T
    if colors is not None:
        colors = np.asarray(colors, np.uint8)
        vertex_data["red"], vertex_data["green"], vertex_data["blue"] = colors[:, :3].T
    if uv is not None:
        vertex_data["texture_u"], vertex_data["texture_v"] = np.asarray(uv, np.float32).T
    face_data = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face_data["n"], face_data["i"] = 3, faces
    header = ["ply", "format binary_little_endian 1.0", "comment opencnos scenes/assets/make_assets.py, CC0"]
    if texture:
        header.append(f"comment TextureFile {texture}")
    header += [f"element vertex {len(vertices)}", *props, f"element face {len(faces)}",
               "property list uchar int vertex_indices", "end_header"]
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + vertex_data.tobytes() + face_data.tobytes())


def grid_faces(rows: int, cols: int, offset: int = 0) -> np.ndarray:
    """Two counter-clockwise triangles per cell of a rows x cols vertex grid (row-major)."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel() + offset
    b, d = a + 1, a + cols
    return np.concatenate([np.stack([a, b, d + 1], 1), np.stack([a, d + 1, d], 1)])


def disc(center_xyz, radius: float, n: int, uv_center, uv_radius: float, up: bool, offset: int):
    """A flat cap: centre vertex + rim, facing +z if ``up`` else -z."""
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.zeros(n)], 1)
    verts = np.vstack([[0, 0, 0], rim]) + np.asarray(center_xyz, float)
    uv = np.vstack([[0, 0], np.stack([np.cos(theta), np.sin(theta)], 1)]) * uv_radius + uv_center
    k = np.arange(n)
    tris = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], 1)
    if not up:
        tris = tris[:, [0, 2, 1]]
    return verts, tris + offset, uv


# ---------------------------------------------------------------- textured models
def can_texture() -> Image.Image:
    """Top 3/4: the wrap-around label; bottom-left quarter row: metal lids."""
    img = Image.new("RGB", (TEXTURE_SIZE, TEXTURE_SIZE), (150, 20, 30))
    draw = ImageDraw.Draw(img)
    draw.rectangle([0, 0, 255, 12], fill=(190, 190, 195))            # top rim
    draw.rectangle([0, 180, 255, 191], fill=(190, 190, 195))         # bottom rim
    draw.rectangle([0, 70, 255, 105], fill=(245, 240, 225))          # white band
    for x in range(8, 256, 64):                                      # golden medallions
        draw.ellipse([x, 24, x + 40, 64], fill=(230, 180, 40), outline=(90, 10, 10), width=3)
    rng = np.random.default_rng(1)
    x = 20
    for width in rng.integers(1, 5, 30):                             # barcode on the band
        draw.rectangle([x, 76, x + int(width) - 1, 99], fill=(20, 20, 20))
        x += int(width) + int(rng.integers(1, 4))
    for y in range(115, 175, 14):                                    # "ingredient" lines
        draw.line([140, y, 240, y], fill=(250, 220, 200), width=4)
    draw.rectangle([0, 192, 127, 255], fill=(180, 180, 185))         # lids
    draw.ellipse([8, 196, 56, 244], outline=(120, 120, 125), width=4)
    draw.ellipse([72, 196, 120, 244], outline=(120, 120, 125), width=4)
    return img


def soup_can():
    """A labelled can, r 33 mm, h 110 mm; label wraps the side, lids are metal."""
    radius, height, n = 33.0, 110.0, 48
    theta = np.linspace(0, 2 * np.pi, n + 1)                         # seam duplicated for the UVs
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)
    side = np.vstack([np.column_stack([ring, np.full(n + 1, z)]) for z in (0.0, height)])
    side_uv = np.vstack([np.column_stack([theta / (2 * np.pi), np.full(n + 1, v)]) for v in (0.25, 1.0)])
    side_tris = grid_faces(2, n + 1)
    top = disc([0, 0, height], radius, n, [0.125, 0.125], 0.09, True, len(side))
    bottom = disc([0, 0, 0], radius, n, [0.375, 0.125], 0.09, False, len(side) + len(top[0]))
    verts = np.vstack([side, top[0], bottom[0]])
    faces = np.vstack([side_tris, top[1], bottom[1]])
    uv = np.vstack([side_uv, top[2], bottom[2]])
    return verts, faces, uv


CEREAL_DESIGNS = [((30, 60, 170), (250, 150, 30)), ((250, 200, 40), (200, 30, 30)), ((40, 140, 60), (250, 250, 250)),
                  ((120, 40, 140), (250, 210, 90)), ((230, 230, 230), (30, 60, 170)), ((30, 30, 30), (250, 250, 250))]
BOOK_DESIGNS = [((20, 70, 50), (220, 180, 60)), ((240, 235, 215), (150, 140, 120)), ((20, 70, 50), (230, 230, 220)),
                ((240, 235, 215), (160, 150, 130)), ((20, 70, 50), (220, 180, 60)), ((240, 235, 215), (150, 140, 120))]


def atlas_texture(designs) -> Image.Image:
    """A 4x2 atlas of 64 px tiles, one printed design (background, ink) per box face."""
    img = Image.new("RGB", (TEXTURE_SIZE, TEXTURE_SIZE), (255, 255, 255))
    for i, (bg, fg) in enumerate(designs):
        tile = Image.new("RGB", (64, 64), bg)
        draw = ImageDraw.Draw(tile)
        if i % 3 == 0:
            draw.ellipse([14, 10, 50, 46], fill=fg)
            draw.rectangle([6, 50, 57, 57], fill=fg)
        elif i % 3 == 1:
            for k in range(-64, 64, 12):
                draw.line([k, 0, k + 63, 63], fill=fg, width=4)
        else:
            for k in range(6, 60, 10):
                draw.line([6, k, 57, k], fill=fg, width=3)
        img.paste(tile, ((i % 4) * 64, (i // 4) * 64))
    return img


def printed_box(size_mm):
    """A box of size (x, y, z) mm resting on z = 0, each face its own atlas tile."""
    half = np.asarray(size_mm, float) / 2
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)  # CCW in the face's (a, b) axes
    faces_spec = [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]  # (axis, sign)
    verts, faces, uv = [], [], []
    for tile, (axis, sign) in enumerate(faces_spec):
        a, b = [(axis + 1) % 3, (axis + 2) % 3]
        quad = np.zeros((4, 3))
        quad[:, axis] = sign * half[axis]
        quad[:, a] = corners[:, 0] * half[a]
        quad[:, b] = corners[:, 1] * half[b] * sign                  # flip winding on the negative side
        tu, tv = (tile % 4) * 0.25, 1.0 - (tile // 4 + 1) * 0.25
        uv.append(np.column_stack([tu + 0.02 + (corners[:, 0] + 1) * 0.105, tv + 0.02 + (corners[:, 1] + 1) * 0.105]))
        base = 4 * tile
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
        verts.append(quad)
    verts = np.vstack(verts) + [0, 0, half[2]]                        # resting on z = 0
    return verts, np.array(faces), np.vstack(uv)


# ---------------------------------------------------------------- vertex-coloured and grey models
def revolve(profile, sections: int = 48) -> trimesh.Trimesh:
    """Revolve an (r, z) profile about +Z; profiles start and end on the axis, so the surface is closed."""
    mesh = trimesh.creation.revolve(np.asarray(profile, float), sections=sections)
    mesh.merge_vertices()
    return mesh


def band_colors(z, bands) -> np.ndarray:
    """Colour per vertex from (z_max, rgb) bands, checked in order."""
    colors = np.zeros((len(z), 3), np.uint8)
    for z_max, rgb in reversed(bands):
        colors[z <= z_max + 1e-6] = rgb
    return colors


def tape_roll():
    """A roll of packing tape, 120 mm across and 48 mm high, on a cardboard core."""
    mesh = revolve([(36, 0), (42, 0), (60, 0), (60, 48), (42, 48), (36, 48), (36, 0)])
    radius = np.linalg.norm(mesh.vertices[:, :2], axis=1)
    colors = np.where((radius < 42.5)[:, None], [[150, 110, 70]], [[220, 175, 90]]).astype(np.uint8)
    return mesh.vertices, mesh.faces, colors


def mug():
    """A glazed mug, r 40 mm, h 95 mm, with a handle; white inside, blue outside with a white stripe."""
    body = revolve([(0, 0), (40, 0), (40, 55), (40, 62), (40, 95), (36, 95), (36, 6), (0, 6)])
    inner = np.linalg.norm(body.vertices[:, :2], axis=1) < 38
    colors = band_colors(body.vertices[:, 2], [(54, (30, 70, 160)), (62, (240, 240, 235)), (200, (30, 70, 160))])
    colors[inner] = (240, 240, 235)
    phi = np.linspace(-np.pi / 2, np.pi / 2, 20)
    psi = np.linspace(0, 2 * np.pi, 13)
    p, s = np.meshgrid(phi, psi, indexing="ij")
    major, minor = 24.0, 6.0
    x = 38.0 + (major + minor * np.cos(s)) * np.cos(p)
    z = 50.0 + (major + minor * np.cos(s)) * np.sin(p)
    y = minor * np.sin(s)
    handle_verts = np.stack([x, y, z], -1).reshape(-1, 3)
    handle_faces = grid_faces(len(phi), len(psi), offset=len(body.vertices))
    verts = np.vstack([body.vertices, handle_verts])
    faces = np.vstack([body.faces, handle_faces])
    colors = np.vstack([colors, np.tile((30, 70, 160), (len(handle_verts), 1))])
    return verts, faces, colors


def ring():
    """A torus, 118 mm across and 28 mm high, coloured by a hue wheel around its axis."""
    mesh = trimesh.creation.torus(major_radius=45.0, minor_radius=14.0, major_sections=48, minor_sections=16)
    verts = mesh.vertices + [0, 0, 14.0]
    hue = (np.arctan2(verts[:, 1], verts[:, 0]) / (2 * np.pi)) % 1.0
    rgb = np.clip(np.abs((hue[:, None] * 6 + [0, 4, 2]) % 6 - 3) - 1, 0, 1)
    return verts, mesh.faces, (40 + 200 * rgb).astype(np.uint8)


def bottle():
    """A green bottle, 195 mm tall, with a white label and a red cap."""
    mesh = revolve([(0, 0), (32, 0), (32, 40), (32, 90), (32, 120), (26, 140), (13, 160), (13, 182),
                    (14, 183), (14, 195), (0, 195)])
    colors = band_colors(mesh.vertices[:, 2], [(39, (40, 120, 60)), (90, (240, 240, 230)), (181, (40, 120, 60)),
                                               (200, (200, 30, 30))])
    return mesh.vertices, mesh.faces, colors


def toy_block():
    """Distractor: a 70 mm cube with one colour per face."""
    mesh = trimesh.creation.box(extents=[70.0, 70.0, 70.0])
    mesh = mesh.subdivide()                                           # faces keep their own vertices below
    face_colors = np.array([(220, 40, 40), (40, 160, 60), (40, 80, 200), (240, 200, 40), (240, 120, 30),
                            (150, 60, 170)], np.uint8)
    normal_index = np.argmax(np.abs(mesh.face_normals), 1) * 2 + (mesh.face_normals.max(1) > 0.5)
    verts = mesh.vertices[mesh.faces].reshape(-1, 3) + [0, 0, 35.0]
    faces = np.arange(len(verts)).reshape(-1, 3)
    return verts, faces, np.repeat(face_colors[normal_index], 3, axis=0)


def beach_ball():
    """Distractor: a 76 mm ball with six coloured gores."""
    mesh = trimesh.creation.uv_sphere(radius=38.0, count=[14, 24])
    verts = mesh.vertices[mesh.faces].reshape(-1, 3)
    centroids = np.repeat(mesh.triangles_center, 3, axis=0)
    gore = ((np.arctan2(centroids[:, 1], centroids[:, 0]) + np.pi) / (2 * np.pi) * 6).astype(int) % 6
    palette = np.array([(230, 40, 40), (250, 250, 250), (40, 90, 220), (250, 250, 250), (250, 200, 30),
                        (250, 250, 250)], np.uint8)
    return verts + [0, 0, 38.0], np.arange(len(verts)).reshape(-1, 3), palette[gore]


def bracket():
    """Uniform grey L-bracket (T-LESS-like): base 120 x 60 x 8 mm, wall 80 mm high, gusset and two bosses."""
    parts = [
        trimesh.creation.box(extents=[120, 60, 8], transform=trimesh.transformations.translation_matrix([0, 0, 4])),
        trimesh.creation.box(extents=[8, 60, 80], transform=trimesh.transformations.translation_matrix([-56, 0, 40])),
    ]
    gusset = np.array([[-52, -4, 8], [-12, -4, 8], [-52, -4, 60], [-52, 4, 8], [-12, 4, 8], [-52, 4, 60]], float)
    parts.append(trimesh.Trimesh(gusset, [[0, 2, 1], [3, 4, 5], [0, 1, 4], [0, 4, 3], [0, 3, 5], [0, 5, 2],
                                          [1, 2, 5], [1, 5, 4]]))
    for x in (15.0, 45.0):
        for y in (-18.0, 18.0):
            parts.append(trimesh.creation.cylinder(radius=7, height=4, sections=24,
                                                   transform=trimesh.transformations.translation_matrix([x, y, 10])))
    mesh = trimesh.util.concatenate(parts)
    return mesh.vertices, mesh.faces


def plug():
    """Uniform grey stepped cone (T-LESS-like), 90 mm across, 125 mm tall."""
    mesh = revolve([(0, 0), (45, 0), (45, 12), (38, 12), (15, 110), (15, 125), (0, 125)])
    return mesh.vertices, mesh.faces


def hex_nut():
    """Uniform grey hexagonal nut (T-LESS-like), 90 mm across the corners, 30 mm thick, 28 mm bore."""
    mesh = trimesh.creation.revolve(np.array([(14, 0), (45, 0), (45, 30), (14, 30), (14, 0)], float), sections=6)
    return mesh.vertices, mesh.faces


# ---------------------------------------------------------------- symmetries (model file frame, mm)
def z_turn(angle_deg: float) -> np.ndarray:
    """4x4: the rotation by `angle_deg` about the model's z axis."""
    angle = np.radians(angle_deg)
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    return matrix


def x_flip(height: float) -> np.ndarray:
    """4x4: the half turn about the x axis through z = height / 2 (upside down, same place)."""
    return np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, height], [0, 0, 0, 1]], float)


Z_AXIS = {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}
SYMMETRIES = {
    # revolved profile, colour by radius only, the same seen from above and below
    "tape_roll": {"symmetries_continuous": [Z_AXIS], "symmetries_discrete": [x_flip(48.0)]},
    # a hexagonal prism with a hexagonal bore (6 sections), uniform grey: 6 turns x upside down, less the identity
    "hex_nut": {"symmetries_discrete": [z_turn(60.0 * k) for k in range(1, 6)]
                + [z_turn(60.0 * k) @ x_flip(30.0) for k in range(6)]},
    # stepped cone, uniform grey: any turn about its axis, no flip (the base is wider)
    "plug": {"symmetries_continuous": [Z_AXIS]},
    # colour in bands along z, red cap on top
    "bottle": {"symmetries_continuous": [Z_AXIS]},
}


def write_symmetries(name: str, declared: dict) -> None:
    content = {key: [np.round(matrix, 12).ravel().tolist() for matrix in value] if key == "symmetries_discrete"
               else value for key, value in declared.items()}
    lines = [f' "{key}": [\n' + ",\n".join(f"  {json.dumps(item)}" for item in value) + "\n ]"
             for key, value in sorted(content.items())]
    (HERE / f"{name}.symmetries.json").write_text("{\n" + ",\n".join(lines) + "\n}\n")


def main() -> None:
    can_texture().save(HERE / "soup_can.png", optimize=True)
    v, f, uv = soup_can()
    write_ply(HERE / "soup_can.ply", v, f, uv=uv, texture="soup_can.png")
    for name, size, designs in [("cereal_box", (120, 45, 180), CEREAL_DESIGNS), ("book", (150, 105, 28), BOOK_DESIGNS)]:
        atlas_texture(designs).save(HERE / f"{name}.png", optimize=True)
        v, f, uv = printed_box(size)
        write_ply(HERE / f"{name}.ply", v, f, uv=uv, texture=f"{name}.png")
    for name, make in [("mug", mug), ("ring", ring), ("bottle", bottle), ("tape_roll", tape_roll),
                       ("toy_block", toy_block), ("beach_ball", beach_ball)]:
        v, f, c = make()
        write_ply(HERE / f"{name}.ply", v, f, colors=c)
    for name, make in [("bracket", bracket), ("plug", plug), ("hex_nut", hex_nut)]:
        v, f = make()
        write_ply(HERE / f"{name}.ply", v, f)
    for name, declared in SYMMETRIES.items():
        write_symmetries(name, declared)
    total = sum(p.stat().st_size for p in HERE.iterdir() if p.suffix in (".ply", ".png"))
    print(f"wrote assets to {HERE} ({total / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
