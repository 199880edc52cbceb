"""A stage for still renders (demo, heatmap pictures): floor, a camera on the body, Workbench studio look."""
from __future__ import annotations

import math
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector


def add_floor(scene: bpy.types.Scene, points: np.ndarray, rgba=(0.33, 0.34, 0.36, 1.0), margin: float = 5.0,
              below: float = 0.05) -> bpy.types.Object:
    """A square floor under ``points`` (M, 3), coloured by a colour attribute (shows in any colour mode)."""
    z = float(points[:, 2].min()) - below
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    c = (lo + hi) / 2
    s = float(max(hi - lo)) + margin
    mesh = bpy.data.meshes.new("Floor")
    mesh.from_pydata([(c[0] - s, c[1] - s, z), (c[0] + s, c[1] - s, z), (c[0] + s, c[1] + s, z),
                      (c[0] - s, c[1] + s, z)], [], [(0, 1, 2, 3)])
    attr = mesh.color_attributes.new("floor", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", np.tile(np.asarray(rgba, dtype=np.float32), 4))
    floor = bpy.data.objects.new("Floor", mesh)
    floor.color = rgba
    scene.collection.objects.link(floor)
    return floor


def facing(joints: np.ndarray) -> Vector:
    """Ground-plane direction an SMPL body (rows 0..21 of ``joints``) faces; -Y (SMPL rest) as a fallback."""
    if joints.shape[0] >= 3:
        f = np.cross(joints[1] - joints[2], [0.0, 0.0, 1.0])
        f[2] = 0.0
        if np.linalg.norm(f) > 1e-6:
            f /= np.linalg.norm(f)
            return Vector((float(f[0]), float(f[1]), 0.0))
    return Vector((0.0, -1.0, 0.0))


def add_camera(scene: bpy.types.Scene, points: np.ndarray, floor_z: float, forward: Vector,
               yaw_deg: float = 25.0, lens: float = 50.0) -> bpy.types.Object:
    """A camera in front of the body (three-quarter view, slightly above) framing ``points`` (M, 3)."""
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    top = float(points[:, 2].max()) + 0.2
    target = Vector((float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), (top + floor_z) / 2))
    data = bpy.data.cameras.new("Camera")
    data.lens = lens
    cam = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(cam)
    aspect = scene.render.resolution_y / scene.render.resolution_x
    vfov = 2 * math.atan(data.sensor_width * aspect / 2 / lens)
    hfov = 2 * math.atan(data.sensor_width / 2 / lens)
    width = float(max(hi - lo)) + 0.8
    dist = max((top - floor_z) * 0.65 / math.tan(vfov / 2), width * 0.6 / math.tan(hfov / 2)) + 0.5
    yaw = math.radians(yaw_deg)
    side = Vector((-forward.y, forward.x, 0.0))
    view = (forward * math.cos(yaw) + side * math.sin(yaw)).normalized()
    cam.location = target + view * dist + Vector((0, 0, 0.15 * dist))
    cam.rotation_euler = (target - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    return cam


def studio_look(scene: bpy.types.Scene, color_type: str = "OBJECT", world=(0.05, 0.055, 0.07)) -> None:
    """Workbench, studio light, shadows and cavity; Standard view transform so colours come out as given."""
    scene.render.engine = "BLENDER_WORKBENCH"
    sh = scene.display.shading
    sh.light = "STUDIO"
    sh.color_type = color_type
    sh.show_shadows = True
    sh.show_cavity = True
    sh.cavity_type = "WORLD"
    scene.display.shadow_focus = 0.2
    scene.display.light_direction = (0.35, -0.45, 0.82)
    w = bpy.data.worlds.new("World")
    w.color = world
    scene.world = w
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"


def render_png(scene: bpy.types.Scene, path: str | Path, width: int = 1280, height: int = 720) -> Path:
    """Render the current frame to a PNG."""
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.compression = 90
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return Path(path)
