"""The README's picture of the Blender add-on: motion filled through keyframes, rendered headless with
Blender's Workbench engine (no GPU needed).

    .venv/bin/python scripts/blender_figure.py --out docs/blender_fill.png

With the main environment it writes the add-on zip and a take of keys (poses of generated clips, each
turned to one heading and placed on a straight line walked at 1.1 m/s, the last 4.2 s after the
first: longer than one clip), starts ``dcmm serve`` on a free port, and runs itself in Blender's
Python (``.venv-blender``, ``make blender``). There it installs the add-on, imports the take, keeps
the keyframes only, runs ``anim.dcmm_fill_keys`` and renders the filled action as a stick figure
at the keys (orange) and at two frames between each two keys (blue) to a PNG.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FPS = 24.0
KEYS = [(0.0, 6, 5), (1.4, 10, 14), (2.8, 16, 22), (4.2, 19, 10)]  # (seconds, sample seed, frame of its clip at 10 fps)
SPEED = 110.0  # cm/s along the line
BETWEEN = 2  # poses drawn between two keys, evenly spaced


# ---- main environment: inputs, server, Blender --------------------------------------------------


def write_keys_bvh(path: Path) -> list[int]:
    """A 24 fps BVH whose frames at the keys' times hold the key poses (the frames between are the
    nearest key's: the Blender side keeps only the keys). Returns the keys' scene frames (from 1)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from dcmm.generate import clip_to_local, generate, local_to_motion, sample_latents
    from dcmm.io.bvh import format_bvh
    from dcmm.modelfile import load_model
    from dcmm.search.warp import _set_root, root_state

    m = load_model(None)
    spec = m.spec
    poses = []
    for t, seed, frame in KEYS:
        lrot, lpos, _ = clip_to_local(spec, generate(m.net, sample_latents(1, m.latent_dim, seed).numpy())[0])
        lrot, lpos = lrot[frame:frame + 1].copy(), lpos[frame:frame + 1].copy()
        yaw, tilt, gpos = root_state(spec, lrot, lpos)
        forward = Rotation.from_euler("Y", 0.0).apply([0.0, 0.0, 1.0])  # heading 0 faces +z
        gpos[0, [0, 2]] = (forward * SPEED * t)[[0, 2]]
        _set_root(spec, lrot, lpos, np.zeros(1), tilt, gpos)  # every key faces heading 0, on the line
        poses.append((lrot[0], lpos[0]))
    frames = [int(round(t * FPS)) for t, _, _ in KEYS]
    which = [min(range(len(frames)), key=lambda i: abs(frames[i] - f)) for f in range(frames[-1] + 1)]
    lrot = np.stack([poses[i][0] for i in which])
    lpos = np.stack([poses[i][1] for i in which])
    path.write_text(format_bvh(local_to_motion(spec, lrot, lpos, FPS, "keys")))
    return [f + 1 for f in frames]


def main_driver(out: Path) -> int:
    sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # this checkout's dcmm and the test's server helpers
    from test_blender_addon import free_port, start_server, wait_ready

    from dcmm.blender import write_addon_zip

    blender_py = Path(os.environ.get("DCMM_BLENDER_PYTHON", ROOT / ".venv-blender" / "bin" / "python"))
    work = ROOT / "build" / "blender_figure"
    work.mkdir(parents=True, exist_ok=True)
    zip_path = write_addon_zip(work / "dcmm_blender.zip")
    frames = write_keys_bvh(work / "keys.bvh")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ, XDG_CONFIG_HOME=str(work / "config"), BLENDER_USER_SCRIPTS=str(work / "scripts"),
               BLENDER_USER_CONFIG=str(work / "cfg"))
    server, _ = start_server(port, env)
    try:
        wait_ready(url, server)
        args = [str(blender_py), __file__, "--blender", str(zip_path), str(work / "keys.bvh"), url, str(out.resolve()),
                json.dumps(frames)]
        r = subprocess.run(args, env=env, cwd=work, text=True, capture_output=True, timeout=1800)
    finally:
        server.terminate()
        server.wait(30)
    print(r.stdout[-3000:], r.stderr[-3000:])
    return r.returncode


# ---- Blender's Python: fill and render ----------------------------------------------------------


def stick_figure(arm, name: str, color) -> None:
    """A mesh of the armature's evaluated pose: a cylinder per bone, a ball per joint."""
    import bmesh
    import bpy
    from mathutils import Matrix, Vector

    bm = bmesh.new()
    world = arm.matrix_world
    for pb in arm.pose.bones:
        head, tail = world @ pb.head, world @ pb.tail
        bmesh.ops.create_uvsphere(bm, u_segments=12, v_segments=8, radius=0.03, matrix=Matrix.Translation(head))
        if pb.parent is None or (tail - head).length < 0.02:
            continue
        axis = (tail - head).normalized()
        turn = Vector((0.0, 0.0, 1.0)).rotation_difference(axis).to_matrix().to_4x4()
        where = Matrix.Translation((head + tail) / 2) @ turn
        bmesh.ops.create_cone(bm, cap_ends=True, segments=12, radius1=0.02, radius2=0.02,
                              depth=(tail - head).length, matrix=where)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    obj.color = color
    bpy.context.scene.collection.objects.link(obj)


def main_blender(zip_path: str, bvh: str, url: str, out: str, frames: list[int]) -> None:
    import bpy  # first: it makes Blender's own modules importable
    import addon_utils
    from mathutils import Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=zip_path, overwrite=True)
    bpy.ops.preferences.addon_enable(module="dcmm_blender")
    addon_utils.enable("io_anim_bvh", default_set=True)
    bpy.context.preferences.addons["dcmm_blender"].preferences.server_url = url
    bpy.ops.import_anim.bvh(filepath=bvh, global_scale=0.01, update_scene_fps=True, update_scene_duration=True)
    arm, scene = bpy.context.active_object, bpy.context.scene
    for fc in arm.animation_data.action.fcurves:  # keep the keys only
        for k in [k for k in fc.keyframe_points if int(round(k.co[0])) not in frames][::-1]:
            fc.keyframe_points.remove(k)
    scene.frame_start, scene.frame_end = frames[0], frames[-1]
    scene.dcmm.method, scene.dcmm.seed = "precise", 0
    assert bpy.ops.anim.dcmm_fill_keys() == {"FINISHED"}
    drawn = sorted({round(a + (b - a) * i / (BETWEEN + 1)) for a, b in zip(frames, frames[1:])
                    for i in range(BETWEEN + 1)} | set(frames))
    roots = []
    for f in drawn:
        scene.frame_set(f)
        key = f in frames
        stick_figure(arm, f"pose {f}", (0.95, 0.45, 0.1, 1.0) if key else (0.35, 0.5, 0.75, 1.0))
        roots.append(arm.matrix_world @ arm.pose.bones["Hips"].head)
    arm.hide_render = True
    lo = Vector((min(r.x for r in roots), min(r.y for r in roots), 0.0))
    hi = Vector((max(r.x for r in roots), max(r.y for r in roots), 0.0))
    mid = (lo + hi) / 2
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(mid.x, mid.y, 0.0))
    floor = bpy.context.active_object
    floor.scale = (max(hi.x - lo.x, hi.y - lo.y) + 4.0, max(hi.x - lo.x, hi.y - lo.y) + 4.0, 1.0)
    floor.color = (1.0, 1.0, 1.0, 1.0)
    path = (hi - lo).normalized() if (hi - lo).length > 1e-6 else Vector((1.0, 0.0, 0.0))
    side = Vector((-path.y, path.x, 0.0))  # look at the line from its side, a little from above
    bpy.ops.object.camera_add(location=mid + side * 9.0 + Vector((0.0, 0.0, 3.2)))
    cam = bpy.context.active_object
    cam.rotation_euler = (mid + Vector((0.0, 0.0, 0.8)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam.data.type, cam.data.ortho_scale = "ORTHO", (hi - lo).length + 2.0
    scene.camera = cam
    scene.world = bpy.data.worlds.new("background")
    scene.world.color = (0.97, 0.97, 0.96)
    scene.render.engine = "BLENDER_WORKBENCH"
    shading = scene.display.shading
    shading.light, shading.color_type, shading.show_shadows, shading.show_cavity = "STUDIO", "OBJECT", True, True
    scene.render.resolution_x, scene.render.resolution_y = 1000, 340
    scene.render.image_settings.color_mode, scene.render.image_settings.compression = "RGB", 100
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    print("DCMM figure:", out, "poses", drawn)


if __name__ == "__main__":
    if "--blender" in sys.argv:
        i = sys.argv.index("--blender")
        zip_path, bvh, url, out, frames = sys.argv[i + 1:i + 6]
        main_blender(zip_path, bvh, url, out, json.loads(frames))
    else:
        import argparse

        ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
        ap.add_argument("--out", type=Path, default=ROOT / "docs" / "blender_fill.png", help="PNG to write")
        sys.exit(main_driver(ap.parse_args().out))
