"""Procedural materials with texture at the scales a drone camera resolves (about 2 cm to 2 m).

SIFT and stereo need texture that looks the same from every view, so everything is procedural in
object coordinates (it moves with the object) with its finest octaves near the ground sample
distance of a survey (3-6 cm): finer detail would only alias, since a pixel is sampled at its
centre (see render_view.py). Per-object colour comes from the object's colour (Object Info), per-part
variation (one sheet of a stack, one pipe of a bundle) from the face attribute `part`, and the
ground's gravel and grass from its point attributes `gravel` and `grass`.
"""

from __future__ import annotations

from pathlib import Path

import bpy

_CACHE_TAG = "debris_twin_site"


class _Graph:
    """A small helper to wire shader nodes without a page of socket lookups."""

    def __init__(self, material: bpy.types.Material) -> None:
        self.tree = material.node_tree
        self.tree.nodes.clear()
        self.out = self.tree.nodes.new("ShaderNodeOutputMaterial")
        self.bsdf = self.tree.nodes.new("ShaderNodeBsdfPrincipled")
        self.link(self.bsdf.outputs["BSDF"], self.out.inputs["Surface"])

    def node(self, kind: str, **props: object) -> bpy.types.Node:
        n = self.tree.nodes.new(kind)
        for key, value in props.items():
            setattr(n, key, value)
        return n

    def link(self, a: bpy.types.NodeSocket, b: bpy.types.NodeSocket) -> None:
        self.tree.links.new(a, b)

    def coords(self, kind: str = "Object") -> bpy.types.NodeSocket:
        return self.node("ShaderNodeTexCoord").outputs[kind]

    def noise(self, vector: bpy.types.NodeSocket, scale: float, detail: float, roughness: float = 0.55,
              distortion: float = 0.0) -> bpy.types.Node:  # fmt: skip
        n = self.node("ShaderNodeTexNoise")
        self.link(vector, n.inputs["Vector"])
        n.inputs["Scale"].default_value = scale
        n.inputs["Detail"].default_value = detail
        n.inputs["Roughness"].default_value = roughness
        n.inputs["Distortion"].default_value = distortion
        return n

    def ramp(self, factor: bpy.types.NodeSocket, stops: list[tuple[float, tuple]]) -> bpy.types.NodeSocket:
        r = self.node("ShaderNodeValToRGB")
        self.link(factor, r.inputs["Factor"])
        elements = r.color_ramp.elements
        while len(elements) < len(stops):
            elements.new(0.5)
        for element, (pos, color) in zip(elements, stops, strict=True):
            element.position = pos
            element.color = (*color, 1.0) if len(color) == 3 else color
        return r.outputs["Color"]

    def mix(self, factor: bpy.types.NodeSocket | float, a: bpy.types.NodeSocket | tuple,
            b: bpy.types.NodeSocket | tuple, blend: str = "MIX") -> bpy.types.NodeSocket:  # fmt: skip
        m = self.node("ShaderNodeMix", data_type="RGBA", blend_type=blend)
        sockets = {s.identifier: s for s in m.inputs}
        for socket, value in ((sockets["Factor_Float"], factor), (sockets["A_Color"], a), (sockets["B_Color"], b)):
            if isinstance(value, bpy.types.NodeSocket):
                self.link(value, socket)
            else:
                socket.default_value = value if not isinstance(value, tuple) or len(value) == 4 else (*value, 1.0)
        return next(s for s in m.outputs if s.identifier == "Result_Color")

    def attribute(self, name: str, kind: str = "GEOMETRY") -> bpy.types.Node:
        return self.node("ShaderNodeAttribute", attribute_name=name, attribute_type=kind)

    def object_color(self) -> bpy.types.NodeSocket:
        return self.node("ShaderNodeObjectInfo").outputs["Color"]

    def surface(self, color: bpy.types.NodeSocket | tuple, roughness: float = 0.8, metallic: float = 0.0,
                specular: float = 0.3) -> None:  # fmt: skip
        if isinstance(color, bpy.types.NodeSocket):
            self.link(color, self.bsdf.inputs["Base Color"])
        else:
            self.bsdf.inputs["Base Color"].default_value = (*color, 1.0)
        self.bsdf.inputs["Roughness"].default_value = roughness
        self.bsdf.inputs["Metallic"].default_value = metallic
        self.bsdf.inputs["Specular IOR Level"].default_value = specular


def _ground(g: _Graph) -> None:
    co = g.coords()
    dirt = g.ramp(g.noise(co, 0.9, 6.0, 0.6, 0.3).outputs["Fac"],
                  [(0.3, (0.16, 0.11, 0.07)), (0.5, (0.33, 0.24, 0.15)), (0.7, (0.45, 0.37, 0.26))])  # fmt: skip
    speck = g.ramp(g.noise(co, 9.0, 2.0, 0.5).outputs["Fac"], [(0.35, (0.7, 0.7, 0.7)), (0.65, (1.2, 1.2, 1.2))])
    dirt = g.mix(1.0, dirt, speck, "MULTIPLY")
    stones = g.node("ShaderNodeTexVoronoi")
    g.link(co, stones.inputs["Vector"])
    stones.inputs["Scale"].default_value = 9.0
    gravel = g.ramp(stones.outputs["Color"], [(0.0, (0.22, 0.21, 0.2)), (1.0, (0.62, 0.6, 0.56))])
    gravel = g.mix(1.0, gravel, speck, "MULTIPLY")
    grass = g.ramp(g.noise(co, 2.5, 6.0, 0.65, 0.5).outputs["Fac"],
                   [(0.35, (0.06, 0.12, 0.03)), (0.55, (0.14, 0.25, 0.06)), (0.7, (0.3, 0.36, 0.12))])  # fmt: skip
    color = g.mix(g.attribute("gravel").outputs["Fac"], dirt, gravel)
    color = g.mix(g.attribute("grass").outputs["Fac"], color, grass)
    g.surface(color, roughness=0.95, specular=0.2)


def _ground_photo(g: _Graph) -> None:
    """The ground with its gravel and grass from photo tiles of a real survey (textures/), the dirt procedural."""
    co = g.coords()
    dirt = g.ramp(g.noise(co, 0.9, 6.0, 0.6, 0.3).outputs["Fac"],
                  [(0.3, (0.16, 0.11, 0.07)), (0.5, (0.33, 0.24, 0.15)), (0.7, (0.45, 0.37, 0.26))])  # fmt: skip
    speck = g.ramp(g.noise(co, 9.0, 2.0, 0.5).outputs["Fac"], [(0.35, (0.7, 0.7, 0.7)), (0.65, (1.2, 1.2, 1.2))])
    dirt = g.mix(1.0, dirt, speck, "MULTIPLY")
    # The tiles are photos through a camera's tone curve in sun: scaled down to the albedo of the ground.
    gravel = g.mix(1.0, _tile(g, "gravel", blend=True), (0.45, 0.45, 0.45), "MULTIPLY")
    grass = g.mix(1.0, _tile(g, "grass", blend=True), (0.45, 0.45, 0.45), "MULTIPLY")
    color = g.mix(g.attribute("gravel").outputs["Fac"], dirt, gravel)
    color = g.mix(g.attribute("grass").outputs["Fac"], color, grass)
    g.surface(color, roughness=0.95, specular=0.2)


def _plywood(g: _Graph) -> None:
    co = g.coords()
    wave = g.node("ShaderNodeTexWave", wave_type="BANDS", bands_direction="X", wave_profile="SIN")
    g.link(co, wave.inputs["Vector"])
    wave.inputs["Scale"].default_value = 1.2
    wave.inputs["Distortion"].default_value = 9.0
    wave.inputs["Detail"].default_value = 3.0
    wave.inputs["Detail Scale"].default_value = 1.5
    grain = g.ramp(wave.outputs["Fac"], [(0.1, (0.42, 0.27, 0.13)), (0.6, (0.72, 0.53, 0.3)), (1.0, (0.8, 0.63, 0.4))])
    knots = g.ramp(g.noise(co, 3.0, 3.0, 0.5).outputs["Fac"], [(0.3, (0.75, 0.75, 0.75)), (0.7, (1.1, 1.1, 1.1))])
    color = g.mix(1.0, grain, knots, "MULTIPLY")
    sheet = g.ramp(g.attribute("part").outputs["Fac"], [(0.0, (0.8, 0.75, 0.7)), (1.0, (1.1, 1.05, 1.0))])
    color = g.mix(1.0, color, sheet, "MULTIPLY")
    g.surface(g.mix(0.35, color, g.object_color(), "MULTIPLY"), roughness=0.75)


def _metal(g: _Graph, base: bpy.types.NodeSocket | tuple, rust_amount: float, metallic: float, scale: float) -> None:
    co = g.coords()
    grime = g.ramp(g.noise(co, scale, 5.0, 0.6).outputs["Fac"], [(0.3, (0.6, 0.6, 0.6)), (0.7, (1.1, 1.1, 1.1))])
    color = g.mix(1.0, base, grime, "MULTIPLY")
    rust_mask = g.ramp(g.noise(co, scale * 0.6, 4.0, 0.6, 0.4).outputs["Fac"],
                       [(1.0 - rust_amount * 0.6, (0, 0, 0)), (1.0 - rust_amount * 0.5, (1, 1, 1))])  # fmt: skip
    rust = g.ramp(g.noise(co, scale * 3, 3.0).outputs["Fac"], [(0.3, (0.2, 0.07, 0.02)), (0.7, (0.45, 0.2, 0.06))])
    g.surface(g.mix(rust_mask, color, rust), roughness=0.55, metallic=metallic)


def _plastic(g: _Graph, base: bpy.types.NodeSocket | tuple, scale: float = 3.0, contrast: float = 0.15) -> None:
    co = g.coords()
    dirt = g.ramp(g.noise(co, scale, 5.0, 0.6).outputs["Fac"],
                  [(0.3, (1 - 2 * contrast,) * 3), (0.7, (1 + contrast * 0.5,) * 3)])  # fmt: skip
    g.surface(g.mix(1.0, base, dirt, "MULTIPLY"), roughness=0.45, specular=0.4)


def _concrete(g: _Graph) -> None:
    co = g.coords()
    c = g.ramp(g.noise(co, 1.5, 6.0, 0.6).outputs["Fac"], [(0.3, (0.35, 0.35, 0.34)), (0.7, (0.62, 0.61, 0.58))])
    speck = g.ramp(g.noise(co, 12.0, 1.0).outputs["Fac"], [(0.3, (0.85, 0.85, 0.85)), (0.7, (1.1, 1.1, 1.1))])
    g.surface(g.mix(1.0, c, speck, "MULTIPLY"), roughness=0.9)


def _container(g: _Graph) -> None:
    co = g.coords()
    wave = g.node("ShaderNodeTexWave", wave_type="BANDS", bands_direction="X", wave_profile="SAW")
    g.link(co, wave.inputs["Vector"])
    wave.inputs["Scale"].default_value = 3.5
    ribs = g.ramp(wave.outputs["Fac"], [(0.0, (0.65, 0.65, 0.65)), (0.5, (1.0, 1.0, 1.0)), (1.0, (0.8, 0.8, 0.8))])
    base = g.mix(1.0, g.object_color(), ribs, "MULTIPLY")
    _metal_tail(g, base)


def _metal_tail(g: _Graph, base: bpy.types.NodeSocket) -> None:
    co = g.coords()
    grime = g.ramp(g.noise(co, 1.2, 6.0, 0.6).outputs["Fac"], [(0.3, (0.55, 0.55, 0.55)), (0.7, (1.1, 1.1, 1.1))])
    g.surface(g.mix(1.0, base, grime, "MULTIPLY"), roughness=0.6, metallic=0.2)


def _soil(g: _Graph) -> None:
    co = g.coords()
    c = g.ramp(g.noise(co, 1.5, 6.0, 0.65, 0.6).outputs["Fac"],
               [(0.3, (0.1, 0.06, 0.035)), (0.5, (0.22, 0.14, 0.08)), (0.75, (0.36, 0.26, 0.16))])  # fmt: skip
    clods = g.ramp(g.noise(co, 8.0, 2.0).outputs["Fac"], [(0.35, (0.6, 0.6, 0.6)), (0.65, (1.2, 1.2, 1.2))])
    g.surface(g.mix(1.0, c, clods, "MULTIPLY"), roughness=1.0, specular=0.1)


def _fabric(g: _Graph) -> None:
    co = g.coords()
    weave = g.ramp(g.noise(co, 6.0, 3.0, 0.5).outputs["Fac"], [(0.3, (0.6, 0.6, 0.6)), (0.7, (1.1, 1.1, 1.1))])
    g.surface(g.mix(1.0, g.object_color(), weave, "MULTIPLY"), roughness=0.9)


TEXTURES = Path(__file__).resolve().parent / "textures"
TILE_GSD_M = 0.0525  # ground size of a tile's pixel (textures/NOTICE.md)


def _tile(g: _Graph, name: str, blend: bool = False) -> bpy.types.NodeSocket:
    """A photo tile of textures/ (cut from a real survey) repeated mirrored at its true ground size. blend: mixed
    by slow noise with a second copy turned 37 degrees, so the repeats of a small tile do not line up in rows."""
    image = bpy.data.images.load(str(TEXTURES / f"{name}.jpg"), check_existing=True)
    w, h = image.size
    colours = []
    for turn in ((0.0, 0.37) if blend else (0.0,)):
        mapping = g.node("ShaderNodeMapping")
        g.link(g.coords(), mapping.inputs["Vector"])
        mapping.inputs["Scale"].default_value = (1.0 / (w * TILE_GSD_M), 1.0 / (h * TILE_GSD_M), 1.0)
        mapping.inputs["Rotation"].default_value = (0.0, 0.0, turn * 1.7)
        node = g.node("ShaderNodeTexImage", image=image, extension="MIRROR", interpolation="Linear")
        g.link(mapping.outputs["Vector"], node.inputs["Vector"])
        colours.append(node.outputs["Color"])
    if not blend:
        return colours[0]
    mask = g.ramp(g.noise(g.coords(), 0.3, 2.0, 0.5).outputs["Fac"], [(0.42, (0, 0, 0)), (0.58, (1, 1, 1))])
    return g.mix(mask, colours[0], colours[1])


def _precast(g: _Graph, low: tuple, high: tuple) -> None:
    """Precast concrete: pale, smooth at a metre, pitted and stained at a few centimetres."""
    co = g.coords()
    c = g.ramp(g.noise(co, 1.2, 5.0, 0.55).outputs["Fac"], [(0.3, low), (0.7, high)])
    speck = g.ramp(g.noise(co, 14.0, 2.0).outputs["Fac"], [(0.3, (0.88, 0.88, 0.88)), (0.7, (1.06, 1.06, 1.06))])
    stain = g.ramp(g.noise(co, 0.6, 3.0, 0.6, 0.5).outputs["Fac"], [(0.55, (1.0, 1.0, 1.0)), (0.8, (0.8, 0.77, 0.7))])
    g.surface(g.mix(1.0, g.mix(1.0, c, speck, "MULTIPLY"), stain, "MULTIPLY"), roughness=0.88)


def _rock(g: _Graph, low: tuple, high: tuple, scale: float) -> None:
    co = g.coords()
    c = g.ramp(g.noise(co, scale, 7.0, 0.65, 0.4).outputs["Fac"], [(0.3, low), (0.7, high)])
    grain = g.node("ShaderNodeTexVoronoi")
    g.link(co, grain.inputs["Vector"])
    grain.inputs["Scale"].default_value = scale * 8
    speck = g.ramp(grain.outputs["Distance"], [(0.0, (0.7, 0.7, 0.7)), (0.5, (1.1, 1.1, 1.1))])
    g.surface(g.mix(1.0, c, speck, "MULTIPLY"), roughness=0.95, specular=0.2)


def _asphalt(g: _Graph) -> None:
    co = g.coords()
    # The tile is a sunlit pale road seen through a camera's tone curve: darkened to an asphalt's albedo.
    wear = g.ramp(g.noise(co, 0.4, 4.0, 0.6).outputs["Fac"], [(0.3, (0.3, 0.3, 0.3)), (0.7, (0.45, 0.45, 0.45))])
    g.surface(g.mix(1.0, _tile(g, "asphalt"), wear, "MULTIPLY"), roughness=0.85, specular=0.25)


def _litter(g: _Graph) -> None:
    """Paper, plastic bags, cans and cups: one flat colour a piece, picked by the piece's `part`."""
    r = g.node("ShaderNodeValToRGB")
    g.link(g.attribute("part").outputs["Fac"], r.inputs["Factor"])
    r.color_ramp.interpolation = "CONSTANT"
    stops = [(0.0, (0.85, 0.85, 0.82)), (0.3, (0.05, 0.05, 0.06)), (0.45, (0.05, 0.15, 0.6)), (0.6, (0.6, 0.05, 0.03)),
             (0.75, (0.8, 0.65, 0.1)), (0.88, (0.45, 0.45, 0.42))]  # fmt: skip
    while len(r.color_ramp.elements) < len(stops):
        r.color_ramp.elements.new(0.5)
    for element, (pos, color) in zip(r.color_ramp.elements, stops, strict=True):
        element.position, element.color = pos, (*color, 1.0)
    g.surface(r.outputs["Color"], roughness=0.5, specular=0.4)


PRESETS = {
    "ground": _ground,
    "ground_photo": _ground_photo,
    "plywood": _plywood,
    "steel_painted": lambda g: _metal(g, g.object_color(), 0.5, 0.3, 2.0),
    "pvc": lambda g: _plastic(g, (0.82, 0.83, 0.84), scale=2.5, contrast=0.12),
    "pvc_inside": lambda g: _plastic(g, (0.35, 0.35, 0.37), scale=6.0, contrast=0.1),
    "steel_pipe": lambda g: _metal(g, g.object_color(), 0.7, 0.6, 3.0),
    "rust": lambda g: _plastic(g, (0.12, 0.06, 0.03), scale=8.0, contrast=0.1),
    "toilet_body": lambda g: _plastic(g, g.object_color(), scale=2.0, contrast=0.12),
    "toilet_roof": lambda g: _plastic(g, (0.85, 0.85, 0.82), scale=3.0, contrast=0.15),
    "toilet_door": lambda g: _plastic(g, g.mix(1.0, g.object_color(), (0.7, 0.7, 0.7), "MULTIPLY"), 4.0, 0.15),
    "concrete": _concrete,
    "steel_frame": lambda g: _metal(g, (0.45, 0.2, 0.1), 0.3, 0.2, 1.0),
    "container": _container,
    "car_paint": lambda g: _metal(g, g.object_color(), 0.15, 0.5, 1.5),
    "tyre": lambda g: _plastic(g, (0.03, 0.03, 0.03), scale=10.0, contrast=0.2),
    "glass": lambda g: _plastic(g, (0.05, 0.07, 0.09), scale=1.0, contrast=0.05),
    "soil": _soil,
    "fence_post": lambda g: _metal(g, (0.6, 0.62, 0.63), 0.2, 0.7, 2.0),
    "fence_screen": _fabric,
    # Hard negatives (addon/io/site/negatives.py).
    "precast": lambda g: _precast(g, (0.5, 0.5, 0.48), (0.74, 0.73, 0.7)),
    "precast_inside": lambda g: _precast(g, (0.12, 0.12, 0.115), (0.24, 0.235, 0.225)),
    "iron": lambda g: _metal(g, (0.07, 0.07, 0.07), 0.6, 0.5, 4.0),
    "rock": lambda g: _rock(g, (0.2, 0.19, 0.17), (0.5, 0.46, 0.41), 3.0),
    "rubble": lambda g: _rock(g, (0.3, 0.28, 0.25), (0.6, 0.58, 0.55), 6.0),
    "asphalt": _asphalt,
    "dirt_road": lambda g: _rock(g, (0.3, 0.24, 0.17), (0.52, 0.44, 0.33), 1.0),
    "mud": lambda g: _rock(g, (0.05, 0.04, 0.03), (0.13, 0.1, 0.07), 2.0),
    "water": lambda g: g.surface((0.015, 0.02, 0.025), roughness=0.04, specular=0.7),
    "litter": _litter,
    "canopy": lambda g: _plastic(g, (0.05, 0.15, 0.04), scale=2.0, contrast=0.2),
}


def get(name: str) -> bpy.types.Material:
    """The material of a preset, made once per blend file."""
    key = f"site_{name}"
    material = bpy.data.materials.get(key)
    if material is not None and material.get(_CACHE_TAG):
        return material
    material = bpy.data.materials.new(key)
    material[_CACHE_TAG] = True
    if material.node_tree is None:  # Blender before 5.0 makes materials without nodes
        material.use_nodes = True
    PRESETS[name](_Graph(material))
    return material
