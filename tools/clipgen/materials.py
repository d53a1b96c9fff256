"""Procedural Cycles materials: rich, non-repeating, high-frequency textures for feature tracking.

Each surface gets its own seeded recipe (a noise base, coloured cells, fine speckle and a
surface-specific layer), so no two surfaces look alike and no pattern repeats exactly.
"""
from __future__ import annotations

import colorsys

import bpy
import numpy as np


def _palette(rng: np.random.Generator, n: int) -> list[tuple[float, float, float, float]]:
    """n colours around a random hue, alternating dark and bright so the texture has contrast."""
    hue = rng.uniform()
    out = []
    for i in range(n):
        h = (hue + rng.uniform(-0.12, 0.12) + (0.5 if i == n - 1 and rng.uniform() < 0.5 else 0.0)) % 1.0
        v = rng.uniform(0.05, 0.25) if i % 2 == 0 else rng.uniform(0.45, 0.85)
        r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(0.35, 0.9), v)
        out.append((r, g, b, 1.0))
    return out


class _Builder:
    def __init__(self, name: str):
        self.mat = bpy.data.materials.new(name)
        self.nt = self.mat.node_tree
        self.nt.nodes.clear()

    def node(self, kind: str, **inputs):
        n = self.nt.nodes.new(kind)
        for key, value in inputs.items():
            if hasattr(value, "bl_idname") or isinstance(value, bpy.types.NodeSocket):
                self.nt.links.new(value, n.inputs[key])
            else:
                n.inputs[key].default_value = value
        return n

    def ramp(self, factor, colors):
        n = self.nt.nodes.new("ShaderNodeValToRGB")
        self.nt.links.new(factor, n.inputs["Factor"])
        elems = n.color_ramp.elements
        while len(elems) < len(colors):
            elems.new(0.5)
        for i, (e, c) in enumerate(zip(elems, colors)):
            e.position = (i + 0.5) / len(colors) if len(colors) > 2 else float(i)
            e.color = c
        return n.outputs["Color"]

    def mix(self, factor, a, b, blend: str = "MIX"):
        n = self.nt.nodes.new("ShaderNodeMix")
        n.data_type, n.blend_type = "RGBA", blend
        inputs = {s.identifier: s for s in n.inputs}
        for sock, val in (("Factor_Float", factor), ("A_Color", a), ("B_Color", b)):
            if isinstance(val, bpy.types.NodeSocket):
                self.nt.links.new(val, inputs[sock])
            else:
                inputs[sock].default_value = val
        return next(s for s in n.outputs if s.identifier == "Result_Color")


def textured_material(name: str, rng: np.random.Generator, kind: str, scale: float = 1.0) -> bpy.types.Material:
    """A material for one surface; `kind` is floor, wall, table or object; `scale` multiplies frequencies."""
    b = _Builder(name)
    coords = b.node("ShaderNodeTexCoord").outputs["Object"]
    mapping = b.node("ShaderNodeMapping", Vector=coords, Location=tuple(rng.uniform(-50, 50, 3)),
                     Rotation=tuple(rng.uniform(0, 2 * np.pi, 3)))
    vec = mapping.outputs["Vector"]
    colors = _palette(rng, 4)
    base_noise = b.node("ShaderNodeTexNoise", Vector=vec, Scale=rng.uniform(2.5, 5.0) * scale, Detail=5.0,
                        Roughness=rng.uniform(0.55, 0.7), Distortion=rng.uniform(0.0, 1.5))
    color = b.ramp(base_noise.outputs["Factor"], colors[:3])
    cells = b.node("ShaderNodeTexVoronoi", Vector=vec, Scale=rng.uniform(7.0, 14.0) * scale,
                   Randomness=rng.uniform(0.7, 1.0))
    cell_mask = b.node("ShaderNodeTexNoise", Vector=vec, Scale=rng.uniform(1.5, 3.0) * scale, Detail=0.0)
    cell_gate = b.ramp(cell_mask.outputs["Factor"], [(0, 0, 0, 1), (1, 1, 1, 1)])
    cell_color = b.mix(0.5, cells.outputs["Color"], colors[3], "MULTIPLY")
    color = b.mix(b.node("ShaderNodeSeparateColor", Color=cell_gate).outputs[0], color, cell_color)
    if kind == "floor":  # planks with noisy joints and per-plank tint
        warp = b.node("ShaderNodeTexNoise", Vector=vec, Scale=6.0, Detail=3.0)
        warped = b.mix(0.04, vec, warp.outputs["Color"], "LINEAR_LIGHT")
        planks = b.node("ShaderNodeTexBrick", Vector=warped, Scale=rng.uniform(2.0, 3.0), **{
            "Color1": colors[1], "Color2": colors[2], "Mortar": (0.05, 0.04, 0.03, 1.0),
            "Mortar Size": 0.01, "Brick Width": rng.uniform(1.5, 2.5), "Row Height": 0.3, "Bias": 0.3})
        color = b.mix(0.45, color, planks.outputs["Color"])
    elif kind == "table":  # wood grain
        grain = b.node("ShaderNodeTexWave", Vector=vec, Scale=rng.uniform(3.0, 6.0), Distortion=rng.uniform(6, 12),
                       Detail=4.0, **{"Detail Scale": 2.0})
        color = b.mix(0.5, color, b.ramp(grain.outputs["Factor"], colors[1:3]), "OVERLAY")
    elif kind == "wall":  # large paint blotches and posters
        blot = b.node("ShaderNodeTexVoronoi", Vector=vec, Scale=rng.uniform(0.8, 1.6), Randomness=1.0)
        gate = b.ramp(blot.outputs["Distance"], [(1, 1, 1, 1), (0, 0, 0, 1)])
        color = b.mix(b.node("ShaderNodeSeparateColor", Color=gate).outputs[0], color, blot.outputs["Color"])
    else:  # objects: stripes that wrap around
        stripes = b.node("ShaderNodeTexWave", Vector=vec, Scale=rng.uniform(2.0, 4.0) * scale,
                         Distortion=rng.uniform(2, 6), Detail=3.0)
        color = b.mix(0.35, color, b.ramp(stripes.outputs["Factor"], [colors[0], colors[3]]))
    speckle = b.node("ShaderNodeTexNoise", Vector=vec, Scale=rng.uniform(25.0, 45.0) * scale, Detail=3.0)
    color = b.mix(0.4, color, b.ramp(speckle.outputs["Factor"], [(0.0, 0.0, 0.0, 1.0), (1.0, 1.0, 1.0, 1.0)]),
                  "OVERLAY")
    bsdf = b.node("ShaderNodeBsdfPrincipled", **{"Base Color": color, "Roughness": rng.uniform(0.45, 0.85)})
    out = b.node("ShaderNodeOutputMaterial")
    b.nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return b.mat
