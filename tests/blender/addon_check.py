"""Run inside Blender's Python (bpy 4.5 from PyPI, .venv-blender) by tests/test_blender_addon.py:
install the add-on zip, import a BVH of the model's skeleton, keep three keyframes, run each
operator against a live server (anim.dcmm_fill_keys through the three keys and through four keys
over more than one clip, anim.dcmm_sample, anim.dcmm_transition between two imported takes) and
its failures, and write what was measured as JSON.

argv: ADDON_ZIP BVH BVH_A BVH_B SERVER_URL OUT_JSON
"""
import json
import math
import sys

import bpy  # noqa: I001 (bpy first: it makes Blender's modules importable)
import addon_utils

ZIP, BVH, BVH_A, BVH_B, URL, OUT = sys.argv[-6:]
# (source frame of the take, scene frame of the key, armature units the root moves along x): 31 and
# 57 frames after the first key at 24 fps lie between 10 fps frames; the fourth key, 5.2 s after the
# first, makes the span longer than one 2.9 s clip (two segments).
KEYS = [(6, 6, 0.75), (32, 32, 0.75), (58, 58, 0.75), (20, 130, 2.4)]
SHORT, LONG = (1, 70), (1, 140)  # scene ranges: the first three keys, all four


def fail_of(call) -> str:
    """The one-line report of an operator call that must fail."""
    try:
        call()
    except RuntimeError as e:
        return str(e).strip()
    return "(no error)"


def import_bvh(path):
    bpy.ops.object.select_all(action="DESELECT")
    bpy.ops.import_anim.bvh(filepath=path, global_scale=0.01, update_scene_fps=True, update_scene_duration=True)
    return bpy.context.active_object


def setup():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=ZIP, overwrite=True)
    bpy.ops.preferences.addon_enable(module="dcmm_blender")
    addon_utils.enable("io_anim_bvh", default_set=True)
    prefs = bpy.context.preferences.addons["dcmm_blender"].preferences
    prefs.server_url, prefs.token = URL, ""  # empty: the add-on reads the server's token file
    takes = []
    for path in (BVH_A, BVH_B):  # two more takes: their actions, their armatures deleted
        other = import_bvh(path)
        other.animation_data.action.use_fake_user = True
        takes.append(other.animation_data.action)
        bpy.data.objects.remove(other)
    arm = import_bvh(BVH)
    scene = bpy.context.scene
    action = arm.animation_data.action
    values = {(fc.data_path, fc.array_index): [fc.evaluate(src) for src, _, _ in KEYS] for fc in action.fcurves}
    for fc in action.fcurves:  # keep the key poses only, at their scene frames
        fc.keyframe_points.clear()
        for (_, dst, _), v in zip(KEYS, values[(fc.data_path, fc.array_index)]):
            fc.keyframe_points.insert(dst, v)
    hips = arm.pose.bones["Hips"]
    for _, dst, shift in KEYS:  # move the root along the armature's x (the ground), keyed again
        scene.frame_set(dst)
        m = hips.matrix.copy()
        m.translation.x += shift
        hips.matrix = m
        hips.keyframe_insert("location", frame=dst)
    scene.frame_start, scene.frame_end = SHORT
    return arm, scene, takes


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


class Reader:
    def __init__(self, arm, scene, posing, skel, scale, axes):
        self.arm, self.scene, self.posing, self.skel, self.scale, self.axes = arm, scene, posing, skel, scale, axes
        below = {skel["root"]}
        for n, p in zip(skel["joint_names"], skel["parents"]):
            if p >= 0 and skel["joint_names"][p] in below:
                below.add(n)
        self.below = sorted(below - {skel["root"]})  # joints under the root: their rotations are the pose's own

    def pose(self, frame, action=None):
        from dcmm_blender.operators import use_action

        keep = None if action is None else use_action(self.arm, action)  # as the add-on takes another's action
        try:
            return pose_at(self.arm, self.scene, frame, self.posing, self.skel, self.scale, self.axes)
        finally:
            if keep is not None:
                use_action(self.arm, *keep)

    def key_errors(self, wanted, frames, action=None):
        out = []
        for f, (rot, root, world) in zip(frames, wanted):
            rot2, root2, world2 = self.pose(f, action)
            out.append({"frame": f, "max_rotation_deg": max(angle_deg(rot[n], rot2[n]) for n in rot),
                        "root_cm": max(abs(a - b) for a, b in zip(root, root2)),
                        "root_world": max(abs(a - b) for a, b in zip(world, world2))})
        return out

    def root_steps(self, action):
        """cm the root moves between consecutive frames of ``action`` (BVH units)."""
        lo, hi = (int(round(v)) for v in action.frame_range)
        heads = []
        for f in range(lo, hi + 1):
            self.scene.frame_set(f)
            heads.append(list(self.arm.pose.bones[self.skel["root"]].head / self.scale))
        return [math.dist(a, b) for a, b in zip(heads, heads[1:])]


def keyed_frames(action):
    return sorted({int(k.co[0]) for fc in action.fcurves for k in fc.keyframe_points})


def main():
    arm, scene, (take_a, take_b) = setup()
    from dcmm_blender import client, posing  # installed from the zip by setup()
    from dcmm_blender.operators import use_action

    api = client.Client(URL, client.find_token(URL))
    skel = api.call("GET", "/api/skeleton")
    scale = posing.import_scale(arm, skel["joint_names"], skel["parents"], skel["offsets"])
    axes = posing.import_axes(arm, skel["joint_names"], skel["parents"], skel["offsets"])
    rd = Reader(arm, scene, posing, skel, scale, axes)
    frames = [dst for _, dst, _ in KEYS]
    keys = [rd.pose(f) for f in frames]
    # The keys as read are the source BVH's own local rotations (Blender's import and our reading agree).
    names, _, offsets, channels, _, rows = posing.parse_bvh(open(BVH).read())
    source, source_roots = [], []
    for (src, _, _), (rot, _, _) in zip(KEYS, keys):
        lr, ll = posing.local_pose(offsets, channels, rows[src - 1])
        source.append(max(angle_deg(rot[n], [q.x, q.y, q.z, q.w]) for n, q in zip(names, lr)))
        source_roots.append(list(posing.forward(skel["parents"], lr, ll)[1][names.index(skel["root"])]))
    old = arm.animation_data.action
    out = {"source_rotation_deg": source, "scale": scale, "fps": scene.render.fps / scene.render.fps_base,
           "keys": frames, "root_keys": [k[1] for k in keys], "source_roots": source_roots,
           "shifts_cm": [shift / scale for _, _, shift in KEYS]}

    # Errors first (each one line): they leave the scene as it is.
    prefs = bpy.context.preferences.addons["dcmm_blender"].preferences
    prefs.token = "wrong"
    out["error_token"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    prefs.server_url = "http://127.0.0.1:9"  # nothing listens there (the token is kept: no token file)
    out["error_no_server"] = fail_of(bpy.ops.anim.dcmm_sample)
    prefs.token, prefs.server_url = "", URL
    scene.frame_start, scene.frame_end = 60, 70
    out["error_no_keys"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    scene.frame_start, scene.frame_end = 1, 24 * 60 + 10
    fc = old.fcurves[0]
    fc.keyframe_points.insert(24 * 60, fc.evaluate(58))  # a minute after the first key: the server refuses
    out["error_span"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    fc.keyframe_points.remove(fc.keyframe_points[-1])
    scene.frame_start, scene.frame_end = SHORT
    arm.pose.bones["Hand_L"].name = "LeftHand"
    out["error_bones"] = fail_of(bpy.ops.anim.dcmm_transition)
    arm.pose.bones["LeftHand"].name = "Hand_L"
    out["error_no_target"] = fail_of(bpy.ops.anim.dcmm_transition)
    arm.select_set(False)
    bpy.context.view_layer.objects.active = None
    out["error_no_armature"] = fail_of(bpy.ops.anim.dcmm_fill_keys)
    bpy.context.view_layer.objects.active = arm
    arm.select_set(True)

    # Through the three keys within one clip.
    scene.dcmm.method, scene.dcmm.max_iter, scene.dcmm.seed = "fast", 30, 1
    result = bpy.ops.anim.dcmm_fill_keys()
    new = arm.animation_data.action
    out.update(result=sorted(result), old_action=old.name, new_action=new.name,
               old_kept=old.name in bpy.data.actions, frame_range=list(new.frame_range),
               server_warp=json.loads(new["dcmm_warp"]), key_errors=rd.key_errors(keys[:3], frames[:3]),
               root_steps_cm=rd.root_steps(new), keyed_frames=keyed_frames(new))

    # Through all four: a span longer than one clip.
    use_action(arm, old)
    scene.frame_start, scene.frame_end = LONG
    result = bpy.ops.anim.dcmm_fill_keys()
    long = arm.animation_data.action
    out["long"] = {"result": sorted(result), "action": long.name, "frame_range": list(long.frame_range),
                   "key_errors": rd.key_errors(keys, frames), "root_steps_cm": rd.root_steps(long),
                   "keyed_frames": keyed_frames(long), "server_warp": json.loads(long["dcmm_warp"])}

    # A sample from the current frame, placed where the character stands there.
    scene.frame_set(40)
    start = rd.pose(40)
    scene.frame_set(40)
    result = bpy.ops.anim.dcmm_sample()
    sample = arm.animation_data.action
    first = rd.pose(40)
    out["sample"] = {"result": sorted(result), "action": sample.name, "frame_range": list(sample.frame_range),
                     "start_root": start[1], "start_rotations": start[0], "first_root": first[1],
                     "first_rotations": first[0], "root_steps_cm": rd.root_steps(sample),
                     "previous_kept": long.name in bpy.data.actions}

    # A transition from take A's end into take B (actions of two other armatures, as a user's would be).
    use_action(arm, take_a)
    scene.dcmm.target = take_b
    (a0, a1), (b0, b1) = ((int(round(v)) for v in t.frame_range) for t in (take_a, take_b))
    leave, enter = a1 - 3, b0 + 3  # at 24 fps: a[-2], b[1] on whole frames, a model frame (2.4) inside
    a_end, b_first, b_last = rd.pose(leave, take_a), rd.pose(enter, take_b), rd.pose(b1, take_b)
    source = {}  # the takes' own rotations at those frames: the poses are read from the takes' motion
    for name, path, frame, pose in (("a_end", BVH_A, leave, a_end), ("b_first", BVH_B, enter, b_first),
                                    ("b_last", BVH_B, b1, b_last)):
        names, _, offsets, channels, _, rows = posing.parse_bvh(open(path).read())
        lr, _ = posing.local_pose(offsets, channels, rows[frame - 1])
        source[name] = max(angle_deg(pose[0][n], [q.x, q.y, q.z, q.w]) for n, q in zip(names, lr))
    result = bpy.ops.anim.dcmm_transition()
    tr = arm.animation_data.action
    lo, hi = (int(round(v)) for v in tr.frame_range)
    seam_b = hi - (b1 - enter)  # the frame that stands at B's frame `enter`
    at_a, at_b, at_end = rd.pose(leave), rd.pose(seam_b), rd.pose(hi)
    out["transition"] = {
        "result": sorted(result), "action": tr.name, "frame_range": [lo, hi], "a_range": [a0, a1],
        "b_range": [b0, b1], "leave_enter": [leave, enter], "seam_b": seam_b, "keyed_frames": keyed_frames(tr),
        "warp": json.loads(tr["dcmm_warp"]), "placed": json.loads(tr["dcmm_transition"]),
        "a_end_rotation_deg": max(angle_deg(a_end[0][n], at_a[0][n]) for n in a_end[0]),
        "a_end_root_cm": max(abs(x - y) for x, y in zip(a_end[1], at_a[1])),
        "b_first_rotation_deg": max(angle_deg(b_first[0][n], at_b[0][n]) for n in rd.below),
        "b_last_rotation_deg": max(angle_deg(b_last[0][n], at_end[0][n]) for n in rd.below),
        "b_moved_root_cm": [b_first[1], at_b[1], b_last[1], at_end[1]],
        "root_steps_cm": rd.root_steps(tr), "takes_kept": take_a.name in bpy.data.actions,
        "source_rotation_deg": source, "b_motion_deg": max(angle_deg(b_first[0][n], b_last[0][n]) for n in rd.below)}
    with open(OUT, "w") as fh:
        json.dump(out, fh, indent=1)


main()
