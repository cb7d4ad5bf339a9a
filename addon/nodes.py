"""Geometry nodes and materials: points drawn as camera-facing discs or spheres, coloured by a mode.

All colouring happens in one geometry-node group evaluated at render time, so the modifier's inputs
(mode, wind speed, highlighted class) can be keyframed and the colours follow frame by frame.
The group drops every imported attribute before instancing and keeps only the display colour, so a
million points realise into a mesh that Cycles and EEVEE both render without running out of memory.
"""

from __future__ import annotations

import bpy

from .io import cloudprep, scales

GROUP_NAME = "DebrisTwin Cloud"
MATERIAL_NAME = "DebrisTwin Points"
MODIFIER_NAME = "DebrisTwin"
# Bumped whenever the group's layout changes, so an old .blend gets a rebuilt group.
GROUP_VERSION = 1
COLOR_ATTRIBUTE = "dt_color"
CLASS_COLOR_ATTRIBUTE = "dt_class_color"
RIM_ATTRIBUTE = "dt_rim"
SHAPES = ("DISC", "SPHERE")

# (name, socket type, default, min, max, description); the order is the modifier's panel order.
INPUTS = (
    ("Mode", "NodeSocketInt", 0, 0, len(scales.MODES) - 1, "0 class, 1 kinetic energy, 2 volume, 3 confidence"),
    ("Wind speed", "NodeSocketFloat", 33.1, 0.0, 200.0, "1-minute sustained wind (m/s); picks the category"),
    ("Category 1 speed", "NodeSocketFloat", 33.1, 0.0, 200.0, "Lower bound of category 1 (m/s)"),
    ("Category 2 speed", "NodeSocketFloat", 42.9, 0.0, 200.0, "Lower bound of category 2 (m/s)"),
    ("Category 3 speed", "NodeSocketFloat", 49.6, 0.0, 200.0, "Lower bound of category 3 (m/s)"),
    ("Category 4 speed", "NodeSocketFloat", 58.1, 0.0, 200.0, "Lower bound of category 4 (m/s)"),
    ("Category 5 speed", "NodeSocketFloat", 70.2, 0.0, 200.0, "Lower bound of category 5 (m/s)"),
    ("KE min", "NodeSocketFloat", 1.0, 1e-9, 1e15, "Bottom of the logarithmic energy scale (J)"),
    ("KE max", "NodeSocketFloat", 1e6, 1e-9, 1e15, "Top of the logarithmic energy scale (J)"),
    ("Volume max", "NodeSocketFloat", 1.0, 1e-9, 1e9, "Top of the volume scale (m^3)"),
    ("Highlight class", "NodeSocketInt", -1, -1, 255, "Class id shown in colour, the others greyed; -1 all"),
    ("Point size", "NodeSocketFloat", 0.9, 0.05, 10.0, "Radius of each drawn point over its local spacing"),
    ("Point radius", "NodeSocketFloat", 0.0, 0.0, 100.0, "Radius of every drawn point (m); 0: by local spacing"),
    ("Shape", "NodeSocketInt", 0, 0, 1, "0 camera-facing disc, 1 sphere"),
)
INPUT_NAMES = tuple(entry[0] for entry in INPUTS)


def input_identifier(name: str) -> str:
    """The modifier key ('Socket_N') of a group input, for mod[key] and keyframe data paths."""
    group = ensure_group()
    return group.interface.items_tree[name].identifier


def data_path(name: str) -> str:
    """Animation data path of a modifier input, relative to the cloud object."""
    return f'modifiers["{MODIFIER_NAME}"]["{input_identifier(name)}"]'


def get_input(obj: bpy.types.Object, name: str) -> float | int:
    return obj.modifiers[MODIFIER_NAME][input_identifier(name)]


def set_input(obj: bpy.types.Object, name: str, value: float | int) -> None:
    mod = obj.modifiers[MODIFIER_NAME]
    key = input_identifier(name)
    mod[key] = type(mod[key])(value)
    # Writing an IDProperty does not tag the object; without this the depsgraph keeps old colours.
    obj.update_tag()


def socket_in(node: bpy.types.Node, identifier: str) -> bpy.types.NodeSocket:
    """Input by identifier: several nodes have same-named inputs per data type (Mix, Compare)."""
    return next(s for s in node.inputs if s.identifier == identifier)


def socket_out(node: bpy.types.Node, identifier: str) -> bpy.types.NodeSocket:
    return next(s for s in node.outputs if s.identifier == identifier)


class _Tree:
    """Small helper so the node graph reads like the formula it computes."""

    def __init__(self, tree: bpy.types.NodeTree) -> None:
        self.tree = tree
        self.column = 0

    def node(self, kind: str, **props: object) -> bpy.types.Node:
        node = self.tree.nodes.new(kind)
        for key, value in props.items():
            setattr(node, key, value)
        node.location = (200 * (self.column // 12), -120 * (self.column % 12))
        self.column += 1
        return node

    def link(self, src: bpy.types.NodeSocket, dst: bpy.types.NodeSocket) -> None:
        self.tree.links.new(src, dst)

    def feed(self, socket: bpy.types.NodeSocket, value: object) -> None:
        if isinstance(value, bpy.types.NodeSocket):
            self.link(value, socket)
        else:
            socket.default_value = value

    def math(self, op: str, a: object, b: object = 0.0, *, clamp: bool = False) -> bpy.types.NodeSocket:
        node = self.node("ShaderNodeMath", operation=op, use_clamp=clamp)
        self.feed(node.inputs[0], a)
        self.feed(node.inputs[1], b)
        return node.outputs[0]

    def mix_color(self, factor: object, a: object, b: object, blend: str = "MIX") -> bpy.types.NodeSocket:
        node = self.node("ShaderNodeMix", data_type="RGBA", blend_type=blend)
        self.feed(socket_in(node, "Factor_Float"), factor)
        self.feed(socket_in(node, "A_Color"), a)
        self.feed(socket_in(node, "B_Color"), b)
        return socket_out(node, "Result_Color")

    def ramp(self, stops: tuple[str, ...], factor: object) -> bpy.types.NodeSocket:
        node = self.node("ShaderNodeValToRGB")
        set_ramp(node.color_ramp, stops)
        self.feed(node.inputs["Fac"], factor)
        return node.outputs["Color"]

    def named(self, name: str, data_type: str) -> bpy.types.NodeSocket:
        node = self.node("GeometryNodeInputNamedAttribute", data_type=data_type)
        node.inputs["Name"].default_value = name
        return node.outputs["Attribute"]

    def index_switch(self, data_type: str, index: object, items: list) -> bpy.types.NodeSocket:
        node = self.node("GeometryNodeIndexSwitch", data_type=data_type)
        while len(node.index_switch_items) < len(items):
            node.index_switch_items.new()
        self.feed(node.inputs["Index"], index)
        for i, item in enumerate(items):
            self.feed(socket_in(node, f"Item_{i}"), item)
        return node.outputs[0]


def set_ramp(ramp: bpy.types.ColorRamp, stops: tuple[str, ...]) -> None:
    """Put evenly spaced colours on a Color Ramp (scene-linear, linear interpolation)."""
    ramp.color_mode = "RGB"
    ramp.interpolation = "LINEAR"
    elements = scales.ramp_elements(stops)
    while len(ramp.elements) > 1:
        ramp.elements.remove(ramp.elements[-1])
    ramp.elements[0].position = 0.0
    for position, _ in elements[1:]:
        ramp.elements.new(position)
    for element, (position, rgb) in zip(ramp.elements, elements, strict=True):
        element.position = position
        element.color = (*rgb, 1.0)


def _rgba(color: str) -> tuple[float, float, float, float]:
    return (*scales.hex_to_linear(color), 1.0)


def _build_group(group: bpy.types.NodeTree, material: bpy.types.Material) -> None:
    """The point-display node group, node by node and link by link. Over 100 lines on purpose: one graph,
    read top to bottom in the order Blender's editor shows it; cut into parts, its links would cross them."""
    group.nodes.clear()
    group.interface.clear()
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    for name, socket_type, default, low, high, description in INPUTS:
        item = group.interface.new_socket(name, in_out="INPUT", socket_type=socket_type)
        item.default_value = default
        item.min_value = low
        item.max_value = high
        item.description = description
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group["dt_version"] = GROUP_VERSION

    t = _Tree(group)
    gin = t.node("NodeGroupInput")
    gout = t.node("NodeGroupOutput")
    src = gin.outputs["Geometry"]

    def inp(name: str) -> bpy.types.NodeSocket:
        return gin.outputs[name]

    # Colour of each source point, as a field evaluated on the imported mesh.
    cls = t.named("class", "INT")
    class_color = t.named(CLASS_COLOR_ATTRIBUTE, "FLOAT_COLOR")
    grey = _rgba(scales.NEUTRAL_GREY)

    # Category = how many lower bounds the wind speed reaches (the 1e-4 makes "reaches" inclusive).
    reached = None
    for k in range(1, 6):
        step = t.math("GREATER_THAN", t.math("ADD", inp("Wind speed"), 1e-4), inp(f"Category {k} speed"))
        reached = step if reached is None else t.math("ADD", reached, step)
    cat_index = t.math("ROUND", t.math("MINIMUM", t.math("MAXIMUM", t.math("SUBTRACT", reached, 1.0), 0.0), 4.0))
    ke = t.index_switch("FLOAT", cat_index, [t.named(name, "FLOAT") for name in scales.KE_FIELDS])
    log_lo = t.math("LOGARITHM", inp("KE min"), 10.0)
    log_hi = t.math("LOGARITHM", inp("KE max"), 10.0)
    log_ke = t.math("LOGARITHM", t.math("MAXIMUM", ke, 1e-30), 10.0)
    ke_t = t.math("DIVIDE", t.math("SUBTRACT", log_ke, log_lo), t.math("SUBTRACT", log_hi, log_lo), clamp=True)
    ke_color = t.mix_color(t.math("GREATER_THAN", ke, 0.0), grey, t.ramp(scales.KE_STOPS, ke_t))

    volume = t.named("volume", "FLOAT")
    vol_t = t.math("DIVIDE", volume, inp("Volume max"), clamp=True)
    vol_color = t.mix_color(t.math("GREATER_THAN", volume, 0.0), grey, t.ramp(scales.VIRIDIS_STOPS, vol_t))

    confidence = t.math("MAXIMUM", t.named("confidence", "FLOAT"), 0.0, clamp=True)
    conf_color = t.ramp(scales.VIRIDIS_STOPS, confidence)

    color = t.index_switch("RGBA", inp("Mode"), [class_color, ke_color, vol_color, conf_color])
    differs = t.node("FunctionNodeCompare", data_type="INT", operation="NOT_EQUAL")
    t.link(cls, socket_in(differs, "A_INT"))
    t.link(inp("Highlight class"), socket_in(differs, "B_INT"))
    active = t.node("FunctionNodeCompare", data_type="INT", operation="GREATER_EQUAL")
    t.link(inp("Highlight class"), socket_in(active, "A_INT"))
    socket_in(active, "B_INT").default_value = 0
    dim = t.node("FunctionNodeBooleanMath", operation="AND")
    t.link(differs.outputs[0], dim.inputs[0])
    t.link(active.outputs[0], dim.inputs[1])
    color = t.mix_color(dim.outputs[0], color, _rgba(scales.DIMMED_GREY))

    # Fresh points carrying only position and colour: the imported attributes stay on the mesh.
    size = t.node("GeometryNodeAttributeDomainSize", component="MESH")
    t.link(src, size.inputs["Geometry"])
    index = t.node("GeometryNodeInputIndex").outputs[0]
    position = t.node("GeometryNodeInputPosition").outputs[0]
    sample_pos = t.node("GeometryNodeSampleIndex", data_type="FLOAT_VECTOR", domain="POINT")
    t.link(src, sample_pos.inputs["Geometry"])
    t.link(position, sample_pos.inputs["Value"])
    t.link(index, sample_pos.inputs["Index"])
    fixed = t.math("GREATER_THAN", inp("Point radius"), 0.0)
    by_spacing = t.math("MULTIPLY", t.named(cloudprep.SPACING_ATTRIBUTE, "FLOAT"), inp("Point size"))
    radius = t.node("GeometryNodeSwitch", input_type="FLOAT")
    t.link(fixed, radius.inputs["Switch"])
    t.link(by_spacing, radius.inputs["False"])
    t.link(inp("Point radius"), radius.inputs["True"])
    sample_radius = t.node("GeometryNodeSampleIndex", data_type="FLOAT", domain="POINT")
    t.link(src, sample_radius.inputs["Geometry"])
    t.link(radius.outputs[0], sample_radius.inputs["Value"])
    t.link(index, sample_radius.inputs["Index"])
    sample_col = t.node("GeometryNodeSampleIndex", data_type="FLOAT_COLOR", domain="POINT")
    t.link(src, sample_col.inputs["Geometry"])
    t.link(color, sample_col.inputs["Value"])
    t.link(index, sample_col.inputs["Index"])
    points = t.node("GeometryNodePoints")
    t.link(size.outputs["Point Count"], points.inputs["Count"])
    t.link(sample_pos.outputs[0], points.inputs["Position"])
    t.link(sample_radius.outputs[0], points.inputs["Radius"])
    store = t.node("GeometryNodeStoreNamedAttribute", data_type="FLOAT_COLOR", domain="POINT")
    store.inputs["Name"].default_value = COLOR_ATTRIBUTE
    t.link(points.outputs[0], store.inputs["Geometry"])
    t.link(sample_col.outputs[0], store.inputs["Value"])

    # Unit disc (fan: centre vertex + 6 on the rim; dt_rim 0..1 shades it like a sphere) or sphere.
    disc = t.node("GeometryNodeMeshCircle", fill_type="TRIANGLE_FAN")
    disc.inputs["Vertices"].default_value = 6
    disc.inputs["Radius"].default_value = 1.0
    rim = t.node("GeometryNodeStoreNamedAttribute", data_type="FLOAT", domain="POINT")
    rim.inputs["Name"].default_value = RIM_ATTRIBUTE
    t.link(disc.outputs["Mesh"], rim.inputs["Geometry"])
    length = t.node("ShaderNodeVectorMath", operation="LENGTH")
    t.link(t.node("GeometryNodeInputPosition").outputs[0], length.inputs[0])
    t.link(length.outputs["Value"], rim.inputs["Value"])
    sphere = t.node("GeometryNodeMeshIcoSphere")
    sphere.inputs["Radius"].default_value = 1.0
    sphere.inputs["Subdivisions"].default_value = 1
    smooth = t.node("GeometryNodeSetShadeSmooth")
    t.link(sphere.outputs["Mesh"], smooth.inputs["Geometry"])
    is_sphere = t.node("FunctionNodeCompare", data_type="INT", operation="EQUAL")
    t.link(inp("Shape"), socket_in(is_sphere, "A_INT"))
    socket_in(is_sphere, "B_INT").default_value = 1
    shape = t.node("GeometryNodeSwitch", input_type="GEOMETRY")
    t.link(is_sphere.outputs[0], shape.inputs["Switch"])
    t.link(rim.outputs[0], shape.inputs["False"])
    t.link(smooth.outputs[0], shape.inputs["True"])

    # Discs turn to the active camera (its rotation relative to this object); none: they face up.
    camera = t.node("GeometryNodeInputActiveCamera")
    info = t.node("GeometryNodeObjectInfo", transform_space="RELATIVE")
    t.link(camera.outputs[0], info.inputs["Object"])
    instance = t.node("GeometryNodeInstanceOnPoints")
    t.link(store.outputs[0], instance.inputs["Points"])
    t.link(shape.outputs[0], instance.inputs["Instance"])
    t.link(info.outputs["Rotation"], instance.inputs["Rotation"])
    t.link(t.node("GeometryNodeInputRadius").outputs[0], instance.inputs["Scale"])
    realize = t.node("GeometryNodeRealizeInstances")
    t.link(instance.outputs[0], realize.inputs[0])
    set_mat = t.node("GeometryNodeSetMaterial")
    t.link(realize.outputs[0], set_mat.inputs["Geometry"])
    set_mat.inputs["Material"].default_value = material
    t.link(set_mat.outputs[0], gout.inputs["Geometry"])


def emission_material(name: str) -> tuple[bpy.types.Material, _Tree, bpy.types.Node]:
    """An emptied emission material (returned with its builder and emission node) that is no light.

    Emission keeps class colours exactly as stored under the Standard view; taking the surfaces
    out of light sampling stops Cycles from building a light tree over millions of triangles.
    """
    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender 4.x creates materials without nodes
        material.use_nodes = True
    material.node_tree.nodes.clear()
    material.cycles.emission_sampling = "NONE"
    t = _Tree(material.node_tree)
    emission = t.node("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    out = t.node("ShaderNodeOutputMaterial")
    t.link(emission.outputs[0], out.inputs["Surface"])
    return material, t, emission


def ensure_material() -> bpy.types.Material:
    material = bpy.data.materials.get(MATERIAL_NAME)
    if material is not None and material.get("dt_version") == GROUP_VERSION:
        return material
    material, t, emission = emission_material(MATERIAL_NAME)
    material["dt_version"] = GROUP_VERSION
    color = t.node("ShaderNodeAttribute", attribute_type="GEOMETRY", attribute_name=COLOR_ATTRIBUTE)
    rim = t.node("ShaderNodeAttribute", attribute_type="GEOMETRY", attribute_name=RIM_ATTRIBUTE)
    facing = t.node("ShaderNodeLayerWeight")
    facing.inputs["Blend"].default_value = 0.5
    relief = t.node("ShaderNodeValue", name="Relief", label="Relief")
    relief.outputs[0].default_value = 0.3
    # Darken towards each point's rim (disc: the stored rim distance; sphere: grazing angle), so
    # neighbouring points read as surfaces, while every point's centre keeps its exact colour.
    edge = t.math("MAXIMUM", t.math("MULTIPLY", rim.outputs["Fac"], rim.outputs["Fac"]), facing.outputs["Facing"])
    shade = t.math("SUBTRACT", 1.0, t.math("MULTIPLY", relief.outputs[0], edge), clamp=True)
    shaded = t.mix_color(1.0, color.outputs["Color"], shade, blend="MULTIPLY")
    t.link(shaded, emission.inputs["Color"])
    return material


def ensure_group() -> bpy.types.NodeTree:
    group = bpy.data.node_groups.get(GROUP_NAME)
    if group is not None and group.get("dt_version") == GROUP_VERSION:
        return group
    if group is None:
        group = bpy.data.node_groups.new(GROUP_NAME, "GeometryNodeTree")
    _build_group(group, ensure_material())
    return group


def add_modifier(obj: bpy.types.Object, values: dict[str, float | int]) -> bpy.types.Modifier:
    """Attach the cloud group to obj with the given input values (by input name)."""
    mod = obj.modifiers.get(MODIFIER_NAME) or obj.modifiers.new(MODIFIER_NAME, "NODES")
    mod.node_group = ensure_group()
    for name, value in values.items():
        set_input(obj, name, value)
    return mod
