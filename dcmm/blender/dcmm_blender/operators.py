"""The add-on's operators. Each is blocking (it runs headless too) and reports progress; every
failure is one line in Blender's report area."""
from __future__ import annotations

import json
import time

import bpy
from mathutils import Vector

from . import client, posing


class DCMMUserError(Exception):
    """Something in the scene stops the operator (no armature, bones, keyframes): one line."""


def settings(context) -> tuple[str, str]:
    """(server URL, token) from the add-on preferences (token file where the token is empty)."""
    addon = context.preferences.addons.get(__package__)
    prefs = addon.preferences if addon is not None else None
    url = (prefs.server_url if prefs else "") or client.DEFAULT_URL
    return url, client.find_token(url, prefs.token if prefs else "")


def active_armature(context):
    obj = context.active_object
    if obj is None or obj.type != "ARMATURE":
        what = f"'{obj.name}' is a {obj.type.lower()}" if obj is not None else "nothing is selected"
        raise DCMMUserError(f"select an armature first ({what}): import a BVH of the model's skeleton")
    return obj


def check_bones(arm, names: list[str]) -> None:
    missing = [n for n in names if n not in arm.pose.bones]
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise DCMMUserError(f"the bones of '{arm.name}' do not match the model's skeleton: missing "
                            f"{', '.join(missing[:5])}{more} (import a BVH of the model's skeleton)")


def key_frames(arm, scene) -> list[float]:
    """Frames of the armature's action that carry a keyframe, within the scene's frame range."""
    action = arm.animation_data.action if arm.animation_data else None
    if action is None:
        raise DCMMUserError(f"'{arm.name}' has no action: keyframe some poses first")
    lo, hi = scene.frame_start, scene.frame_end
    frames = sorted({round(k.co[0], 3) for fc in action.fcurves for k in fc.keyframe_points if lo <= k.co[0] <= hi})
    if not frames:
        raise DCMMUserError(f"no keyframes of '{action.name}' between frames {lo} and {hi} (the scene's range)")
    return frames


def set_frame(scene, frame: float) -> None:
    whole = int(frame // 1)
    scene.frame_set(whole, subframe=frame - whole)


def write_action(arm, name: str, skel: dict, bvh: str, start: float, count: int, scale: float, axes):
    """A new action keyed on every frame ``start .. start + count - 1`` from the first ``count``
    frames of a BVH of the model's skeleton (the old action stays, with a fake user)."""
    names, parents, offsets, channels, _, rows = posing.parse_bvh(bvh)
    if names != skel["joint_names"]:
        raise client.ServerError("the server's BVH has another skeleton than /api/skeleton")
    old = arm.animation_data.action
    old.use_fake_user = True
    action = bpy.data.actions.new(name)
    arm.animation_data.action = action
    moved = {n for n, ch in zip(names, channels) if any(c.endswith("position") for c in ch)}
    prev = {}
    for i, row in enumerate(rows[:count]):
        grot, gpos = posing.forward(parents, *posing.local_pose(offsets, channels, row))
        basis = posing.basis_matrices(arm, names, parents, grot, gpos, scale, axes)
        for n in names:
            pb, loc, rot, _ = arm.pose.bones[n], *basis[n].decompose()
            path = _set_rotation(pb, rot, prev.get(n))
            prev[n] = pb.rotation_euler.copy() if pb.rotation_mode not in ("QUATERNION", "AXIS_ANGLE") else None
            pb.keyframe_insert(path, frame=start + i, group=n)
            if n in moved:
                pb.location = loc
                pb.keyframe_insert("location", frame=start + i, group=n)
    return action


def _set_rotation(pb, q, prev_euler) -> str:
    if pb.rotation_mode == "QUATERNION":
        pb.rotation_quaternion = q
        return "rotation_quaternion"
    if pb.rotation_mode == "AXIS_ANGLE":
        axis, angle = q.to_axis_angle()
        pb.rotation_axis_angle = (angle, *axis)
        return "rotation_axis_angle"
    pb.rotation_euler = q.to_euler(pb.rotation_mode, prev_euler) if prev_euler else q.to_euler(pb.rotation_mode)
    return "rotation_euler"


class ANIM_OT_dcmm_fill_keys(bpy.types.Operator):
    """Generate motion through the armature's keyframes (in the scene's range) with the DCMM server:
    a new action keyed on every frame, meeting each key exactly"""

    bl_idname = "anim.dcmm_fill_keys"
    bl_label = "Generate through keyframes"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        try:
            self.fill(context)
        except (DCMMUserError, client.ServerError, posing.BVHFormatError) as e:
            self.report({"ERROR"}, f"DCMM: {e}")
            return {"CANCELLED"}
        return {"FINISHED"}

    def fill(self, context):
        scene, t0 = context.scene, time.monotonic()
        arm = active_armature(context)
        url, token = settings(context)
        api = client.Client(url, token)
        skel = api.call("GET", "/api/skeleton")
        names, parents = skel["joint_names"], skel["parents"]
        check_bones(arm, names)
        frames = key_frames(arm, scene)
        fps = scene.render.fps / scene.render.fps_base
        span = (frames[-1] - frames[0]) / fps
        if span > skel["clip_seconds"] + 1e-6:
            raise DCMMUserError(f"the keys span {span:.2f} s (frames {frames[0]:g}-{frames[-1]:g}); one generated "
                                f"clip lasts {skel['clip_seconds']:.2f} s and longer spans are not yet supported: "
                                "key a shorter range")
        scale = posing.import_scale(arm, names, parents, skel["offsets"])
        axes = posing.import_axes(arm, names, parents, skel["offsets"])
        keys, here = [], scene.frame_current
        for f in frames:
            set_frame(scene, f)
            rotations, root = posing.read_pose(arm, names, parents, skel["root"], scale, axes)
            keys.append({"time": (f - frames[0]) / fps, "rotations": rotations, "root_location": root,
                         "label": f"frame {f:g}"})
        scene.frame_set(here)
        s = scene.dcmm
        body = {"keys": keys, "rotation": "quaternion", "out_fps": fps, "method": s.method, "max_iter": s.max_iter,
                "seed": s.seed, "cleanup": s.cleanup}
        self.report({"INFO"}, f"DCMM: searching through {len(keys)} keys at {url}")
        wm = context.window_manager
        wm.progress_begin(0, 100)

        def progress(job):
            done = min(100, int(100 * job["iteration"] / max(1, job["max_iter"])))
            wm.progress_update(done)
            print(f"DCMM: {job['status']} iteration {job['iteration']}/{job['max_iter']} "
                  f"error {job['best_error']} ({client.elapsed(t0)})")

        try:
            result, bvh = api.run_job("/api/keypose/poses", body, progress)
        finally:
            wm.progress_end()
        count = int(round((frames[-1] - frames[0]))) + 1
        old = arm.animation_data.action.name
        action = write_action(arm, f"{old}.dcmm", skel, bvh, frames[0], count, scale, axes)
        warp = result["meta"]["warp"]
        action["dcmm_warp"] = json.dumps(warp)  # the server's keys-met figures, kept with the action
        before = max(k["error_before_deg"] or 0.0 for k in warp["keys"])
        after = max(k["max_error_after_deg"] or 0.0 for k in warp["keys"])
        self.report({"INFO"}, f"DCMM: action '{action.name}' ({count} frames from {frames[0]:g}) through "
                              f"{len(keys)} keys in {client.elapsed(t0)}, keys met to {after:.4f} deg (the search "
                              f"alone: {before:.1f} deg mean); '{old}' kept")
