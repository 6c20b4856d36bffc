"""The Blender side of ``sim.blender``: runs as a script under an interpreter that can
``import bpy``; imports nothing of the project (Blender's wheel wants its own numpy, < 2).

    python sim/blender_worker.py SCENE.npz THREADS SAMPLES

Reads the scene (vertices, faces, sRGB colours, sky, sun) once, then one JSON request
per stdin line ``{"R": 3×3 camera→world (OpenCV axes), "c": centre, "width", "height",
"hfov_deg", "out": PNG path}`` and answers ``@@ok <path>`` (or ``@@error <message>``) on
stdout once the PNG is written. Blender logs to stdout too; replies start with ``@@``.
"""
from __future__ import annotations

import json
import math
import sys


def srgb_to_linear(c):
    import numpy as np

    c = np.asarray(c, float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def build(npz_path: str, threads: int, samples: int):
    import bpy
    import numpy as np
    from mathutils import Vector

    data = np.load(npz_path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.render.use_persistent_data = True  # keep the BVH between frames
    scene.render.threads_mode = "FIXED"
    scene.render.threads = threads
    scene.view_settings.view_transform = "Standard"  # AgX (the default) desaturates
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.resolution_percentage = 100

    V, F = data["vertices"].astype(float), data["faces"].astype(int)
    mesh = bpy.data.meshes.new("scene")
    mesh.vertices.add(len(V))
    mesh.vertices.foreach_set("co", V.ravel())
    mesh.loops.add(3 * len(F))
    mesh.loops.foreach_set("vertex_index", F.ravel())
    mesh.polygons.add(len(F))
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * len(F), 3))
    mesh.update(calc_edges=True)
    mesh.validate()
    colors = np.c_[srgb_to_linear(data["colors"]), np.ones(len(V))].astype(np.float32)
    attr = mesh.color_attributes.new("albedo", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", colors.ravel())
    material = bpy.data.materials.new("albedo")
    material.use_nodes = True
    nodes = material.node_tree.nodes
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.9
    attribute = nodes.new("ShaderNodeVertexColor")
    attribute.layer_name = "albedo"
    material.node_tree.links.new(attribute.outputs["Color"], bsdf.inputs["Base Color"])
    mesh.materials.append(material)
    obj = bpy.data.objects.new("scene", mesh)
    scene.collection.objects.link(obj)

    world = bpy.data.worlds.new("sky")
    world.use_nodes = True
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (*srgb_to_linear(data["sky_horizon"]), 1.0)
    background.inputs["Strength"].default_value = float(data["sky_strength"])
    scene.world = world

    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy = float(data["sun_strength"])
    sun.angle = math.radians(1.0)
    sun_obj = bpy.data.objects.new("sun", sun)
    sun_obj.rotation_mode = "QUATERNION"
    sun_obj.rotation_quaternion = Vector(data["sun"].tolist()).to_track_quat("Z", "Y")  # emits along −Z
    scene.collection.objects.link(sun_obj)

    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit = "HORIZONTAL"
    camera.sensor_width = 36.0
    camera.clip_start = 0.05
    camera.clip_end = 5000.0
    cam_obj = bpy.data.objects.new("camera", camera)
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    return scene, camera, cam_obj


def render(scene, camera, cam_obj, request: dict) -> str:
    import bpy
    import numpy as np
    from mathutils import Matrix

    R = np.asarray(request["R"], float) @ np.diag([1.0, -1.0, -1.0])  # OpenCV → Blender camera axes
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, np.asarray(request["c"], float)
    cam_obj.matrix_world = Matrix(M.tolist())
    camera.lens = 18.0 / math.tan(math.radians(request["hfov_deg"]) / 2)
    scene.render.resolution_x, scene.render.resolution_y = int(request["width"]), int(request["height"])
    scene.render.filepath = request["out"]
    bpy.ops.render.render(write_still=True)
    return request["out"]


def main() -> int:
    npz_path, threads, samples = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    try:
        scene, camera, cam_obj = build(npz_path, threads, samples)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises
        print(f"@@error {type(exc).__name__}: {exc}", flush=True)
        return 1
    print("@@ready", flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            out = render(scene, camera, cam_obj, json.loads(line))
            print(f"@@ok {out}", flush=True)
        except Exception as exc:  # noqa: BLE001
            print(f"@@error {type(exc).__name__}: {exc}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
