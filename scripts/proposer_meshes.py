"""Procedural training objects for the learned proposer: primitives, unions of parts, extrusions, lathed
profiles, random deformations, random PBR materials and procedural textures (trimesh + numpy, no assets).

Every object is a GLB in metres with one PBR material (base-colour texture atlas, metallic, roughness), so
Blender's glTF importer gives it its own Principled BSDF. Nothing here comes from a dataset: the shapes and
textures are drawn from a seeded generator.
"""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

TEXTURE_SIZE = 256  # px per atlas cell
ATLAS = 2  # atlas cells per side: up to 4 differently textured parts per object


# ---------------------------------------------------------------- textures
def value_noise(rng: np.random.Generator, size: int, octaves: int = 4, base: int = 4) -> np.ndarray:
    """Fractal value noise in [0, 1], HxW = size x size (bilinear upsampling of random grids)."""
    total, weight = np.zeros((size, size), np.float32), 0.0
    for octave in range(octaves):
        cells = base * 2 ** octave
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        image = np.asarray(Image.fromarray(grid).resize((size, size), Image.BILINEAR))
        amplitude = 0.5 ** octave
        total += amplitude * image
        weight += amplitude
    total /= weight
    return (total - total.min()) / max(float(total.max() - total.min()), 1e-6)


def random_colour(rng: np.random.Generator) -> np.ndarray:
    """An sRGB colour in [0, 1]: saturated, pastel, dark, grey or near white."""
    kind = rng.random()
    if kind < 0.2:
        return np.full(3, rng.uniform(0.05, 0.95))
    hue = rng.random()
    saturation = rng.uniform(0.4, 1.0) if kind < 0.7 else rng.uniform(0.1, 0.4)
    value = rng.uniform(0.15, 1.0)
    h6 = hue * 6
    c = value * saturation
    x = c * (1 - abs(h6 % 2 - 1))
    rgb = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(h6) % 6]
    return np.array(rgb) + (value - c)


def procedural_texture(rng: np.random.Generator, size: int, busy: float = 0.5) -> np.ndarray:
    """A uint8 HxWx3 texture: solid, noise, stripes, checker, gradient or random shapes and 'print'."""
    a, b = random_colour(rng), random_colour(rng)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    kind = rng.choice(["solid", "noise", "stripes", "checker", "gradient", "shapes"],
                      p=np.array([1.0 - busy, busy, busy * 0.6, busy * 0.4, busy * 0.5, busy * 0.8])
                      / (1.0 - busy + busy * 3.3))
    if kind == "solid":
        t = np.zeros((size, size), np.float32)
    elif kind == "noise":
        t = value_noise(rng, size, octaves=int(rng.integers(2, 6)), base=int(rng.integers(2, 12)))
    elif kind == "stripes":
        angle, freq = rng.uniform(0, np.pi), rng.uniform(2, 30)
        t = (np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * freq * 2 * np.pi) > rng.uniform(-0.5, 0.5))
        t = t.astype(np.float32)
    elif kind == "checker":
        n = int(rng.integers(2, 16))
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
    elif kind == "gradient":
        angle = rng.uniform(0, 2 * np.pi)
        t = xx * np.cos(angle) + yy * np.sin(angle)
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    else:
        t = np.zeros((size, size), np.float32)
        for _ in range(int(rng.integers(3, 25))):
            cx, cy, rx, ry = rng.random(), rng.random(), rng.uniform(0.02, 0.3), rng.uniform(0.02, 0.3)
            if rng.random() < 0.5:
                inside = (np.abs(xx - cx) < rx) & (np.abs(yy - cy) < ry)
            else:
                inside = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1
            t[inside] = rng.random()
    image = a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]
    if rng.random() < 0.5:  # grime / fine variation on any pattern
        image *= 1 - rng.uniform(0.05, 0.3) * value_noise(rng, size, octaves=3, base=16)[..., None]
    return np.clip(image * 255, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- shapes
def _star_polygon(rng: np.random.Generator, points: int) -> np.ndarray:
    angles = np.sort(rng.uniform(0, 2 * np.pi, points))
    radii = rng.uniform(0.45, 1.0, points)
    if rng.random() < 0.3:  # regular polygon (hex nut, box section)
        angles = np.linspace(0, 2 * np.pi, points, endpoint=False)
        radii = np.ones(points)
    return np.stack([np.cos(angles) * radii, np.sin(angles) * radii], axis=1)


def extrusion(rng: np.random.Generator) -> trimesh.Trimesh:
    """A prism over a random star-shaped polygon (fan-triangulated around its centre), unit radius."""
    polygon = _star_polygon(rng, int(rng.integers(3, 12)))
    n, height = len(polygon), rng.uniform(0.2, 2.0)
    ring_bottom = np.c_[polygon, np.zeros(n)]
    ring_top = np.c_[polygon, np.full(n, height)]
    vertices = np.vstack([ring_bottom, ring_top, [[0, 0, 0]], [[0, 0, height]]])
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return trimesh.Trimesh(vertices, np.array(faces), process=True)


def lathe(rng: np.random.Generator) -> trimesh.Trimesh:
    """A solid of revolution (bottle, cup, vase, can) from a random smooth radius profile, unit height."""
    knots = int(rng.integers(3, 7))
    z = np.linspace(0, 1, knots)
    r = rng.uniform(0.15, 0.6, knots)
    zz = np.linspace(0, 1, 24)
    radius = np.interp(zz, z, r)
    profile = np.c_[np.r_[0, radius, 0], np.r_[0, zz, 1]]
    return trimesh.creation.revolve(profile, sections=int(rng.integers(6, 40)))


def primitive(rng: np.random.Generator) -> trimesh.Trimesh:
    kind = rng.choice(["box", "cylinder", "sphere", "capsule", "cone", "torus", "extrusion", "lathe"],
                      p=[0.22, 0.14, 0.08, 0.08, 0.06, 0.06, 0.2, 0.16])
    if kind == "box":
        mesh = trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.2, 1.0),
                                         sections=int(rng.integers(12, 48)))
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=rng.uniform(0.2, 0.8), radius=rng.uniform(0.15, 0.35))
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.3, 1.0), sections=32)
    elif kind == "torus":
        mesh = trimesh.creation.torus(major_radius=0.4, minor_radius=rng.uniform(0.08, 0.2))
    elif kind == "extrusion":
        mesh = extrusion(rng)
    else:
        mesh = lathe(rng)
    mesh.vertices -= mesh.bounds.mean(axis=0)
    return mesh


def deform(rng: np.random.Generator, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Random non-uniform scale, taper, twist, bend and smooth noise displacement."""
    if rng.random() < 0.5:  # finer triangles, so that the bends and bumps below stay smooth
        mesh = mesh.subdivide_to_size(max_edge=float(mesh.scale) / 12, max_iter=6)
    v = mesh.vertices.copy()
    v *= rng.uniform(0.5, 1.5, 3)
    extent = np.ptp(v, axis=0).max()
    z = (v[:, 2] - v[:, 2].min()) / max(np.ptp(v[:, 2]), 1e-9)
    if rng.random() < 0.3:  # taper
        v[:, :2] *= (1 + rng.uniform(-0.6, 0.6) * (z - 0.5))[:, None]
    if rng.random() < 0.25:  # twist about z
        angle = rng.uniform(-1.2, 1.2) * z
        c, s = np.cos(angle), np.sin(angle)
        v[:, 0], v[:, 1] = c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]
    if rng.random() < 0.25:  # bend along x
        v[:, 0] += rng.uniform(-0.4, 0.4) * extent * (z - 0.5) ** 2
    if rng.random() < 0.3:  # low-frequency bumps
        freq = rng.uniform(1, 4) / extent
        phase = rng.uniform(0, 2 * np.pi, 3)
        bump = np.sin(v[:, 0] * freq * 6 + phase[0]) * np.sin(v[:, 1] * freq * 6 + phase[1]) * np.sin(
            v[:, 2] * freq * 6 + phase[2])
        v += mesh.vertex_normals * (rng.uniform(0.01, 0.06) * extent * bump)[:, None]
    return trimesh.Trimesh(v, mesh.faces, process=False)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))


def compound(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """1-4 deformed parts, overlapping (a union as rendered), each attached to the previous ones."""
    parts = [deform(rng, primitive(rng))]
    for _ in range(int(rng.choice([0, 0, 1, 1, 2, 3]))):
        part = deform(rng, primitive(rng))
        part.apply_scale(rng.uniform(0.3, 0.9))
        part.apply_transform(_random_rotation(rng))
        anchor = parts[int(rng.integers(len(parts)))]
        surface_point = anchor.vertices[int(rng.integers(len(anchor.vertices)))]
        part.apply_translation(surface_point * rng.uniform(0.6, 1.0))
        parts.append(part)
    return parts


def box_uv(mesh: trimesh.Trimesh, scale: float) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Faces split apart, each face's vertices projected on the plane across its dominant normal axis."""
    mesh = mesh.copy()
    normals = mesh.face_normals
    mesh.unmerge_vertices()
    axis = np.abs(normals).argmax(axis=1).repeat(3)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    uv = np.take_along_axis(mesh.vertices, keep, axis=1) * scale
    return mesh, uv


def procedural_object(rng: np.random.Generator, size_mm: tuple[float, float]) -> trimesh.Trimesh:
    """A textured PBR object whose largest extent is drawn from `size_mm`, in metres, centred on its box."""
    parts = compound(rng)
    cells = [(i % ATLAS, i // ATLAS) for i in range(ATLAS * ATLAS)]
    busy = rng.uniform(0.2, 0.9)
    atlas = np.zeros((ATLAS * TEXTURE_SIZE, ATLAS * TEXTURE_SIZE, 3), np.uint8)
    for cx, cy in cells:
        atlas[cy * TEXTURE_SIZE:(cy + 1) * TEXTURE_SIZE, cx * TEXTURE_SIZE:(cx + 1) * TEXTURE_SIZE] = \
            procedural_texture(rng, TEXTURE_SIZE, busy)
    same_texture = rng.random() < 0.5
    meshes, uvs = [], []
    for index, part in enumerate(parts):
        split, uv = box_uv(part, rng.uniform(0.5, 2.0))
        cx, cy = cells[0 if same_texture else index % len(cells)]
        uv = (uv - np.floor(uv.min(axis=0))) % 1.0  # wrap into the cell
        uv = (np.array([cx, cy]) + 0.02 + 0.96 * uv) / ATLAS
        meshes.append(split)
        uvs.append(uv)
    vertices = np.vstack([m.vertices for m in meshes])
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    faces = np.vstack([m.faces + o for m, o in zip(meshes, offsets, strict=True)])
    vertices -= (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    vertices *= rng.uniform(*size_mm) / 1000.0 / np.ptp(vertices, axis=0).max()
    metallic = float(rng.choice([0.0, 0.0, 0.0, rng.uniform(0.3, 1.0)]))
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(atlas), metallicFactor=metallic,
        roughnessFactor=float(rng.uniform(0.05, 0.9)))
    visual = trimesh.visual.TextureVisuals(uv=np.vstack(uvs), material=material)
    return trimesh.Trimesh(vertices, faces, visual=visual, process=False)
