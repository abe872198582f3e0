"""The add-on's operators. Each is blocking (it runs headless too) and reports progress; every
failure is one line in Blender's report area.

- ``anim.dcmm_fill_keys``: motion through the armature's keyframes in the scene's range
  (``POST /api/keypose/poses``; spans longer than one clip are searched in segments by the server);
- ``anim.dcmm_sample``: a random clip from the seed, starting where the character stands now
  (``POST /api/sample/placed``);
- ``anim.dcmm_transition``: the active action, a searched transition from its last frames into the
  action chosen in the panel, and that action moved on from the transition's end
  (``POST /api/transition/poses``).

Each writes a new action keyed on every frame at the scene's rate; the old action is kept.
"""
from __future__ import annotations

import json
import math
import time

import bpy
from mathutils import Matrix, Quaternion, Vector

from . import client, posing

TRANSITION_TIMEOUT_S = 600.0  # one synchronous search on the server (about 15 s on one CPU core with "fast")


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


def current_action(arm):
    return arm.animation_data.action if arm.animation_data else None


def use_action(arm, action, slot=None) -> tuple:
    """Let ``action`` animate the armature; returns what to restore. Blender 4.4+ binds an action to
    its users through slots: an action imported on another armature has a slot of that object only,
    so assigning it leaves no slot and animates nothing; its first slot is then taken."""
    data = arm.animation_data or arm.animation_data_create()
    keep = (data.action, getattr(data, "action_slot", None))
    data.action = action
    if hasattr(data, "action_slot") and action is not None:
        if slot is not None:
            data.action_slot = slot
        elif data.action_slot is None and len(action.slots):
            data.action_slot = action.slots[0]
    return keep


def key_frames(arm, scene) -> list[float]:
    """Frames of the armature's action that carry a keyframe, within the scene's frame range."""
    action = current_action(arm)
    if action is None:
        raise DCMMUserError(f"'{arm.name}' has no action: keyframe some poses first")
    lo, hi = scene.frame_start, scene.frame_end
    frames = sorted({round(k.co[0], 3) for fc in action.fcurves for k in fc.keyframe_points if lo <= k.co[0] <= hi})
    if not frames:
        raise DCMMUserError(f"no keyframes of '{action.name}' between frames {lo} and {hi} (the scene's range)")
    return frames


def action_range(action) -> tuple[int, int]:
    """First and last whole frame of an action's keys."""
    lo, hi = action.frame_range
    return int(math.floor(lo + 1e-6)), int(math.ceil(hi - 1e-6))


def set_frame(scene, frame: float) -> None:
    whole = int(frame // 1)
    scene.frame_set(whole, subframe=frame - whole)


def scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


class Rig:
    """The active armature against the server's skeleton: bones checked, the BVH import's scale and
    axes measured; reads poses for the server and writes its motion back as a new action."""

    def __init__(self, context):
        self.arm = active_armature(context)
        url, token = settings(context)
        self.url, self.api = url, client.Client(url, token)
        self.skel = self.api.call("GET", "/api/skeleton")
        self.names, self.parents = self.skel["joint_names"], self.skel["parents"]
        check_bones(self.arm, self.names)
        self.scale = posing.import_scale(self.arm, self.names, self.parents, self.skel["offsets"])
        self.axes = posing.import_axes(self.arm, self.names, self.parents, self.skel["offsets"])

    def pose(self, scene, frame: float) -> dict:
        """The evaluated pose at ``frame`` as the server takes it (BVH local quaternions, root in cm)."""
        set_frame(scene, frame)
        rotations, root = posing.read_pose(self.arm, self.names, self.parents, self.skel["root"], self.scale, self.axes)
        return {"rotations": rotations, "root_location": root}

    def bvh_bases(self, bvh: str, first: int = 0) -> list[dict]:
        """Every bone's basis matrix for each frame from ``first`` of a BVH of the model's skeleton."""
        names, parents, offsets, channels, _, rows = posing.parse_bvh(bvh)
        if names != self.names:
            raise client.ServerError("the server's BVH has another skeleton than /api/skeleton")
        out = []
        for row in rows[first:]:
            grot, gpos = posing.forward(parents, *posing.local_pose(offsets, channels, row))
            out.append(posing.basis_matrices(self.arm, names, parents, grot, gpos, self.scale, self.axes))
        return out

    def evaluated_bases(self, scene, action, frames, move: Matrix | None = None) -> list[dict]:
        """Every bone's basis matrix at ``frames`` of ``action`` as Blender evaluates it; ``move`` (an
        armature-space rigid transform) moves the whole pose, applied to the bones without a parent."""
        keep = use_action(self.arm, action)
        out = []
        try:
            for f in frames:
                set_frame(scene, f)
                bases = {n: self.arm.pose.bones[n].matrix_basis.copy() for n in self.names}
                if move is not None:
                    for n in self.names:
                        bone = self.arm.data.bones[n]
                        if bone.parent is None:  # pose = rest @ basis, moved: rest^-1 move rest basis
                            bases[n] = bone.matrix_local.inverted() @ move @ bone.matrix_local @ bases[n]
                out.append(bases)
        finally:
            use_action(self.arm, *keep)
        return out

    def ground_move(self, turn_deg: float, shift_cm) -> Matrix:
        """The armature-space rigid transform of the BVH-space move p -> R_y(turn) p + shift."""
        c = self.axes.to_4x4()
        turn = Quaternion(Vector((0.0, 1.0, 0.0)), math.radians(turn_deg)).to_matrix().to_4x4()
        return c.transposed() @ Matrix.Translation(Vector(shift_cm) * self.scale) @ turn @ c

    def write(self, name: str, bases: list[dict], start: float):
        """A new action keyed on every frame ``start, start + 1, ...`` from per-frame bone bases (the
        old action stays, with a fake user)."""
        arm = self.arm
        if arm.animation_data is None:
            arm.animation_data_create()
        old = arm.animation_data.action
        if old is not None:
            old.use_fake_user = True
        action = bpy.data.actions.new(name)
        arm.animation_data.action = action
        prev = {}
        for i, basis in enumerate(bases):
            for n in self.names:
                pb, (loc, rot, _) = arm.pose.bones[n], basis[n].decompose()
                path = _set_rotation(pb, rot, prev.get(n))
                prev[n] = pb.rotation_euler.copy() if pb.rotation_mode not in ("QUATERNION", "AXIS_ANGLE") else None
                pb.keyframe_insert(path, frame=start + i, group=n)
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


def warp_summary(warp: dict) -> str:
    after = max(k["max_error_after_deg"] or 0.0 for k in warp["keys"])
    return f"met to {after:.4f} deg"


class _DCMMOperator(bpy.types.Operator):
    """Shared: run ``self.run(context)``, each failure one line in the report area."""

    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        try:
            self.run(context)
        except (DCMMUserError, client.ServerError, posing.BVHFormatError) as e:
            self.report({"ERROR"}, f"DCMM: {e}")
            return {"CANCELLED"}
        return {"FINISHED"}


class ANIM_OT_dcmm_fill_keys(_DCMMOperator):
    """Generate motion through the armature's keyframes (in the scene's range) with the DCMM server:
    a new action keyed on every frame, meeting each key exactly"""

    bl_idname = "anim.dcmm_fill_keys"
    bl_label = "Generate through keyframes"

    def run(self, context):
        scene, t0 = context.scene, time.monotonic()
        rig = Rig(context)
        frames = key_frames(rig.arm, scene)
        fps = scene_fps(scene)
        here = scene.frame_current
        keys = [{"time": (f - frames[0]) / fps, "label": f"frame {f:g}"} | rig.pose(scene, f) for f in frames]
        scene.frame_set(here)
        s = scene.dcmm
        body = {"keys": keys, "rotation": "quaternion", "out_fps": fps, "method": s.method, "max_iter": s.max_iter,
                "seed": s.seed, "cleanup": s.cleanup}
        self.report({"INFO"}, f"DCMM: searching through {len(keys)} keys at {rig.url}")
        wm = context.window_manager
        wm.progress_begin(0, 100)

        def progress(job):
            done = min(100, int(100 * job["iteration"] / max(1, job["max_iter"])))
            wm.progress_update(done)
            print(f"DCMM: {job['status']} iteration {job['iteration']}/{job['max_iter']} "
                  f"error {job['best_error']} ({client.elapsed(t0)})")

        try:
            result, bvh = rig.api.run_job("/api/keypose/poses", body, progress)
        finally:
            wm.progress_end()
        count = int(round(frames[-1] - frames[0])) + 1
        old = current_action(rig.arm).name
        action = rig.write(f"{old}.dcmm", rig.bvh_bases(bvh)[:count], frames[0])
        warp = result["meta"]["warp"]
        action["dcmm_warp"] = json.dumps(warp)  # the server's keys-met figures, kept with the action
        before = max(k["error_before_deg"] or 0.0 for k in warp["keys"])
        self.report({"INFO"}, f"DCMM: action '{action.name}' ({count} frames from {frames[0]:g}) through "
                              f"{len(keys)} keys in {client.elapsed(t0)}, keys {warp_summary(warp)} (the search "
                              f"alone: {before:.1f} deg mean); '{old}' kept")


class ANIM_OT_dcmm_sample(_DCMMOperator):
    """A random clip from the DCMM server (the panel's seed) as a new action from the current frame,
    starting where the character stands and faces now"""

    bl_idname = "anim.dcmm_sample"
    bl_label = "Sample a clip"

    def run(self, context):
        scene, t0 = context.scene, time.monotonic()
        rig = Rig(context)
        s, here = scene.dcmm, scene.frame_current
        start = rig.pose(scene, here)  # where the character stands now (its rest pose without an action)
        scene.frame_set(here)
        body = {"seed": s.seed, "start": start, "out_fps": scene_fps(scene), "cleanup": s.cleanup}
        ans = rig.api.call("POST", "/api/sample/placed", body)
        action = rig.write(f"dcmm_sample_{s.seed}", rig.bvh_bases(ans["bvh"]), here)
        self.report({"INFO"}, f"DCMM: action '{action.name}' ({ans['frames']} frames from {here}), sample of seed "
                              f"{s.seed}, in {client.elapsed(t0)}")


class ANIM_OT_dcmm_transition(_DCMMOperator):
    """The active action, then a searched transition from its last frames into the action chosen in
    the panel, then that action moved on from there: a new action keyed on every frame"""

    bl_idname = "anim.dcmm_transition"
    bl_label = "Transition into"

    def run(self, context):
        scene, t0 = context.scene, time.monotonic()
        rig = Rig(context)
        a, b = current_action(rig.arm), scene.dcmm.target
        if a is None:
            raise DCMMUserError(f"'{rig.arm.name}' has no action: the transition starts from its active action")
        if b is None:
            raise DCMMUserError("choose the action to go into in the DCMM panel (Into)")
        fps, model_fps = scene_fps(scene), rig.skel["fps"]
        step, n = fps / model_fps, int(round(rig.skel["clip_seconds"] * model_fps)) + 1
        # The server's transition starts AT a[-2] and ends AT b[1] (poses at the model's rate): sample so
        # that both fall on whole frames, a[-1] and b[0] one model frame beyond them, inside the actions.
        whole = math.ceil(step - 1e-9)
        (a0, a1), (b0, b1) = action_range(a), action_range(b)
        leave, enter = a1 - whole, b0 + whole
        for act, lo, hi in ((a, a0, a1), (b, b0, b1)):
            if hi - lo < whole:
                raise DCMMUserError(f"'{act.name}' lasts {hi - lo + 1} frames: a transition needs more than {whole}")
        tail = [f for f in (leave + (i - (n - 2)) * step for i in range(n)) if f >= a0 - 1e-6]
        head = [f for f in (enter + (i - 1) * step for i in range(n)) if f <= b1 + 1e-6]
        s = scene.dcmm
        body = {"a": self.poses(rig, scene, a, tail), "b": self.poses(rig, scene, b, head), "out_fps": fps,
                "method": s.method, "seed": s.seed, "cleanup": s.cleanup}
        self.report({"INFO"}, f"DCMM: searching a transition from '{a.name}' into '{b.name}' at {rig.url}")
        ans = client.Client(rig.api.url, rig.api.token, TRANSITION_TIMEOUT_S).call("POST", "/api/transition/poses", body)
        move = rig.ground_move(ans["b_turn_deg"], ans["b_shift"])
        bases = (rig.evaluated_bases(scene, a, range(a0, leave + 1)) + rig.bvh_bases(ans["bvh"], first=1)
                 + rig.evaluated_bases(scene, b, range(enter + 1, b1 + 1), move))
        action = rig.write(f"{a.name}>{b.name}", bases, a0)
        action["dcmm_warp"] = json.dumps(ans["meta"]["warp"])
        action["dcmm_transition"] = json.dumps({"leave": leave, "enter": enter, "frames": ans["frames"],
                                                "b_turn_deg": ans["b_turn_deg"], "b_shift": ans["b_shift"]})
        self.report({"INFO"}, f"DCMM: action '{action.name}' ({len(bases)} frames from {a0}): '{a.name}' to frame "
                              f"{leave}, {ans['frames'] - 1} frames of transition, then '{b.name}' from frame "
                              f"{enter + 1} turned {ans['b_turn_deg']:.0f} deg; ends "
                              f"{warp_summary(ans['meta']['warp'])}, in {client.elapsed(t0)}")

    @staticmethod
    def poses(rig, scene, action, frames) -> list[dict]:
        """The evaluated poses of ``action`` at ``frames`` (the armature's action is restored)."""
        keep, here = use_action(rig.arm, action), scene.frame_current
        try:
            return [rig.pose(scene, f) for f in frames]
        finally:
            use_action(rig.arm, *keep)
            scene.frame_set(here)
