"""Run inside Blender's Python (bpy 4.5 from PyPI, .venv-blender) by tests/test_blender_addon.py:
install the add-on zip, import a BVH of the model's skeleton, keep three keyframes, run
anim.dcmm_fill_keys against a live server and write what was measured as JSON.

argv: ADDON_ZIP BVH SERVER_URL OUT_JSON
"""
import json
import math
import sys

import bpy  # noqa: I001 (bpy first: it makes Blender's modules importable)
import addon_utils

ZIP, BVH, URL, OUT = sys.argv[-4:]
KEEP = [6, 32, 58]  # scene frames (the import starts at 1): 31 and 57 frames at 24 fps lie between 10 fps frames
SHIFT_X = 0.75  # armature units (metres at scale 0.01) the kept keys' root is moved by: placement follows it


def fail_of(call) -> str:
    """The one-line report of an operator call that must fail."""
    try:
        call()
    except RuntimeError as e:
        return str(e).strip()
    return "(no error)"


def setup():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=ZIP, overwrite=True)
    bpy.ops.preferences.addon_enable(module="dcmm_blender")
    addon_utils.enable("io_anim_bvh", default_set=True)
    prefs = bpy.context.preferences.addons["dcmm_blender"].preferences
    prefs.server_url, prefs.token = URL, ""  # empty: the add-on reads the server's token file
    bpy.ops.import_anim.bvh(filepath=BVH, global_scale=0.01, update_scene_fps=True, update_scene_duration=True)
    arm = bpy.context.active_object
    scene = bpy.context.scene
    for fc in arm.animation_data.action.fcurves:  # keep three keyframes, move the root's x
        kept = [(k.co[0], k.co[1]) for k in fc.keyframe_points if int(round(k.co[0])) in KEEP]
        fc.keyframe_points.clear()
        for f, v in kept:
            shift = SHIFT_X if fc.data_path == 'pose.bones["Hips"].location' and fc.array_index == 0 else 0.0
            fc.keyframe_points.insert(f, v + shift)
    scene.frame_start, scene.frame_end = 1, 70
    return arm, scene


def pose_at(arm, scene, frame, posing, skel, scale, axes):
    scene.frame_set(frame)
    rot, root = posing.read_pose(arm, skel["joint_names"], skel["parents"], skel["root"], scale, axes)
    world = arm.matrix_world @ arm.pose.bones[skel["root"]].head
    return rot, root, list(world)


def angle_deg(a, b) -> float:
    """Angle between quaternions [x, y, z, w] as 2 atan2(|v|, |w|) of a^-1 b (acos of a dot product
    near 1 turns float32 rounding into hundredths of a degree)."""
    ax, ay, az, aw = -a[0], -a[1], -a[2], a[3]  # conjugate of a
    bx, by, bz, bw = b
    w = aw * bw - ax * bx - ay * by - az * bz
    v = (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
         aw * bz + ax * by - ay * bx + az * bw)
    return math.degrees(2 * math.atan2(math.sqrt(sum(c * c for c in v)), abs(w)))


def main():
    arm, scene = setup()
    from dcmm_blender import client, posing  # installed from the zip by setup()

    api = client.Client(URL, client.find_token(URL))
    skel = api.call("GET", "/api/skeleton")
    scale = posing.import_scale(arm, skel["joint_names"], skel["parents"], skel["offsets"])
    axes = posing.import_axes(arm, skel["joint_names"], skel["parents"], skel["offsets"])
    keys = [pose_at(arm, scene, f, posing, skel, scale, axes) for f in KEEP]
    # The keys as read are the source BVH's own local rotations (Blender's import and our reading agree).
    names, _, offsets, channels, _, rows = posing.parse_bvh(open(BVH).read())
    source = []
    for f, (rot, _, _) in zip(KEEP, keys):
        lr, _ = posing.local_pose(offsets, channels, rows[f - 1])
        source.append(max(angle_deg(rot[n], [q.x, q.y, q.z, q.w]) for n, q in zip(names, lr)))
    old = arm.animation_data.action
    out = {"source_rotation_deg": source, "scale": scale, "fps": scene.render.fps / scene.render.fps_base, "keys": KEEP}

    # Errors first (each one line): they leave the scene as it is.
    prefs = bpy.context.preferences.addons["dcmm_blender"].preferences
    prefs.token = "wrong"
    out["error_token"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    prefs.server_url = "http://127.0.0.1:9"  # nothing listens there (the token is kept: no token file)
    out["error_no_server"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    prefs.token, prefs.server_url = "", URL
    scene.frame_start, scene.frame_end = 60, 70
    out["error_no_keys"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    scene.frame_start, scene.frame_end = 1, 120
    fc = old.fcurves[0]
    fc.keyframe_points.insert(110, fc.evaluate(58))
    out["error_span"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    fc.keyframe_points.remove(fc.keyframe_points[-1])
    scene.frame_start, scene.frame_end = 1, 70
    arm.pose.bones["Hand_L"].name = "LeftHand"
    out["error_bones"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    arm.pose.bones["LeftHand"].name = "Hand_L"
    arm.select_set(False)
    bpy.context.view_layer.objects.active = None
    out["error_no_armature"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    bpy.context.view_layer.objects.active = arm
    arm.select_set(True)

    scene.dcmm.method, scene.dcmm.max_iter, scene.dcmm.seed = "fast", 30, 1
    result = bpy.ops.anim.dcmm_fill_keys()
    new = arm.animation_data.action
    out.update(result=sorted(result), old_action=old.name, new_action=new.name,
               old_kept=old.name in bpy.data.actions, frame_range=list(new.frame_range),
               server_warp=json.loads(new["dcmm_warp"]))
    key_errors = []
    for f, (rot, root, world) in zip(KEEP, keys):
        rot2, root2, world2 = pose_at(arm, scene, f, posing, skel, scale, axes)
        key_errors.append({"frame": f, "max_rotation_deg": max(angle_deg(rot[n], rot2[n]) for n in rot),
                           "root_cm": max(abs(a - b) for a, b in zip(root, root2)),
                           "root_world": max(abs(a - b) for a, b in zip(world, world2))})
    out["key_errors"] = key_errors
    heads = []
    for f in range(int(new.frame_range[0]), int(new.frame_range[1]) + 1):
        scene.frame_set(f)
        heads.append(list(arm.pose.bones[skel["root"]].head / scale))
    out["root_steps_cm"] = [math.dist(a, b) for a, b in zip(heads, heads[1:])]
    out["keyed_frames"] = sorted({int(k.co[0]) for fc in new.fcurves for k in fc.keyframe_points})
    with open(OUT, "w") as fh:
        json.dump(out, fh, indent=1)


main()
